"""The tables of a study's findings, computed from ``final.csv`` and ``curves.parquet`` alone.

- :func:`distinct_runs`: one row per distinct run (a run that several grids share has the same
  choices and the same run directory: it is counted once), with its convergence test
  (:mod:`crowdexp.analysis.study.convergence`) and the grids that hold it;
- :func:`cell_summary`: one row per cell (the same choices, any seed): mean and standard error
  over seeds of every reported metric, ``n`` and ``converged``;
- :func:`grid_cells`: the cells of one grid: every cell whose choices equal the grid's fixed
  choices (so a grid whose control cell another grid trained still shows it);
- :func:`ranking`: the best and the runner-up cell of a set, by energy / bound among the cells
  where the agents arrive and by reward, with Welch's test between them;
- :func:`choices`: per scenario, SPEC 9.2's form: each choice averaged over the others (over the
  slices of the other choices that hold every choice of the axis), plus the best combination;
- :func:`mean_vs_sampling`: the paired test of the two action modes over the distinct runs;
- :func:`seed_spread`: each cell of two or more runs, seed by seed, and how far its seeds differ;
- :func:`compare_studies`: two studies side by side, cells matched by their choices;
  :func:`compare_seed_spread`: the spread of a matched cell's seeds in each, over the same seeds.
"""

from __future__ import annotations

import math

import numpy as np
import pandas as pd

from crowdexp.analysis.runs.final_values import PRIMARY
from crowdexp.analysis.runs.table import CHOICES
from crowdexp.analysis.study.contrasts import axis_contrasts, balanced, paired, welch
from crowdexp.analysis.study.convergence import cell_mark, run_convergence
from crowdexp.viz.plot import ORDER

REWARD_AXES = ["reward.c_c", "reward.c_e"]  # rewards under different coefficients do not compare
CELL = [*CHOICES, *REWARD_AXES]  # a cell: the same choices, any seed
AXES = ["frame", "dynamics", "perception", *REWARD_AXES]
SHOWN = ["reward", "efficiency", "success_rate", "contacts_per_agent", "energy", "mean_speed"]
BETTER = {"reward": "high", "efficiency": "low"}  # the two rankings
ARRIVE = 0.95  # energy / bound ranks only cells whose mean success rate reaches this
SEEDED = ["efficiency", "reward", "success_rate", "contacts_per_agent"]  # seed-to-seed table


def distinct_runs(final: pd.DataFrame, curves: pd.DataFrame) -> pd.DataFrame:
    """One row per distinct run of `final` (first occurrence kept), with ``grids`` (every grid
    that holds it, ``+``-joined), ``converged`` and the convergence test's columns."""
    key = final[[*CELL, "seed"]].astype(str).agg("|".join, axis=1)
    grids = final.groupby(key, sort=False)["grid"].agg(lambda g: "+".join(dict.fromkeys(g)))
    runs = final.loc[~key.duplicated()].copy()
    runs["grids"] = key[~key.duplicated()].map(grids).to_numpy()
    conv = run_convergence(curves, runs, CELL).drop(columns=CELL)
    return runs.merge(conv, on="run", how="left")


def cell_summary(runs: pd.DataFrame, mode: str = PRIMARY, by: list[str] = CELL) -> pd.DataFrame:
    """One row per value of `by`: ``<metric>`` (mean), ``<metric>.se``, ``n`` and
    ``converged`` (``yes``, ``no (k/n)``, ``?``), ``converged_own`` (the same against each run's
    own noise)."""
    rows = []
    for keys, group in runs.groupby(by, sort=False, dropna=False):
        keys = keys if isinstance(keys, tuple) else (keys,)
        row = dict(zip(by, keys, strict=True))
        for m in SHOWN:
            v = group[f"{mode}.{m}"].dropna()
            row[m] = float(v.mean()) if len(v) else math.nan
            row[f"{m}.se"] = float(v.std(ddof=1) / math.sqrt(len(v))) if len(v) > 1 else math.nan
        row["n"] = len(group)
        row["converged"] = cell_mark(group["converged"])
        if "converged_own" in group:
            row["converged_own"] = cell_mark(group["converged_own"])
        row["runs"] = list(group["run"])
        rows.append(row)
    return pd.DataFrame(rows)


