"""Sweeps side by side (``crowdexp analyze sweep``): tables, then SPEC 9.1 bars from them.

``crowdexp analyze sweep sweeps=[none:outputs/sweeps/demo-none,median:outputs/sweeps/demo-median]
results=results/sweep_demo`` copies each sweep's ``trials.csv`` and ``top5.csv`` (exported from its
storage, :mod:`crowdexp.experiments.sweep.export`; run directories left out) to
``<results>/<label>_trials.csv`` and ``<label>_top5.csv`` and writes ``<results>/summary.csv``:
per sweep and pair, the trials that took a slot (COMPLETE and PRUNED), those pruned, failed and
over-cap ones, iterations trained, CPU hours (training and evaluation of every trial), the best
objective and its trial, and, against the first sweep, the CPU ratio and how many of the first
sweep's top-5 parameter sets were pruned here (a pruned trial has the parameters of one of them).

Without ``sweeps=`` (and after it) the figures are drawn from the tables in ``results`` alone:
``<results>/figures/top5_<pair>.png``, the top-5 trials of every sweep as the bars of SPEC 9.1
(final reward and energy; error bars: their standard error over the objective's window of
iterations), drawn from the run table of the labelled trials
(:func:`crowdexp.analysis.runs.table.from_sweep`,
:func:`crowdexp.analysis.figures.sweep_top5_bars`), and ``summary.md``
(:func:`summary_markdown`, the summary table as markdown).
"""

from __future__ import annotations

import math
from pathlib import Path

import pandas as pd

from crowdexp.fileio import write_csv

SLOT_STATES = ("COMPLETE", "PRUNED")  # the trials Optuna's cap (MaxTrialsCallback) counts


def collect(sweeps: list[tuple[str, Path]], results: Path) -> list[Path]:
    """Copy each sweep's tables to ``results`` (no machine paths) and write ``summary.csv``."""
    results.mkdir(parents=True, exist_ok=True)
    written = []
    for label, path in sweeps:
        for name in ("trials", "top5"):
            table = pd.read_csv(path / f"{name}.csv")
            table = table.drop(columns=[c for c in ("run_dir",) if c in table.columns])
            table.insert(0, "sweep", label)
            write_csv(results / f"{label}_{name}.csv", table, index=False)
            written.append(results / f"{label}_{name}.csv")
    summary = summarise(results, [label for label, _ in sweeps])
    write_csv(results / "summary.csv", summary, index=False)
    return [*written, results / "summary.csv"]


def _params(df: pd.DataFrame) -> pd.Series:
    cols = sorted(c for c in df.columns if c.startswith("param."))
    return df[cols].astype(str).agg("|".join, axis=1)


def summarise(results: Path, labels: list[str]) -> pd.DataFrame:
    """One row per (sweep, pair) of the tables in ``results``; see the module docstring."""
    rows = []
    first: dict[str, pd.DataFrame] = {}
    for label in labels:
        trials = pd.read_csv(results / f"{label}_trials.csv")
        for pair, t in trials.groupby("pair", sort=False):
            slot = t[t["state"].isin(SLOT_STATES)]
            done = t[t["state"] == "COMPLETE"].sort_values(
                ["reward", "trial"], ascending=[False, True]
            )
            best = done.iloc[0] if len(done) else None
            fail = t[t["state"] == "FAIL"]
            row = {
                "sweep": label, "pair": pair, "trials": len(slot),
                "complete": len(done), "pruned": int((t["state"] == "PRUNED").sum()),
                "failed": int((fail["fail_kind"] != "over_cap").sum()),
                "over_cap": int((fail["fail_kind"] == "over_cap").sum()),
                "iterations_trained": int(slot["iterations"].sum()),
                "cpu_h": slot["trial_cpu_s"].sum() / 3600,
                "train_cpu_h": slot["train_cpu_s"].sum() / 3600,
                "best_reward": None if best is None else best["reward"],
                "best_reward_se": None if best is None else best.get("reward_se"),
                "best_energy": None if best is None else best.get("energy"),
                "best_trial": None if best is None else int(best["trial"]),
            }  # fmt: skip
            if pair not in first:
                first[pair] = done
                row["cpu_ratio"], row["first_top5_pruned"] = 1.0, 0
            else:
                base = rows[next(i for i, r in enumerate(rows) if r["pair"] == pair)]
                row["cpu_ratio"] = row["cpu_h"] / base["cpu_h"] if base["cpu_h"] else math.nan
                top = set(_params(first[pair].head(5)))
                pruned = t[t["state"] == "PRUNED"]
                row["first_top5_pruned"] = (
                    int(_params(pruned).isin(top).sum()) if len(pruned) else 0
                )
            rows.append(row)
    return pd.DataFrame(rows)


def summary_markdown(results: Path) -> str:
    """The summary table as markdown (quoted in docs/sweep.md)."""
    s = pd.read_csv(results / "summary.csv")
    head = ["sweep", "pair", "trials", "complete", "pruned", "iterations trained", "CPU h",
            "CPU ratio", "best reward ± se (trial)", "best energy",
            "first top-5 pruned"]  # fmt: skip
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for _, r in s.iterrows():
        best = "-" if pd.isna(r["best_reward"]) else f"{r['best_reward']:.2f}"
        if not pd.isna(r["best_reward"]) and not pd.isna(r.get("best_reward_se")):
            best += f" ± {r['best_reward_se']:.2f}"
        if not pd.isna(r["best_trial"]):
            best += f" (#{int(r['best_trial'])})"
        energy = "-" if pd.isna(r["best_energy"]) else f"{r['best_energy']:.1f}"
        cells = [r["sweep"], r["pair"], r["trials"], r["complete"], r["pruned"],
                 r["iterations_trained"], f"{r['cpu_h']:.2f}", f"{r['cpu_ratio']:.2f}", best,
                 energy, r["first_top5_pruned"]]  # fmt: skip
        lines.append("| " + " | ".join(str(c) for c in cells) + " |")
    return "\n".join(lines) + "\n"
