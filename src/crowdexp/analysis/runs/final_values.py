"""A run's final values: the one definition that every table and figure of the analysis uses.

A run's final value of a metric is its evaluation on unseen seeds after training (the
``summary.json`` of :func:`crowdexp.runs.train.finish`), in both action modes:

- ``mean_action.<metric>``: the policy's mean action (the default of every figure);
- ``sampled.<metric>``: actions sampled from the policy.

The tail of the training curve is its own column beside them:

- ``tail.<metric>``: the mean over the last 5 % of the run's logged iterations (at least one;
  NaN values left out), the quantity a sweep ranks its trials by.

A run without an evaluation (a sweep trial, a pruned trial, a run from before ``summary.json``)
keeps NaN evaluation columns; its tail columns are there all the same. The metrics are
:data:`crowdexp.runs.train.METRICS` (the episode metrics and ``total_<term>`` of every term of
:data:`crowdexp.sim.reward.TERMS`) and any other ``total_<name>`` that a run logged or was
evaluated on (the term of a user's own reward), so no list here names the reward's terms.

:func:`final_values` is the row; :func:`crowdexp.analysis.runs.table.final_table` (``crowdexp
figures``) and :func:`crowdexp.analysis.study.tables.final_row` (a study's ``final.csv``) put
their identity columns beside it. :func:`as_metrics` picks one of the three values of a final
table for a figure.
"""

from __future__ import annotations

import math
from collections.abc import Iterable

import pandas as pd

from crowdexp.errors import check_choice
from crowdexp.runs.train import METRICS

MODES = ("mean_action", "sampled")  # the evaluation's action modes, as summary.json names them
TAIL = "tail"
VALUES = (*MODES, TAIL)  # the prefixes of a final table's metric columns
PRIMARY = "mean_action"  # the value figures and findings report unless told otherwise
FINAL_FRACTION = 0.05  # the tail: the last 5 % of the logged iterations (at least one)
VALUE_LABELS = {
    "mean_action": "final evaluation on unseen seeds, mean action",
    "sampled": "final evaluation on unseen seeds, sampled actions",
    "tail": f"training tail: mean over the last {FINAL_FRACTION:.0%} of iterations",
}
SHORT_LABELS = {"mean_action": "evaluation, mean action", "sampled": "evaluation, sampled",
                "tail": "training tail"}  # fmt: skip


def metric_names(*names: Iterable[str]) -> list[str]:
    """:data:`~crowdexp.runs.train.METRICS`, then every other ``total_<name>`` among ``names`` (the
    columns of a metrics.csv, the keys of an evaluation), in the order first seen."""
    out = list(METRICS)
    for group in names:
        out += [n for n in group if n.startswith("total_") and n not in out]
    return out


def tail_rows(iterations: int) -> int:
    """How many of ``iterations`` logged iterations the tail averages: ``ceil(5 % x n)``, >= 1."""
    return max(1, math.ceil(FINAL_FRACTION * iterations))


def tail_means(curve: pd.DataFrame, metrics: Iterable[str]) -> dict[str, float]:
    """``tail.<metric>``: the mean of each metric over the last :func:`tail_rows` iterations of
    ``curve`` (rows = iterations, with ``iteration``); NaN for a metric the curve lacks, for one
    that is NaN throughout the tail, and for a curve without rows."""
    metrics = list(metrics)
    if len(curve) == 0:
        return {f"{TAIL}.{m}": math.nan for m in metrics}
    tail = curve.sort_values("iteration").tail(tail_rows(len(curve)))
    return {
        f"{TAIL}.{m}": float(pd.to_numeric(tail[m]).mean()) if m in tail else math.nan
        for m in metrics
    }


def evaluation(summary: dict | None, metrics: Iterable[str]) -> dict[str, float]:
    """``<mode>.<metric>`` of a run's checked summary (:func:`crowdexp.runs.rundir.read_summary`):
    its final evaluation on unseen seeds; NaN for a metric it lacks or holds as null, and for
    every metric of a run without a summary (``None``)."""
    out = {}
    for mode in MODES:
        values = (summary or {}).get(mode) or {}
        for m in metrics:
            v = values.get(m)
            out[f"{mode}.{m}"] = math.nan if v is None else float(v)
    return out


def final_values(curve: pd.DataFrame, summary: dict | None) -> dict[str, float]:
    """The final values of one run: ``mean_action.<metric>`` and ``sampled.<metric>`` from its
    ``summary`` (None: no evaluation, NaN), ``tail.<metric>`` from its training ``curve``
    (metrics.csv rows), for every metric of :func:`metric_names`."""
    evaluated = [k for mode in MODES for k in ((summary or {}).get(mode) or {})]
    metrics = metric_names(curve.columns, evaluated)
    return {**evaluation(summary, metrics), **tail_means(curve, metrics)}


def as_metrics(final: pd.DataFrame, value: str = PRIMARY) -> pd.DataFrame:
    """``final`` (one row per run) with each metric's ``<value>.<metric>`` column copied to the
    metric's bare name, so a figure reads ``energy`` whichever value it shows. A table without
    a ``<value>.<metric>`` column (say, a table written before ``tail.*`` columns existed) has
    the bare metric as NaN."""
    check_choice("value", value, VALUES)
    prefix = f"{value}."
    metrics = metric_names(c.removeprefix(prefix) for c in final.columns if c.startswith(prefix))
    columns = {m: final.get(prefix + m, math.nan) for m in metrics}
    return final.assign(**columns)
