"""Every run directory (training and sweep) as one tidy table: one row per (run, iteration).

A run directory is any folder holding ``metrics.csv`` and ``config.yaml`` (see
:mod:`crowdexp.runs.train`); a sweep trial is a run directory named ``trial_<n>``, in its sweep
folder or in a ``<dynamics>-<frame>`` folder of it (the layout of
:mod:`crowdexp.experiments.sweep`).
Columns of :func:`collect`:

- identity: ``run_dir``, ``source`` (``train`` | ``sweep``), ``sweep`` (the sweep folder, sweep
  trials only), ``trial`` (its number), ``pruned`` (a trial its pruner stopped early:
  ``pruned.json``);
- design choices: ``scenario``, ``perception``, ``frame``, ``dynamics``, ``seed``, ``n_agents``,
  ``reward.<coefficient>``, plus the hyperparameters ``ppo.<key>`` and ``model.<key>`` (lists as
  text) that sweeps vary;
- every ``metrics.csv`` column (``iteration``, ``reward``, ``energy``, ..., ``losses/*``,
  ``charts/*``).

:func:`final_table` reduces it to one row per run, its final values as
:mod:`crowdexp.analysis.runs.final_values` defines them. Study membership is a matter of grouping:
:func:`study_runs` finds the runs of the exponent study (``reward.c_e`` varied at fixed other
choices) or of the collision study (``reward.c_c``).
"""

from __future__ import annotations

import math
import re
from collections.abc import Iterable
from dataclasses import asdict
from pathlib import Path

import pandas as pd

from crowdexp.analysis.runs.final_values import final_values
from crowdexp.fileio import write_csv, write_parquet
from crowdexp.registry import options
from crowdexp.runs.rundir import read_config_dict, read_metrics, read_summary
from crowdexp.runs.train import METRICS
from crowdexp.sim.reward import RewardConfig

CHOICES = ("scenario", "perception", "frame", "dynamics")  # the design choices of SPEC 9.2
ID_COLUMNS = ("run_dir", "source", "sweep", "trial", "pruned", *CHOICES, "seed", "n_agents")
REWARD_COLUMNS = tuple(f"reward.{k}" for k in asdict(RewardConfig()))
_TRIAL = re.compile(r"trial_(\d+)")


def pair_dirs() -> set[str]:
    """Names of the pair folders of a sweep: ``<sweep>/<dynamics>-<frame>/trial_<n>``."""
    return {f"{d}-{f}" for d in options("dynamics") for f in options("frame")}


# ----------------------------------------------------------------------------------- finding
def as_paths(roots: str | Path | Iterable[str | Path]) -> list[Path]:
    if isinstance(roots, str | Path):
        roots = [roots]
    return [Path(r) for r in roots]


def find_runs(roots: str | Path | Iterable[str | Path] = ("outputs",)) -> list[Path]:
    """Run directories (``metrics.csv`` + ``config.yaml``) anywhere under ``roots``, sorted.
    Roots that do not exist are skipped."""
    found = set()
    for root in as_paths(roots):
        if root.is_dir():
            found.update(p.parent for p in root.rglob("metrics.csv"))
    return sorted(d for d in found if (d / "config.yaml").is_file())


def sweep_folder(trial_dir: Path) -> Path:
    """The sweep folder of a ``trial_<n>`` run directory (above its pair folder, if any)."""
    parent = trial_dir.parent
    return parent.parent if parent.name in pair_dirs() else parent


def find_sweeps(roots: str | Path | Iterable[str | Path] = ("outputs",)) -> list[Path]:
    """Sweep folders under ``roots``: those of ``trial_<n>`` run directories, or folders
    holding ``top5.csv``."""
    found = {sweep_folder(d) for d in find_runs(roots) if _TRIAL.fullmatch(d.name)}
    for root in as_paths(roots):
        if root.is_dir():
            found.update(p.parent for p in root.rglob("top5.csv"))
    return sorted(found)


