"""Tuned against fixed hyperparameters: a retraining study (``circle12_tuned``) cell by cell
beside the fixed-hyperparameter study of the same cells (``study_circle12``), from their
committed tables alone (``crowdexp analyze tuning``).

The cells compared are the fixed study's ``pairs`` grid cells of one frame (egocentric), one per
dynamics, matched with the tuned study's runs of the same choices (:func:`cells.cell_keys`).
Each dynamics has a ``status``:

- ``tuned``: the tuned study holds runs of the cell;
- ``reference``: the sweep's best of the pair is the reference trial, so the tuned preset did
  not train it (its runs would be the fixed ones): the fixed runs stand as its tuned runs, and
  no test is made (the same runs);
- ``not trained yet``: the sweep has a best file, the tuned study no runs of the cell yet;
- ``no best yet``: the sweep has no best file of the pair yet.

Per dynamics and metric (:data:`METRICS`, the final evaluation on unseen seeds with the mean
action): mean ± standard error over seeds on each side, Welch's test of tuned against fixed
(:func:`contrasts.welch`), and each side's convergence against each run's own noise
(:mod:`crowdexp.analysis.study.convergence`, ``converged_own``). Per ranking criterion
(:data:`cells.BETTER`: reward, and energy / bound among the cells where the agents arrive), the
order of the dynamics on each side and the test between the top two (:func:`cells.ranking`);
every two dynamics a side ranks tested against each other (:func:`gaps`, Welch, uncorrected
for the number of tests), and :func:`gap_changes` says which gaps beyond noise tuning removed,
brought, kept or reversed. Where tuning swaps two dynamics (:func:`swaps`, their tests on either
side), a changed order is a changed answer only where a swapped pair differs beyond noise on a
side.
:func:`render` writes ``findings.md``: which answers tuning changed and which it did not.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import pandas as pd

from crowdexp.analysis.runs.final_values import PRIMARY
from crowdexp.analysis.study import cells as sc
from crowdexp.analysis.study.contrasts import NAN, welch
from crowdexp.analysis.study.findings import LABELS, markdown, mean_se, p_is, pval
from crowdexp.errors import ConfigError

# the answers (reward, energy / bound, success, contacts), then how the crowd walks: the path
# an agent takes and its time to goal (a crowd can earn the same reward on other paths)
METRICS = ("reward", "efficiency", "success_rate", "contacts_per_agent", "path_length",
           "time_to_goal")  # fmt: skip
GRID = "pairs"  # the grid of the cells compared, in both studies
ALPHA = 0.05  # a difference is beyond noise below this p
USED = ("tuned", "reference")  # statuses with tuned runs (their own, or the fixed ones)


@dataclass
class Comparison:
    """The tables of a tuned study beside its fixed one."""

    fixed_name: str
    tuned_name: str
    frame: str
    table: pd.DataFrame  # one row per (dynamics, metric)
    rankings: list[dict] = field(default_factory=list)  # per (criterion, side)
    unmatched: list[str] = field(default_factory=list)  # tuned runs of no fixed cell
    sweep: str = ""  # where the best files were read


def _pairs_runs(runs: pd.DataFrame, frame: str) -> pd.DataFrame:
    """The distinct runs of the ``pairs`` grid in `frame`."""
    in_grid = runs["grids"].str.split("+").map(lambda g: GRID in g)
    return runs[in_grid & (runs["frame"] == frame)]


def converged_count(runs: pd.DataFrame) -> str:
    """``k/n`` runs converged against their own noise (``k/n, m untested``)."""
    own = runs["converged_own"] if "converged_own" in runs else pd.Series(dtype="boolean")
    tested = own.dropna()
    text = f"{int(tested.astype(bool).sum())}/{len(runs)}"
    return text + (f", {len(runs) - len(tested)} untested" if len(tested) < len(runs) else "")


def settled(count: str) -> bool:
    """A :func:`converged_count` where every run converged (``-``, no runs: nothing to mark)."""
    if count == "-":
        return True
    k, n = count.split(",")[0].split("/")
    return k == n and "untested" not in count


Study = tuple[str, pd.DataFrame, pd.DataFrame]  # (name, final, curves)


def compare(fixed: Study, tuned: Study, *, best: set[str], reference: set[str],
            frame: str = "egocentric", sweep: str = "") -> Comparison:  # fmt: skip
    """``fixed``, ``tuned``: ``(name, final, curves)`` of each study (the run and curves tables
    of :func:`crowdexp.analysis.runs.table.from_study`; the tuned one may be empty); ``best``:
    the pairs (``<dynamics>-<frame>``) with a best file in the sweep, ``reference`` those whose
    best is the reference trial."""
    fixed_name, fixed_final, fixed_curves = fixed
    tuned_name, tuned_final, tuned_curves = tuned
    f_runs = _pairs_runs(sc.distinct_runs(fixed_final, fixed_curves), frame)
    if f_runs.empty:
        raise ConfigError(f"fixed={fixed_name}: no runs of a {GRID} grid in frame={frame}; "
                          f"allowed: a study with a {GRID} grid (study_circle12)")  # fmt: skip
    if len(tuned_final):
        t_runs = _pairs_runs(sc.distinct_runs(tuned_final, tuned_curves), frame)
    else:
        t_runs = f_runs.iloc[:0]
    f_cells = sc.sort_cells(sc.cell_summary(f_runs), ["dynamics"])
    f_keys, t_keys = _keys(f_runs), _keys(t_runs)
    rows, sides = [], {"fixed": [], "tuned": []}
    for key, (_, cell) in zip(sc.cell_keys(f_cells), f_cells.iterrows(), strict=True):
        pair = f"{cell['dynamics']}-{frame}"
        mine = f_runs[f_keys == key]
        if pair in reference:
            status, theirs = "reference", mine
        elif (t_keys == key).any():
            status, theirs = "tuned", t_runs[t_keys == key]
        else:
            status = "not trained yet" if pair in best else "no best yet"
            theirs = t_runs.iloc[:0]
        sides["fixed"].append(mine)
        if status in USED:
            sides["tuned"].append(theirs)
        for m in METRICS:
            a, b = mine[f"{PRIMARY}.{m}"], theirs[f"{PRIMARY}.{m}"]
            test = welch(a, b)
            if status == "reference":
                test.update(se=NAN, p=NAN, note="the same runs (best = reference)")
            elif status not in USED:
                test["note"] = status
            rows.append({
                "dynamics": cell["dynamics"], "pair": pair, "status": status, "metric": m,
                "fixed_mean": test["mean_a"], "fixed_se": _se(a), "fixed_n": len(mine),
                "tuned_mean": test["mean_b"], "tuned_se": _se(b), "tuned_n": len(theirs),
                "difference": test["difference"], "se": test["se"], "p": test["p"],
                "note": test["note"], "fixed_converged_own": converged_count(mine),
                "tuned_converged_own": converged_count(theirs) if len(theirs) else "-",
            })  # fmt: skip
    unmatched = list(t_runs.loc[~t_keys.isin(sc.cell_keys(f_cells)), "run"])
    comparison = Comparison(fixed_name, tuned_name, frame, pd.DataFrame(rows), [], unmatched,
                            sweep)  # fmt: skip
    side_runs = {side: pd.concat(parts) if parts else f_runs.iloc[:0]
                 for side, parts in sides.items()}  # fmt: skip
    for side, runs in side_runs.items():
        cells = sc.sort_cells(sc.cell_summary(runs), ["dynamics"]) if len(runs) else f_cells[:0]
        tests = {r["metric"]: r for r in sc.ranking(runs, cells, ["dynamics"])} if len(runs) else {}
        for metric in sc.BETTER:
            comparison.rankings.append(
                {
                    "side": side,
                    "metric": metric,
                    "cells": len(cells),
                    "order": order(cells, metric),
                    **tests.get(metric, {}),
                }
            )
    for metric in sc.BETTER:
        fixed_r, tuned_r = (ranking_of(comparison, side, metric) for side in ("fixed", "tuned"))
        for side, r in (("fixed", fixed_r), ("tuned", tuned_r)):
            r["gaps"] = gaps(r["order"], side_runs[side], metric)
        tuned_r["swaps"] = swaps(fixed_r["gaps"], tuned_r["gaps"])
    return comparison


def gap_table(c: Comparison) -> pd.DataFrame:
    """Every side's :func:`gaps`, one row per (criterion, side, two dynamics)."""
    rows = [{"side": r["side"], **g} for r in c.rankings for g in r["gaps"]]
    return pd.DataFrame(rows, columns=["side", "metric", "ahead", "behind", "ahead_mean",
                                       "behind_mean", "lead", "se", "p", "note"])  # fmt: skip