def sort_cells(cells: pd.DataFrame, labels: list[str]) -> pd.DataFrame:
    """`cells` in the registered order of each label column (numbers ascending)."""

    def key(col):
        known = ORDER.get(col.name, [])
        return col.map(lambda v: (0, known.index(v), 0.0) if v in known else _num(v))

    return cells.sort_values(labels, key=key, kind="stable").reset_index(drop=True)


def _num(v):
    try:
        return (1, 0, float(v))
    except (TypeError, ValueError):
        return (2, 0, 0.0)


def fixed_choices(final: pd.DataFrame, grid: str) -> dict:
    """The choices that one value holds throughout `grid`."""
    rows = final[final["grid"] == grid]
    return {c: rows[c].iloc[0] for c in CELL if rows[c].nunique(dropna=False) == 1}


def grid_cells(final: pd.DataFrame, runs: pd.DataFrame, grid: str) -> tuple[pd.DataFrame, list]:
    """The distinct runs of every cell that matches `grid`'s fixed choices, and the table's
    row labels: the choices that vary among them, and those that the grid's run names spell
    (``pairs/<dynamics>/<frame>/seed<k>``, ``collision/reward.c_c=<v>/seed<k>``). A choice the
    names spell is the grid's axis even while one value of it is in (a study filling up), so it
    does not filter: the perception grid holds the agents cell that the pairs grid trained."""
    rows = final[final["grid"] == grid]
    segments = [set(str(name).split("/")) for name in rows["run"]]
    named = [
        c
        for c in CELL
        if all(
            {cell_text(v), f"{c}={cell_text(v)}"} & seg
            for v, seg in zip(rows[c], segments, strict=True)
        )
    ]
    keep = np.ones(len(runs), dtype=bool)
    for c, v in fixed_choices(final, grid).items():
        if c not in named:
            keep &= (runs[c] == v).to_numpy()
    part = runs[keep]
    labels = [c for c in CELL if part[c].nunique() > 1 or c in named] or ["scenario"]
    return part, labels


def ranking(runs: pd.DataFrame, cells: pd.DataFrame, labels: list[str]) -> list[dict]:
    """Per criterion (energy / bound among arriving cells, reward): the best and runner-up
    cell of `cells` (:func:`cell_summary` rows), Welch's test between their runs, and whether
    the ranking rests on a cell that has not converged."""
    out = []
    for metric, better in BETTER.items():
        pool = cells if metric != "efficiency" else cells[cells["success_rate"] >= ARRIVE]
        pool = pool.dropna(subset=[metric])
        if metric == "reward" and (pool[REWARD_AXES].nunique() > 1).any():
            out.append(
                {
                    "metric": metric,
                    "best": None,
                    "note": "the cells' rewards use "
                    "different coefficients (c_c, c_e), so rewards do not compare",
                }
            )
            continue
        if pool.empty:
            out.append({"metric": metric, "best": None, "note": _no_pool(metric)})
            continue
        pool = pool.sort_values(metric, ascending=better == "low", kind="stable")
        best = pool.iloc[0]
        row = {"metric": metric, "best": cell_label(best, labels), "best_index": best.name,
               "best_mean": best[metric],
               "best_se": best[f"{metric}.se"], "best_n": best["n"],
               "best_converged": best["converged"], "cells": len(pool), "note": ""}  # fmt: skip
        if len(pool) > 1:
            second = pool.iloc[1]
            test = welch(_values(runs, best, metric), _values(runs, second, metric))
            row.update({"second": cell_label(second, labels), "second_mean": second[metric],
                        "second_se": second[f"{metric}.se"], "second_n": second["n"],
                        "second_converged": second["converged"], **{
                            k: test[k] for k in ("difference", "se", "p", "d")}})  # fmt: skip
            row["note"] = test["note"]
        shaky = [c for c in pool.iloc[:2].itertuples() if c.converged != "yes"]
        row["rests_on_unconverged"] = bool(shaky)
        out.append(row)
    return out


def _no_pool(metric: str) -> str:
    return f"no cell where {ARRIVE:.0%} arrive" if metric == "efficiency" else "no values"


