"""Contrasts between design choices, each with its test (scipy.stats).

- :func:`welch`: two independent groups of runs (two cells, or two choices averaged over the
  others): difference of means b - a, its standard error sqrt(s_a^2/n_a + s_b^2/n_b), Welch's t,
  Welch-Satterthwaite degrees of freedom and two-sided p-value (Student's t, scipy.stats.t),
  and the effect size d = difference / sqrt((s_a^2 + s_b^2) / 2);
- :func:`paired`: the same runs measured two ways (mean action against sampling): mean
  difference, its standard error s_d / sqrt(n), the paired t-test's p-value and d_z = mean / s_d,
  and how many runs have b < a.

A group of one run has no spread: the difference is given, standard error and p-value are
missing and ``note`` says why (never an exception). Groups without spread (every run the same,
e.g. success 1.0 everywhere) likewise get no p-value.
"""

from __future__ import annotations

import math

import numpy as np
import pandas as pd
from scipy import stats

NAN = float("nan")
TINY = 1e-12  # a spread this small relative to the means is rounding, not spread


def welch(a, b) -> dict:
    """Welch's test of b against a ([n_a], [n_b]; missing values dropped)."""
    a, b = _clean(a), _clean(b)
    out = {"n_a": len(a), "n_b": len(b), "mean_a": _mean(a), "mean_b": _mean(b)}
    out["difference"] = out["mean_b"] - out["mean_a"]
    out.update(se=NAN, t=NAN, df=NAN, p=NAN, d=NAN, note="")
    if min(len(a), len(b)) < 2:
        out["note"] = "n = 1: no spread" if min(len(a), len(b)) == 1 else "no runs"
        return out
    va, vb = a.var(ddof=1), b.var(ddof=1)
    se = math.sqrt(va / len(a) + vb / len(b))
    out["se"] = se
    if se <= TINY * max(abs(out["mean_a"]), abs(out["mean_b"]), 1.0):
        out["note"] = "no spread"
        return out
    # scipy.stats.ttest_ind(b, a, equal_var=False), written out: it warns of precision loss
    # on a group whose runs are all equal (success 1.0), where these formulas are exact
    qa, qb = va / len(a), vb / len(b)
    t = out["difference"] / se
    df = (qa + qb) ** 2 / (qa**2 / (len(a) - 1) + qb**2 / (len(b) - 1))
    out.update(t=t, df=df, p=float(2 * stats.t.sf(abs(t), df)))
    out["d"] = out["difference"] / math.sqrt((va + vb) / 2)
    return out


def paired(a, b) -> dict:
    """Paired t-test of b against a ([n] each, the same runs in the same order)."""
    a, b = np.asarray(a, dtype=float), np.asarray(b, dtype=float)
    keep = np.isfinite(a) & np.isfinite(b)
    a, b = a[keep], b[keep]
    diff = b - a
    out = {"n": len(diff), "mean_a": _mean(a), "mean_b": _mean(b), "difference": _mean(diff)}
    out.update(se=NAN, t=NAN, p=NAN, d=NAN, b_lower=int((diff < 0).sum()), note="")
    if len(diff) < 2:
        out["note"] = "n = 1: no spread" if len(diff) == 1 else "no runs"
        return out
    sd = diff.std(ddof=1)
    out["se"] = sd / math.sqrt(len(diff))
    if sd <= TINY * max(abs(out["mean_a"]), abs(out["mean_b"]), 1.0):
        out["note"] = "no spread"
        return out
    res = stats.ttest_rel(b, a)
    out.update(t=float(res.statistic), p=float(res.pvalue), d=float(diff.mean() / sd))
    return out


def balanced(part: pd.DataFrame, axis: str, others: list[str]) -> tuple[list, bool]:
    """The slices of `part` (rows with the same `others` choices) that hold every choice of
    `axis` present in `part`, and True; where no slice holds them all, every slice with two or
    more choices, and False (an unbalanced average)."""
    levels = part[axis].nunique()
    slices = [s for _, s in part.groupby(others, sort=False, dropna=False)]
    full = [s for s in slices if s[axis].nunique() == levels]
    if full:
        return full, True
    return [s for s in slices if s[axis].nunique() > 1], False


def axis_contrasts(runs: pd.DataFrame, axis: str, others: list[str], metric: str,
                   better: str, eligible: str | None = None,
                   threshold: float = 0.0) -> pd.DataFrame:  # fmt: skip
    """Per scenario, each choice of `axis` against the best one: within every slice of the
    `others` choices that :func:`balanced` keeps, and over those slices together (each choice
    averaged over the others).

    `runs`: one row per distinct run; `better`: ``"low"`` or ``"high"`` (which mean is best);
    with `eligible`, the best is the best of the choices whose mean of that column reaches
    `threshold` (energy / bound ranks only crowds that arrive), where any does.
    Rows: ``scenario``, ``slice``, ``best``, ``other``, then :func:`welch` of other against
    best."""
    rows = []
    pick = (eligible, threshold) if eligible else None
    for place, part in runs.groupby("scenario", sort=False):
        if part[axis].nunique() < 2:
            continue
        slices, full = balanced(part, axis, others)
        for s in slices:
            keys = s.iloc[0]
            label = ", ".join(f"{k}={_text(keys[k])}" for k in others if part[k].nunique() > 1)
            rows += _against_best(s, axis, metric, better, place, label or "the only slice", pick)
        if len(slices) > 1:
            label = f"averaged over {len(slices)} combinations of the others"
            label += "" if full else " (unbalanced)"
            rows += _against_best(pd.concat(slices), axis, metric, better, place, label, pick)
    return pd.DataFrame(rows)


def _against_best(part, axis: str, metric: str, better: str, place, label: str, pick=None):
    means = part.groupby(axis, sort=False)[metric].mean().dropna()
    if means.empty:
        return []
    pool = means
    if pick is not None:
        ok = part.groupby(axis, sort=False)[pick[0]].mean().reindex(means.index) >= pick[1]
        pool = means[ok] if ok.any() else means
    best = pool.idxmin() if better == "low" else pool.idxmax()
    rows = []
    for level in means.index:
        if level == best:
            continue
        test = welch(part.loc[part[axis] == best, metric], part.loc[part[axis] == level, metric])
        rows.append({"axis": axis, "metric": metric, "scenario": place, "slice": label,
                     "best": _text(best), "other": _text(level), **test})  # fmt: skip
    return rows


def _text(v) -> str:
    if isinstance(v, float) and v.is_integer():
        return f"{v:g}"
    return str(v)


def _clean(values) -> np.ndarray:
    v = np.asarray(values, dtype=float)
    return v[np.isfinite(v)]


def _mean(v: np.ndarray) -> float:
    return float(v.mean()) if len(v) else NAN