def ranking_of(c: Comparison, side: str, metric: str) -> dict:
    """The ranking of ``c`` on ``side`` (fixed, tuned) by ``metric``."""
    return next(r for r in c.rankings if r["side"] == side and r["metric"] == metric)


def swaps(fixed: list[dict], tuned: list[dict]) -> list[dict]:
    """The pairs of dynamics that tuning swapped (``first`` ahead of ``second`` without tuning,
    behind it with), from each side's :func:`gaps`, with Welch's p between the two on either
    side (``p_fixed``, ``p_tuned``): a swap is beyond noise where either is below :data:`ALPHA`."""
    return [{"first": f["ahead"], "second": f["behind"], "p_fixed": f["p"], "p_tuned": t["p"]}
            for f, t in _matched(fixed, tuned) if f["ahead"] != t["ahead"]]  # fmt: skip


def gaps(ranked: list[str], runs: pd.DataFrame, metric: str) -> list[dict]:
    """Every two dynamics of ``ranked`` (best first by ``metric``), ``ahead`` of ``behind``:
    their means, ``ahead``'s lead (``lead``, in the direction ``metric`` is better, with its
    ``se``) and Welch's ``p`` between their runs (``runs``: one side's)."""
    values = runs[f"{PRIMARY}.{metric}"] if len(runs) else pd.Series(dtype=float)
    sign = 1.0 if sc.BETTER[metric] == "high" else -1.0
    out = []
    for i, ahead in enumerate(ranked):
        for behind in ranked[i + 1 :]:
            test = welch(values[runs["dynamics"] == behind], values[runs["dynamics"] == ahead])
            out.append({"metric": metric, "ahead": ahead, "behind": behind,
                        "ahead_mean": test["mean_b"], "behind_mean": test["mean_a"],
                        "lead": sign * test["difference"], "se": test["se"], "p": test["p"],
                        "note": test["note"]})  # fmt: skip
    return out