def _values(runs: pd.DataFrame, cell: pd.Series, metric: str, mode: str = PRIMARY):
    return runs.loc[runs["run"].isin(cell["runs"]), f"{mode}.{metric}"]


def cell_label(cell: pd.Series, labels: list[str]) -> str:
    return "/".join(cell_text(cell[c]) for c in labels)


def cell_text(v) -> str:
    return f"{v:g}" if isinstance(v, float) else str(v)


def choices(runs: pd.DataFrame) -> pd.DataFrame:
    """Per scenario and design axis with two or more choices: each choice averaged over the
    others (``over``: how many combinations of the other choices), then the best combination
    by energy / bound (among arriving cells) and by reward. Means and standard errors over
    runs; ``n`` runs."""
    rows = []
    for scenario, part in runs.groupby("scenario", sort=False):
        for axis in AXES:
            if part[axis].nunique() < 2:
                continue
            slices, full = balanced(part, axis, [a for a in AXES if a != axis])
            pooled = pd.concat(slices)
            summary = sort_cells(cell_summary(pooled, by=[axis]), [axis])
            for row in summary.to_dict("records"):
                row.update(scenario=scenario, axis=axis, choice=cell_text(row.pop(axis)),
                           over=f"{len(slices)}" + ("" if full else " (unbalanced)"))  # fmt: skip
                rows.append(row)
        cells = cell_summary(part)
        labels = _axes(cells)
        common = cells[REWARD_AXES].map(cell_text).agg("|".join, axis=1)
        usual = common.mode().iloc[0] if len(common) else ""
        same = cells[common == usual].reset_index(drop=True)
        where = ", ".join(f"{k}={v}" for k, v in zip(REWARD_AXES, usual.split("|"), strict=True))
        for r in ranking(part, cells, labels)[1:] + ranking(part, same, labels)[:1]:
            if r["best"] is None:
                continue
            pool = cells if r["metric"] == "efficiency" else same
            row = pool.loc[r["best_index"]].to_dict()
            axis = f"best by {_criterion(r['metric'])} ({'/'.join(labels)})"
            if r["metric"] == "reward" and len(same) < len(cells):
                axis += f", among the cells with {where}"
            row.update(scenario=scenario, axis=axis, choice=r["best"], over="1")
            rows.append(row)
    cols = ["scenario", "axis", "choice", "over", *_metric_columns(), "n", "converged", "runs"]
    return pd.DataFrame(rows, columns=cols)


def _axes(cells: pd.DataFrame) -> list[str]:
    return [a for a in AXES if cells[a].nunique() > 1] or AXES


def _criterion(metric: str) -> str:
    return "energy / bound" if metric == "efficiency" else metric


def _metric_columns() -> list[str]:
    return [c for m in SHOWN for c in (m, f"{m}.se")]


def contrasts(runs: pd.DataFrame) -> pd.DataFrame:
    """Every axis's contrasts (:func:`crowdexp.analysis.study.contrasts.axis_contrasts`) on energy
    / bound and on reward, with the convergence of both sides' cells."""
    tables = []
    for axis in AXES:
        others = [a for a in AXES if a != axis]
        for metric, better in BETTER.items():
            if metric == "reward" and axis in REWARD_AXES:
                continue  # rewards under different coefficients do not compare
            arrive = f"{PRIMARY}.success_rate" if metric == "efficiency" else None
            tables.append(axis_contrasts(runs, axis, others, f"{PRIMARY}.{metric}", better,
                                         eligible=arrive, threshold=ARRIVE))  # fmt: skip
    table = pd.concat([t for t in tables if len(t)], ignore_index=True) if tables else None
    if table is None or table.empty:
        return pd.DataFrame()
    table["metric"] = table["metric"].str.removeprefix(f"{PRIMARY}.")
    return table


SUBSETS = {
    "every distinct run": lambda r: np.ones(len(r), dtype=bool),
    "runs where both modes bring everyone home": lambda r: (
        (r["mean_action.success_rate"] >= 1.0) & (r["sampled.success_rate"] >= 1.0)
    ).to_numpy(),
}


