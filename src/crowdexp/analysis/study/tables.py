"""The committed tables of a study preset: one row per finished run, and its training curves.

``<results>/final.csv`` has one row per run of the preset: its grid, design choices and seed, and
its final values (:mod:`crowdexp.analysis.runs.final_values`): the final evaluation on unseen seeds
with both action modes, ``mean_action.*`` and ``sampled.*``, and the tail of its training curve,
``tail.*`` (rows written before the tail columns existed have none; nothing needs them).
``<results>/curves.parquet`` holds the per-iteration training curves of those runs, in the
curves table's columns. Both are small enough to commit; figures and findings are drawn from
them alone, read as the run and curves tables
(:func:`crowdexp.analysis.runs.table.from_study`), and a preset skips every run already in
``final.csv``, so nothing finished is trained twice, even on a fresh machine without
``outputs/``.
"""

from __future__ import annotations

from pathlib import Path

import pandas as pd

from crowdexp.analysis.runs.final_values import final_values
from crowdexp.analysis.runs.table import CHOICES, CURVE_COLUMNS, STUDY_CURVES, STUDY_FINAL
from crowdexp.errors import ConfigError
from crowdexp.fileio import write_csv, write_parquet
from crowdexp.runs.rundir import read_summary

RECORDED = (*CHOICES, "reward.c_c", "reward.c_e", "seed")  # a run's choices in final.csv
METRIC_COLUMNS = CURVE_COLUMNS[1:]  # a curve's columns after its run's name


def final_row(spec, summary: dict, metrics: pd.DataFrame) -> dict:
    """The final-table row of one run (`spec`: a :class:`crowdexp.experiments.study.RunSpec`;
    `summary`: its checked ``summary.json``; `metrics`: its ``metrics.csv``): name, grid, choices,
    budget and time, then its final values
    (:func:`crowdexp.analysis.runs.final_values.final_values`)."""
    cell = dict(spec.cell)
    row = {"run": spec.name, "grid": cell["grid"]}
    row.update({k: summary["choices"].get(k) for k in RECORDED})
    row["iterations"] = summary.get("iterations")
    row["train_time_s"] = round(float(summary.get("train_time_s") or 0.0), 1)
    cpu = summary.get("train_cpu_s")  # null for a run resumed from a checkpoint without it
    row["train_cpu_s"] = float("nan") if cpu is None else float(cpu)
    row.update(final_values(metrics, summary))
    return row


def read_curve(spec) -> pd.DataFrame:
    """The ``metrics.csv`` of one run, checked: one line naming any damage."""
    from crowdexp.runs.rundir import read_metrics

    path = Path(spec.run_dir) / "metrics.csv"
    df = read_metrics(path)
    missing = [c for c in METRIC_COLUMNS if c not in df.columns]
    if missing and len(df):
        raise ConfigError(f"{path} is damaged: no column {missing[0]}")
    return df


def curves_of(spec, metrics: pd.DataFrame) -> pd.DataFrame:
    """The training curves of one run (its ``metrics.csv``), the compact columns only."""
    df = metrics.reindex(columns=list(METRIC_COLUMNS))
    df = df.astype({c: "float32" for c in METRIC_COLUMNS if c != "iteration"})
    df.insert(0, "run", spec.name)
    return df


class StudyTables:
    """``final.csv`` and ``curves.parquet`` under `root`; rows are added, never rewritten."""

    def __init__(self, root: Path):
        self.root = Path(root)
        self.final_path = self.root / STUDY_FINAL
        self.curves_path = self.root / STUDY_CURVES

    def final(self) -> pd.DataFrame:
        return pd.read_csv(self.final_path) if self.final_path.exists() else pd.DataFrame()

    def curves(self) -> pd.DataFrame:
        if not self.curves_path.exists():
            return pd.DataFrame(columns=list(CURVE_COLUMNS))
        return pd.read_parquet(self.curves_path)

    def recorded(self) -> set[str]:
        """Names of the runs already in ``final.csv``."""
        final = self.final()
        return set(final["run"]) if "run" in final else set()

    def record(self, specs: list) -> int:
        """Add the finished runs among `specs` (those with a ``summary.json``); returns how many."""
        known = self.recorded()
        rows, curves = [], []
        for spec in specs:
            summary_path = Path(spec.run_dir) / "summary.json"
            if spec.name in known or not summary_path.exists():
                continue
            metrics = read_curve(spec)
            rows.append(final_row(spec, read_summary(summary_path), metrics))
            curves.append(curves_of(spec, metrics))
        if not rows:
            return 0
        self.root.mkdir(parents=True, exist_ok=True)
        final = pd.concat([self.final(), pd.DataFrame(rows)], ignore_index=True)
        write_csv(self.final_path, final, index=False, float_format="%.6g")
        old = self.curves()
        all_curves = pd.concat([c for c in (old, *curves) if len(c)], ignore_index=True)
        write_parquet(self.curves_path, all_curves, index=False)
        return len(rows)


def progress(final: pd.DataFrame, total: int) -> str:
    """One line: runs recorded / `total`, CPU hours spent, and the CPU hours left at the mean
    CPU time of the recorded runs (wall time where a run has no CPU time)."""
    done = len(final)
    if not done:
        return f"0/{total} runs recorded"
    cpu = final["train_cpu_s"] if "train_cpu_s" in final else pd.Series([float("nan")] * done)
    seconds = cpu.fillna(final["train_time_s"]).astype(float)
    spent = seconds.sum() / 3600
    left = seconds.mean() / 3600 * max(total - done, 0)
    return (
        f"{done}/{total} runs recorded; {spent:.1f} CPU hours spent, "
        f"about {left:.1f} left at {seconds.mean() / 60:.0f} CPU-min per run"
    )