def _beyond(gap: dict) -> bool:
    return not pd.isna(gap["p"]) and gap["p"] < ALPHA


def _matched(fixed: list[dict], tuned: list[dict]) -> list[tuple[dict, dict]]:
    """The gaps of the pairs of dynamics both sides rank, as ``(fixed gap, tuned gap)``, in
    the fixed order."""
    tuned_by = {frozenset((g["ahead"], g["behind"])): g for g in tuned}
    pairs = ((f, tuned_by.get(frozenset((f["ahead"], f["behind"])))) for f in fixed)
    return [(f, t) for f, t in pairs if t is not None]


def gap_changes(fixed: list[dict], tuned: list[dict]) -> dict[str, list[tuple[dict, dict]]]:
    """The pairs of dynamics ranked on both sides whose gap (:func:`gaps`) is beyond noise on
    a side, as ``(fixed gap, tuned gap)``: ``removed`` (beyond noise without tuning only),
    ``brought`` (with tuning only), ``kept`` (both, the same one ahead), ``reversed`` (both,
    the other one ahead)."""
    out: dict[str, list[tuple[dict, dict]]] = {k: [] for k in ("removed", "brought", "kept",
                                                              "reversed")}  # fmt: skip
    for f, t in _matched(fixed, tuned):
        if not (_beyond(f) or _beyond(t)):
            continue
        if _beyond(f) and _beyond(t):
            out["kept" if f["ahead"] == t["ahead"] else "reversed"].append((f, t))
        else:
            out["removed" if _beyond(f) else "brought"].append((f, t))
    return out


def _keys(runs: pd.DataFrame) -> pd.Series:
    """:func:`cells.cell_keys`, also of no runs."""
    return sc.cell_keys(runs) if len(runs) else pd.Series(index=runs.index, dtype=str)


def _se(values: pd.Series) -> float:
    v = values.dropna()
    return float(v.std(ddof=1) / len(v) ** 0.5) if len(v) > 1 else NAN


def order(cells: pd.DataFrame, metric: str) -> list[str]:
    """The dynamics of `cells` (:func:`cells.cell_summary` rows), best first by `metric`;
    energy / bound ranks only the cells where at least :data:`cells.ARRIVE` arrive."""
    pool = cells.dropna(subset=[metric])
    if metric == "efficiency":
        pool = pool[pool["success_rate"] >= sc.ARRIVE]
    pool = pool.sort_values(metric, ascending=sc.BETTER[metric] == "low", kind="stable")
    return list(pool["dynamics"])


# ------------------------------------------------------------------------------------ text
def _criterion(metric: str) -> str:
    return "energy / bound" if metric == "efficiency" else metric


def _changed(r) -> bool | None:
    """Tuned against fixed beyond noise (True), within it (False), or untested (None)."""
    return None if pd.isna(r["p"]) else bool(r["p"] < ALPHA)