def mean_vs_sampling(runs: pd.DataFrame) -> pd.DataFrame:
    """Sampling against the mean action, paired over the distinct runs: every run, each
    scenario, and the runs where both modes bring every agent home (where energy / bound
    compares walks, not standing)."""
    subsets = dict(SUBSETS)
    for scenario in dict.fromkeys(runs["scenario"]):
        subsets[f"scenario={scenario}"] = lambda r, s=scenario: (r["scenario"] == s).to_numpy()
    rows = []
    for name, pick in subsets.items():
        part = runs[pick(runs)]
        for m in SHOWN:
            test = paired(part[f"mean_action.{m}"], part[f"sampled.{m}"])
            rows.append({"runs": name, "metric": m, **test})
    return pd.DataFrame(rows)


def seed_spread(runs: pd.DataFrame, mode: str = PRIMARY) -> pd.DataFrame:
    """One row per cell of two or more distinct runs: its choices, ``n``, ``seeds`` (ascending,
    space-separated) and, per metric of :data:`SEEDED`, ``<metric>.values`` (the runs' values in
    seed order, a list) and ``<metric>.spread`` (largest minus smallest)."""
    rows = []
    for keys, group in runs.groupby(CELL, sort=False, dropna=False):
        if len(group) < 2:
            continue
        group = group.sort_values("seed", kind="stable")
        row = dict(zip(CELL, keys, strict=True))
        row["n"] = len(group)
        row["seeds"] = " ".join(str(int(s)) for s in group["seed"])
        for m in SEEDED:
            v = group[f"{mode}.{m}"].astype(float)
            row[f"{m}.values"] = list(v)
            row[f"{m}.spread"] = float(v.max() - v.min())
        row["runs"] = list(group["run"])
        rows.append(row)
    spread = [c for m in SEEDED for c in (f"{m}.values", f"{m}.spread")]
    table = pd.DataFrame(rows, columns=[*CELL, "n", "seeds", *spread, "runs"])
    first = {s: i for i, s in enumerate(dict.fromkeys(runs["scenario"]))}
    return table.sort_values("scenario", key=lambda c: c.map(first), kind="stable").reset_index(
        drop=True
    )


def compare_studies(cells: pd.DataFrame, other: pd.DataFrame) -> pd.DataFrame:
    """The cells of this study beside the same cells (same choices) of `other`; both are
    :func:`cell_summary` tables. Only cells in both appear."""
    keep = [*CELL, *_metric_columns(), "n", "converged"]
    a = cells[keep].copy()
    b = other[keep].copy()
    for df in (a, b):
        df["_key"] = cell_keys(df)
    merged = a.merge(b.drop(columns=CELL), on="_key", suffixes=("", ".compared"))
    return merged.drop(columns="_key")


def compare_seed_spread(
    runs: pd.DataFrame, other: pd.DataFrame, metric: str = "efficiency", mode: str = PRIMARY
) -> pd.DataFrame:
    """Per cell in both studies (same choices) with two or more seeds in common: ``seeds`` (the
    common ones, ascending), ``spread`` and ``spread.compared``: largest minus smallest value of
    `metric` over those seeds in this study and in `other` (both distinct-run tables)."""
    other_keys = cell_keys(other)
    rows = []
    for key, mine in runs.groupby(cell_keys(runs), sort=False):
        theirs = other[other_keys == key]
        common = sorted(set(mine["seed"].astype(int)) & set(theirs["seed"].astype(int)))
        if len(common) < 2:
            continue
        row = {c: mine[c].iloc[0] for c in CELL}
        row["seeds"] = " ".join(map(str, common))
        for name, df in (("spread", mine), ("spread.compared", theirs)):
            v = df.loc[df["seed"].astype(int).isin(common), f"{mode}.{metric}"].astype(float)
            row[name] = float(v.max() - v.min())
        rows.append(row)
    return pd.DataFrame(rows, columns=[*CELL, "seeds", "spread", "spread.compared"])


def cell_keys(df: pd.DataFrame) -> pd.Series:
    """One text key per row from its choices (float choices read from two CSV files match)."""
    return df[CELL].map(cell_text).agg("|".join, axis=1)