# ----------------------------------------------------------------------------------- loading
def _flat(prefix: str, section: dict | None) -> dict:
    """``{prefix.key: value}`` for the scalar keys of one config section; lists become text."""
    out = {}
    for k, v in (section or {}).items():
        if isinstance(v, list):
            v = str(v)
        if not isinstance(v, dict):
            out[f"{prefix}.{k}"] = v
    return out


def run_choices(run_dir: str | Path) -> dict:
    """Identity and configuration columns of one run directory (from its ``config.yaml``)."""
    run_dir = Path(run_dir)
    cfg = read_config_dict(run_dir / "config.yaml")  # checked: one line naming any damage
    scenario = cfg.get("scenario") or {}
    trial = _TRIAL.fullmatch(run_dir.name)
    out = {
        "run_dir": str(run_dir),
        "source": "sweep" if trial else "train",
        "sweep": str(sweep_folder(run_dir)) if trial else None,
        "trial": int(trial.group(1)) if trial else None,
        "pruned": (run_dir / "pruned.json").is_file(),  # a sweep trial its pruner stopped
        "scenario": scenario.get("name") or scenario.get("kind"),  # the preset's label
        "perception": _kind(cfg.get("perception")),
        "frame": _kind(cfg.get("frame")),
        "dynamics": _kind(cfg.get("dynamics")),
        "seed": cfg.get("seed"),
        "n_agents": scenario.get("n_agents"),
    }
    reward = {**asdict(RewardConfig()), **(cfg.get("reward") or {})}  # defaults for old configs
    out.update(_flat("reward", reward))
    out.update(_flat("ppo", cfg.get("ppo")))
    out.update(_flat("model", cfg.get("model")))
    return out


def _kind(section: dict | None) -> str | None:
    """The option a config section names: ``kind`` (run directories before the registry of
    choices named frame and dynamics by ``name``)."""
    section = section or {}
    return section.get("kind") or section.get("name")


def load_run(run_dir: str | Path) -> pd.DataFrame:
    """One run as rows = iterations: its configuration columns, then every metrics.csv column.
    A run without logged iterations gives an empty frame."""
    run_dir = Path(run_dir)
    metrics = read_metrics(run_dir / "metrics.csv")  # checked; empty file: no iterations
    choices = run_choices(run_dir)
    config = pd.DataFrame({k: [v] * len(metrics) for k, v in choices.items()})
    return pd.concat([config, metrics.reset_index(drop=True)], axis=1)


def collect(roots: str | Path | Iterable[str | Path] = ("outputs",)) -> pd.DataFrame:
    """Every run under ``roots`` in one table, one row per (run, iteration); an empty frame with
    the identity columns when there is none."""
    frames = [f for f in (load_run(d) for d in find_runs(roots)) if len(f)]
    if not frames:
        return pd.DataFrame(columns=[*ID_COLUMNS, *REWARD_COLUMNS, "iteration", *METRICS])
    df = pd.concat(frames, ignore_index=True)
    df["trial"] = df["trial"].astype("Int64")
    return df


# ------------------------------------------------------------------------------ final values
def _summary(run_dir: str, logged: int, planned: int | None) -> dict | None:
    """A run's checked ``summary.json`` (its final evaluation), None when it has none or when
    the run files disagree: a summary is the run's only when it evaluated as many iterations as
    ``metrics.csv`` logs (``logged``) and its config plans (``planned``, ``ppo.iterations``). An
    extension of a finished run (``resume=true`` with a larger ``ppo.iterations``) that was
    interrupted leaves the shorter run's summary behind: that run is not finished."""
    path = Path(run_dir) / "summary.json"
    if not path.is_file():
        return None
    summary = read_summary(path)  # checked: one line naming damage
    done = summary.get("iterations")
    if done != logged or (planned is not None and done != planned):
        return None
    return summary


