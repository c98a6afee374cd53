"""Has a run converged? A test on its training curve, against the seed-to-seed spread.

For each run and each of the curve's ``reward`` and ``energy`` (training, sampled actions):

- ``tail``: the last 20 % of its iterations (at least :data:`MIN_TAIL` of them); a straight line
  through them (:func:`scipy.stats.linregress`) gives the ``slope`` per iteration, its p-value and
  the ``drift`` = slope x tail length, the change the trend makes over the tail;
- ``step``: the mean of the last tenth of the iterations minus the mean of the tenth before;
- ``tolerance``: the seed-to-seed standard deviation of the tail mean among the runs of the same
  cell (the same choices, other seeds); a cell with one run has no spread, and the run's own
  iteration-to-iteration noise (the residual standard deviation about the tail's line) stands in,
  named in ``tolerance_from``;
- the metric is still ``moving`` when the slope differs from zero (p < :data:`ALPHA`) and the
  drift or the step exceeds the tolerance: training longer would move the run by more than the
  seeds differ from each other.

A run is ``converged`` when neither its reward nor its energy is moving; a curve shorter than
:data:`MIN_ITERATIONS` iterations cannot be tested (``converged`` is missing, not False).

The same test against the run's own iteration-to-iteration noise alone (the residual standard
deviation about the tail's line, whatever its cell's seeds do): ``<metric>.moving_own`` and
``converged_own``. It is the stricter test where a cell's seeds disagree (a wide seed spread is
a lenient tolerance), and the one that asks of each run on its own whether more iterations would
change it by more than its own noise.
"""

from __future__ import annotations

import math

import numpy as np
import pandas as pd
from scipy import stats

CURVE_METRICS = ("reward", "energy")
TAIL = 0.2  # fraction of the iterations whose trend is tested
TENTH = 0.1  # the last two tenths are compared
MIN_TAIL = 5
MIN_ITERATIONS = 10
ALPHA = 0.05
TEST_COLUMNS = ["iterations_in_curve", "converged_own", *(f"{m}.{k}" for m in CURVE_METRICS
                for k in ("moving", "moving_own", "slope", "slope_p", "drift", "step", "tolerance",
                          "tolerance_from", "tail_mean", "noise"))]  # fmt: skip


def tail_trend(iteration: np.ndarray, values: np.ndarray) -> dict:
    """Slope, its p-value, drift, step and residual noise of one curve ([T] each, in order)."""
    n = len(values)
    k = max(math.ceil(TAIL * n), MIN_TAIL)
    tenth = max(math.ceil(TENTH * n), 2)
    x, y = iteration[-k:].astype(float), values[-k:].astype(float)
    fit = stats.linregress(x, y)
    residual = y - (fit.intercept + fit.slope * x)
    return {
        "slope": float(fit.slope),
        "slope_p": float(fit.pvalue),
        "drift": float(fit.slope * k),
        "step": float(values[-tenth:].mean() - values[-2 * tenth : -tenth].mean()),
        "tail_mean": float(y.mean()),
        "noise": float(residual.std(ddof=2)) if k > 2 else float("nan"),
    }


def run_convergence(curves: pd.DataFrame, runs: pd.DataFrame, cell: list[str]) -> pd.DataFrame:
    """One row per run of `runs` (columns ``run`` and the `cell` choice columns): the tail trend
    of each curve metric, its tolerance, ``moving`` flags and ``converged``."""
    rows = []
    by_run = dict(tuple(curves.groupby("run", sort=False))) if len(curves) else {}
    for run in runs["run"]:
        row: dict = {"run": run}
        curve = by_run.get(run)
        if curve is None or len(curve) < MIN_ITERATIONS:
            row["iterations_in_curve"] = 0 if curve is None else len(curve)
            rows.append(row)
            continue
        curve = curve.sort_values("iteration")
        row["iterations_in_curve"] = len(curve)
        for m in CURVE_METRICS:
            trend = tail_trend(curve["iteration"].to_numpy(), curve[m].to_numpy())
            row.update({f"{m}.{k}": v for k, v in trend.items()})
        rows.append(row)
    table = runs[["run", *cell]].merge(pd.DataFrame(rows), on="run", how="left")
    testable = table["iterations_in_curve"] >= MIN_ITERATIONS
    key = table[cell].astype(str).agg("|".join, axis=1)
    moving, moving_own = [], []
    for m in CURVE_METRICS:
        if f"{m}.tail_mean" not in table:
            table[f"{m}.tail_mean"] = np.nan
            table[f"{m}.noise"] = np.nan
            for c in ("slope", "slope_p", "drift", "step"):
                table[f"{m}.{c}"] = np.nan
        spread = table.groupby(key)[f"{m}.tail_mean"].transform(lambda v: v.std(ddof=1))
        own = spread.isna()
        table[f"{m}.tolerance"] = spread.where(~own, table[f"{m}.noise"])
        table[f"{m}.tolerance_from"] = np.where(own, "own noise (n = 1)", "seeds")
        big = np.maximum(table[f"{m}.drift"].abs(), table[f"{m}.step"].abs())
        trend = table[f"{m}.slope_p"] < ALPHA
        flag = trend & (big > table[f"{m}.tolerance"])
        table[f"{m}.moving"] = flag.where(testable).astype("boolean")
        moving.append(table[f"{m}.moving"])
        own_flag = trend & (big > table[f"{m}.noise"])
        table[f"{m}.moving_own"] = own_flag.where(testable).astype("boolean")
        moving_own.append(table[f"{m}.moving_own"])
    still = moving[0] | moving[1]
    table["converged"] = (~still).where(testable).astype("boolean")
    table["converged_own"] = (~(moving_own[0] | moving_own[1])).where(testable).astype("boolean")
    return table


def cell_mark(converged: pd.Series) -> str:
    """``yes`` when every run of a cell converged, ``no (k/n)`` with k runs still moving, ``?``
    where some curve could not be tested."""
    n = len(converged)
    if converged.isna().any():
        return "?"
    still = int((~converged.astype(bool)).sum())
    return "yes" if still == 0 else f"no ({still}/{n})"