def coverage_sentence(c: Comparison) -> str:
    by = c.table.drop_duplicates("dynamics").set_index("dynamics")
    parts = []
    said = {"tuned": "trained with the sweep's best",
            "reference": "best = the reference trial, its fixed runs taken as its tuned runs",
            "not trained yet": "a best file, no tuned runs yet",
            "no best yet": f"no best file yet in {c.sweep or 'the sweep'}"}  # fmt: skip
    for status, words in said.items():
        mine = by[by["status"] == status]
        if len(mine):
            names = ", ".join(f"{d} (n = {r.tuned_n})" if status == "tuned" else d
                              for d, r in mine.iterrows())  # fmt: skip
            parts.append(f"{words}: {names}")
    missing = by[~by["status"].isin(USED)].index
    text = f"The {len(by)} {c.frame} cells of {c.fixed_name}: " + "; ".join(parts) + "."
    if len(missing) == len(by):
        text += f" No pair has tuned runs in {c.tuned_name} yet: tuning has answered nothing."
    elif len(missing):
        text += (f" {', '.join(missing)} {'is' if len(missing) == 1 else 'are'} missing from "
                 f"{c.tuned_name}: every answer below covers the other pairs only.")  # fmt: skip
    if c.unmatched:
        text += f" {len(c.unmatched)} tuned run(s) match no fixed cell and are left out."
    return text


def pair_sentence(dynamics: str, rows: pd.DataFrame) -> str:
    status = rows["status"].iloc[0]
    if status == "reference":
        return (f"{dynamics}: its best is the reference trial, so its tuned runs are its fixed "
                f"runs: tuning changed nothing there.")  # fmt: skip
    if status not in USED:
        return f"{dynamics}: not compared ({status})."
    groups: dict[str, list[str]] = {"beyond": [], "within": [], "untested": []}
    for r in rows.itertuples():
        text = (f"{LABELS[r.metric]} {mean_se(r.fixed_mean, r.fixed_se)} → "
                f"{mean_se(r.tuned_mean, r.tuned_se)}")  # fmt: skip
        changed = _changed(r._asdict())
        if changed is None:
            groups["untested"].append(f"{text} ({r.note or 'no p-value'})")
        else:
            groups["beyond" if changed else "within"].append(f"{text}, {p_is(r.p)}")
    bits = []
    if groups["beyond"]:
        bits.append("tuning changed, beyond noise (Welch p < 0.05): " + "; ".join(groups["beyond"]))
    if groups["within"]:
        bits.append("within noise: " + "; ".join(groups["within"]))
    if groups["untested"]:
        bits.append("untested: " + "; ".join(groups["untested"]))
    n = rows.iloc[0]
    return (f"{dynamics} (fixed n = {n['fixed_n']}, tuned n = {n['tuned_n']}, fixed → tuned): "
            + "; ".join(bits) + ".")  # fmt: skip


def convergence_sentence(c: Comparison) -> str:
    by = c.table.drop_duplicates("dynamics")
    bits = [f"{r.dynamics} {r.fixed_converged_own} fixed, {r.tuned_converged_own} tuned"
            + (" (the same runs)" if r.status == "reference" else "")
            for r in by.itertuples() if r.status in USED]  # fmt: skip
    if not bits:
        return "Convergence: no tuned runs to test."
    return ("Convergence against each run's own noise (runs converged / runs): "
            + "; ".join(bits) + ".")  # fmt: skip


def _top_test(r: dict) -> str:
    if "second" not in r:
        return "no runner-up to test" if r.get("best") else "no ranking"
    if r.get("note"):
        return f"top against runner-up untested ({r['note']})"
    word = "beyond noise" if r["p"] < ALPHA else "within noise"
    return (f"top {r['best']} ahead of runner-up {r['second']} by "
            f"{mean_se(abs(r['difference']), r['se'])}, {p_is(r['p'])} ({word})")  # fmt: skip