def final_table(df: pd.DataFrame) -> pd.DataFrame:
    """One row per run: its configuration, ``iterations`` logged, ``finished`` (a summary that
    agrees with the other run files, :func:`_summary`), ``train_time_s`` and
    ``train_cpu_s`` (NaN without such a summary) and its final values
    (:func:`crowdexp.analysis.runs.final_values.final_values`): ``mean_action.<metric>`` and
    ``sampled.<metric>``, the final evaluation on unseen seeds (NaN for a run without one),
    and ``tail.<metric>``, the mean over the last 5 % of its training iterations."""
    if df.empty:
        return pd.DataFrame(columns=[*df.columns, "iterations"])
    sections = ("reward", "ppo", "model")
    config = [c for c in df.columns if c in ID_COLUMNS or c.split(".")[0] in sections]
    rows = []
    for run_dir, run in df.groupby("run_dir", sort=True):
        row = run.iloc[0][config].to_dict()
        planned = row.get("ppo.iterations")
        planned = None if planned is None or pd.isna(planned) else int(planned)
        summary = _summary(str(run_dir), len(run), planned)
        row["iterations"] = len(run)
        row["finished"] = summary is not None
        for key in ("train_time_s", "train_cpu_s"):
            value = (summary or {}).get(key)
            row[key] = math.nan if value is None else float(value)
        row.update(final_values(run, summary))
        rows.append(row)
    out = pd.DataFrame(rows)
    out["trial"] = out["trial"].astype("Int64")
    return out


def write_tables(df: pd.DataFrame, out: str | Path = "outputs/tables") -> list[Path]:
    """Write ``runs.parquet`` (``runs.csv`` when Parquet is not available) and ``final.csv``."""
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    runs = out / "runs.parquet"
    try:
        write_parquet(runs, df, index=False)
    except (ImportError, ValueError, TypeError):  # no pyarrow/fastparquet, or mixed types
        runs.unlink(missing_ok=True)
        runs = out / "runs.csv"
        write_csv(runs, df, index=False)
    final = out / "final.csv"
    write_csv(final, final_table(df), index=False)
    return [runs, final]


# ----------------------------------------------------------------------------------- studies
def main_study(final: pd.DataFrame) -> pd.DataFrame:
    """Training runs of the main study (SPEC 9.2): per scenario, the runs with that scenario's
    most common reward configuration, the default one among equally common ones (so exponent
    and collision runs stay out)."""
    train = final[final["source"] == "train"]
    reward = [c for c in REWARD_COLUMNS if c in train.columns]
    default = "|".join(str(asdict(RewardConfig())[c.split(".", 1)[1]]) for c in reward)
    keep = []
    for _, runs in train.groupby("scenario", sort=True):
        key = runs[reward].astype(str).agg("|".join, axis=1)
        counts = key.value_counts()
        common = counts.index[counts == counts.max()]
        keep.append(runs[key == (default if default in common else common[0])])
    return pd.concat(keep) if keep else train.iloc[:0]


def study_runs(final: pd.DataFrame, column: str) -> pd.DataFrame:
    """Training runs of groups that vary ``column`` (e.g. ``reward.c_e``) while every other
    choice (scenario, perception, frame, dynamics, n_agents, other reward coefficients) is fixed;
    only groups with at least two values of ``column``. Adds ``combination``
    (``perception/frame/dynamics``)."""
    train = final[final["source"] == "train"]
    fixed = [*CHOICES, "n_agents", *(c for c in REWARD_COLUMNS if c != column)]
    fixed = [c for c in fixed if c in train.columns]
    groups = [
        runs
        for _, runs in train.groupby(fixed, sort=True, dropna=False)
        if runs[column].nunique() >= 2
    ]
    if not groups:
        return train.iloc[:0].assign(combination=pd.Series(dtype=str))
    out = pd.concat(groups)
    return out.assign(combination=combination(out))


def combination(runs: pd.DataFrame) -> pd.Series:
    """``perception/frame/dynamics`` of each row."""
    return runs["perception"] + "/" + runs["frame"] + "/" + runs["dynamics"]