def ranking_sentences(c: Comparison) -> tuple[list[str], list[str], list[str]]:
    """The sentences on the rankings, and the rankings that tuning changed and did not."""
    out, changed, kept = [], [], []
    for metric in sc.BETTER:
        fixed, tuned = (ranking_of(c, side, metric) for side in ("fixed", "tuned"))
        name = f"the ranking by {_criterion(metric)}"
        if not tuned["order"]:
            out.append(f"By {_criterion(metric)}: fixed {' > '.join(fixed['order']) or '-'}; no "
                       f"tuned cell to rank.")  # fmt: skip
            continue
        common = [d for d in fixed["order"] if d in tuned["order"]]
        both = [d for d in tuned["order"] if d in common]
        where = (
            ""
            if set(tuned["order"]) == set(fixed["order"])
            else (f" (the {len(common)} dynamics both rank: fixed {' > '.join(common) or '-'})")
        )
        text = (f"By {_criterion(metric)}"
                + (f" (cells where at least {sc.ARRIVE:.0%} arrive)" if metric == "efficiency"
                   else "")
                + f": fixed {' > '.join(fixed['order']) or '-'}; tuned "
                  f"{' > '.join(tuned['order'])}{where}. ")  # fmt: skip
        if len(common) < 2:
            text += f"Too few dynamics ranked on both sides ({len(common)}) to compare orders"
        elif both == common:
            text += "Tuning did not change the order"
            kept.append(name)
        else:
            moved = tuned["swaps"]  # not empty: the order changed
            beyond = [s for s in moved if s["p_fixed"] < ALPHA or s["p_tuned"] < ALPHA]
            tests = "; ".join(f"{s['first']} against {s['second']}: {p_is(s['p_fixed'])} fixed, "
                              f"{p_is(s['p_tuned'])} tuned" for s in moved)  # fmt: skip
            text += f"Tuning changed the order ({' > '.join(common)} → {' > '.join(both)})"
            if beyond:
                text += f", beyond noise ({tests})"
                changed.append(name)
            else:
                text += (f", but within noise: no swapped pair differs beyond noise on either "
                         f"side ({tests})")  # fmt: skip
                kept.append(f"{name} (its order moved, within noise)")
        if common and both and common[0] != both[0]:
            text += f"; the top is {both[0]} with tuning, {common[0]} without"
        text += f". Fixed: {_top_test(fixed)}; tuned: {_top_test(tuned)}."
        out.append(text)
    return out, changed, kept


def _listed(items: list[str]) -> str:
    """``a``, ``a and b``, ``a, b and c``."""
    return " and ".join([", ".join(items[:-1]), items[-1]]) if len(items) > 1 else "".join(items)


def gap_sentences(c: Comparison) -> list[str]:
    """Per criterion: the gaps beyond noise between two dynamics on each side, and which of
    them tuning removed, brought, kept or reversed (:func:`gap_changes`)."""
    out = []
    for metric in sc.BETTER:
        fixed, tuned = (ranking_of(c, side, metric) for side in ("fixed", "tuned"))
        if not tuned["order"]:
            continue
        n = max(len(fixed["gaps"]), len(tuned["gaps"]))
        sides = []
        for side, r in (("fixed", fixed), ("tuned", tuned)):
            beyond = [f"{g['ahead']} ahead of {g['behind']} ({p_is(g['p'])})"
                      for g in r["gaps"] if _beyond(g)]  # fmt: skip
            sides.append(f"{side}: {_listed(beyond) or 'none'}")
        moved = gap_changes(fixed["gaps"], tuned["gaps"])
        # a gap is named the way it points where it is beyond noise (brought: with tuning)
        bits = [kind + " " + _listed([f"{g['ahead']} over {g['behind']}" for g in
                                      (t if kind == "brought" else f for f, t in pairs)])
                for kind, pairs in moved.items() if pairs]  # fmt: skip
        out.append(f"Every two dynamics by {_criterion(metric)} (Welch's test between their "
                   f"runs, uncorrected, up to {n} tests a side), the gaps beyond noise: "
                   + "; ".join(sides) + ". Of these gaps tuning "
                   + ("; ".join(bits) if bits else "changed none") + ".")  # fmt: skip
    return out


def answers_sentence(c: Comparison, changed_rankings: list[str], kept_rankings: list[str]) -> str:
    """Which answers tuning changed (beyond noise) and which it did not, metric by metric."""
    changed, kept = list(changed_rankings), list(kept_rankings)
    tuned = c.table[c.table["status"] == "tuned"]
    for m in METRICS:
        rows = tuned[tuned["metric"] == m].to_dict("records")
        moved = [r["dynamics"] for r in rows if _changed(r)]
        held = [r["dynamics"] + (" (untested)" if _changed(r) is None else "") for r in rows
                if not _changed(r)]  # fmt: skip
        changed += [f"{LABELS[m]} of {', '.join(moved)}"] if moved else []
        kept += [f"{LABELS[m]} of {', '.join(held)}"] if held else []
    same = list(c.table.loc[c.table["status"] == "reference", "dynamics"].drop_duplicates())
    if same:
        kept.append(f"every answer of {', '.join(same)} (best = the reference trial)")
    missing = list(c.table.loc[~c.table["status"].isin(USED), "dynamics"].drop_duplicates())
    if not changed and not kept:
        return f"No answer yet: no pair has tuned runs ({', '.join(missing)})."
    text = (f"Tuning changed: {'; '.join(changed) or 'nothing beyond noise'}. It did not "
            f"change: {'; '.join(kept) or '-'}.")  # fmt: skip
    if missing:
        text += f" Not answered yet: {', '.join(missing)} (no tuned runs)."
    return text


def render(c: Comparison) -> str:
    """The whole ``findings.md`` of the comparison."""
    rank_lines, changed, kept = ranking_sentences(c)
    summary = [coverage_sentence(c)]
    summary += [pair_sentence(d, rows) for d, rows in c.table.groupby("dynamics", sort=False)]
    summary += rank_lines
    summary += gap_sentences(c)
    summary.append(convergence_sentence(c))
    summary.append(answers_sentence(c, changed, kept))
    head = ["dynamics", "status", "metric", f"fixed ({c.fixed_name})", f"tuned ({c.tuned_name})",
            "tuned - fixed ± s.e.", "p (Welch)", "n fixed", "n tuned", "note"]  # fmt: skip
    rows = [[r.dynamics, r.status, LABELS[r.metric], mean_se(r.fixed_mean, r.fixed_se),
             mean_se(r.tuned_mean, r.tuned_se), mean_se(r.difference, r.se), pval(r.p),
             r.fixed_n, r.tuned_n, r.note] for r in c.table.itertuples()]  # fmt: skip
    conv = c.table.drop_duplicates("dynamics")
    conv_rows = [[r.dynamics, r.status, r.fixed_converged_own, r.tuned_converged_own]
                 for r in conv.itertuples()]  # fmt: skip
    rank_rows = [[_criterion(r["metric"]), r["side"], " > ".join(r["order"]) or "-",
                  mean_se(r.get("best_mean"), r.get("best_se")) if r.get("best") else "-",
                  _top_test(r)] for r in c.rankings]  # fmt: skip
    gap_rows = [[_criterion(g["metric"]), r["side"], g["ahead"], g["behind"],
                 mean_se(g["lead"], g["se"]), pval(g["p"]),
                 "-" if pd.isna(g["p"]) else ("yes" if _beyond(g) else "no")]
                for r in c.rankings for g in r["gaps"]]  # fmt: skip
    text = [
        f"# Tuned against fixed hyperparameters: {c.tuned_name} against {c.fixed_name}",
        "",
        f"Generated by `crowdexp analyze tuning` from the committed `final.csv` and "
        f"`curves.parquet` of both studies and the sweep's `best/` files: the {c.frame} cells of "
        f"the `{GRID}` grid, one per dynamics. Final evaluation on unseen seeds with the mean "
        f"action; mean ± standard error over seeds; Welch's two-sided test of tuned against "
        f"fixed (p < {ALPHA} is a change beyond noise); a cell of one run has no standard "
        f"error and no test.",
        "",
        "## Summary",
        "",
        *(f"- {s}" for s in summary),
        "",
        "## Cell by cell",
        "",
        markdown(head, rows),
        "",
        "## Rankings of the dynamics",
        "",
        f"Best first; energy / bound ranks only the cells where at least {sc.ARRIVE:.0%} of "
        f"the agents arrive. The test is Welch's between the top two of each side.",
        "",
        markdown(["ranked by", "side", "order", "top: mean ± s.e.", "top against runner-up"],
                 rank_rows),
        "",
        "## Every two dynamics",
        "",
        "Each side's every two ranked dynamics, the one ahead first: its lead (in the direction "
        "the criterion is better) ± s.e. and Welch's test between their runs, uncorrected for "
        f"the number of tests (p < {ALPHA}: beyond noise).",
        "",
        markdown(["ranked by", "side", "ahead", "behind", "lead ± s.e.", "p (Welch)",
                  "beyond noise"], gap_rows),  # fmt: skip
        "",
        "## Convergence",
        "",
        "Per run, its training curve's reward and energy against its own iteration-to-iteration "
        "noise (`converged_own` of `crowdexp analyze study`): runs converged / runs.",
        "",
        markdown(["dynamics", "status", "fixed", "tuned"], conv_rows),
        "",
    ]  # fmt: skip
    return "\n".join(text)
