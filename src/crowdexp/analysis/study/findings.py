"""``findings.md`` of a study: its tables, and sentences that each cite the row they read.

:func:`analyse` computes every table once (:mod:`crowdexp.analysis.study.cells`), and
:func:`render` writes them as Markdown with a summary whose every sentence names its row ids:
``R`` rankings, ``S`` the per-scenario choices (SPEC 9.2), ``C`` contrasts, ``M`` mean action
against sampling, ``V`` the seed-to-seed table, ``X`` the comparison with another study. The
figures (:func:`crowdexp.analysis.figures.study_figures`) draw the same tables.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import pandas as pd

from crowdexp.analysis.study import cells as sc
from crowdexp.analysis.study import convergence as conv

LABELS = {
    "reward": "reward",
    "efficiency": "energy / bound",
    "success_rate": "success",
    "contacts_per_agent": "contacts / agent",
    "energy": "energy [J/kg]",
    "mean_speed": "mean speed [m/s]",
    "path_length": "path length [m]",
    "time_to_goal": "time to goal [s]",
}
GRID_ORDER = ["pairs", "perception", "collision", "exponent"]
LABEL_ORDER = ["scenario", "dynamics", "frame", "perception", "reward.c_c", "reward.c_e"]


@dataclass
class Grid:
    """One grid's cells, row labels and rankings."""

    name: str
    fixed: dict
    labels: list[str]
    runs: pd.DataFrame
    cells: pd.DataFrame
    rankings: list[dict] = field(default_factory=list)


@dataclass
class Analysis:
    """Every table of a study's findings."""

    name: str
    final: pd.DataFrame
    runs: pd.DataFrame  # distinct runs, with the convergence test
    cells: pd.DataFrame
    grids: list[Grid]
    choices: pd.DataFrame
    contrasts: pd.DataFrame
    mean_vs_sampling: pd.DataFrame
    seeds: pd.DataFrame  # cells of two or more runs, seed by seed
    compared: pd.DataFrame | None = None  # cells matched with another study
    compared_name: str = ""
    compared_rankings: list[tuple[list[dict], list[dict]]] = field(default_factory=list)
    compared_seeds: pd.DataFrame | None = None  # matched cells' seed spreads, the same seeds


def analyse(name: str, final: pd.DataFrame, curves: pd.DataFrame, other=None) -> Analysis:
    """All tables of `final`/`curves`; `other`: ``(name, final, curves)`` of a study to put
    beside this one, cell by cell."""
    runs = sc.distinct_runs(final, curves)
    grids = []
    present = list(dict.fromkeys(final["grid"]))
    for g in [*(g for g in GRID_ORDER if g in present), *sorted(set(present) - set(GRID_ORDER))]:
        part, labels = sc.grid_cells(final, runs, g)
        labels = sorted(labels, key=LABEL_ORDER.index)
        cells = sc.sort_cells(sc.cell_summary(part), labels)
        grids.append(Grid(g, sc.fixed_choices(final, g), labels, part, cells))
        for scenario in dict.fromkeys(cells["scenario"]):  # rankings never cross scenarios
            own = [c for c in labels if c != "scenario"] or labels
            mine = cells[cells["scenario"] == scenario]
            for r in sc.ranking(part[part["scenario"] == scenario], mine, own):
                grids[-1].rankings.append({"scenario": scenario, **r})
    analysis = Analysis(name, final, runs, sc.cell_summary(runs), grids, sc.choices(runs),
                        sc.contrasts(runs), sc.mean_vs_sampling(runs),
                        sc.seed_spread(runs))  # fmt: skip
    _number(analysis)
    if other is not None:
        other_name, other_final, other_curves = other
        other_runs = sc.distinct_runs(other_final, other_curves)
        other_cells = sc.cell_summary(other_runs)
        analysis.compared = sc.compare_studies(analysis.cells, other_cells)
        analysis.compared_name = other_name
        if len(analysis.compared):
            analysis.compared_rankings = _compared_rankings(analysis, other_runs, other_cells)
            analysis.compared_seeds = sc.compare_seed_spread(runs, other_runs)
    return analysis


def _compared_rankings(a: Analysis, other_runs, other_cells):
    """Per scenario, the rankings of the matched cells in each study."""
    out = []
    matched = a.compared
    for scenario in dict.fromkeys(matched["scenario"]):
        keys = matched.loc[matched["scenario"] == scenario, sc.CELL]
        labels = [c for c in sc.AXES if keys[c].nunique() > 1] or ["perception"]
        sides = []
        for runs, cells in ((a.runs, a.cells), (other_runs, other_cells)):
            mine = cells[sc.cell_keys(cells).isin(sc.cell_keys(keys))]
            sides.append(sc.ranking(runs, mine.reset_index(drop=True), labels))
        out.append((scenario, labels, *sides))
    return out


def _number(a: Analysis) -> None:
    """Row ids: R<k> rankings, S<k> choices, C<k> contrasts, M<k> mean against sampling,
    V<k> the seed-to-seed table."""
    k = 1
    for g in a.grids:
        for r in g.rankings:
            r["id"] = f"R{k}"
            k += 1
    a.choices.insert(0, "id", [f"S{i + 1}" for i in range(len(a.choices))])
    if len(a.contrasts):
        a.contrasts.insert(0, "id", [f"C{i + 1}" for i in range(len(a.contrasts))])
    a.mean_vs_sampling.insert(0, "id", [f"M{i + 1}" for i in range(len(a.mean_vs_sampling))])
    a.seeds.insert(0, "id", [f"V{i + 1}" for i in range(len(a.seeds))])


# ------------------------------------------------------------------------------------ text
def num(v, digits: int = 3) -> str:
    if v is None or (isinstance(v, float) and not math.isfinite(v)):
        return "-"
    return f"{v:.{digits}g}"


def mean_se(mean, se) -> str:
    if mean is None or not math.isfinite(mean):
        return "-"
    return f"{mean:.3g} ± {se:.2g}" if se is not None and math.isfinite(se) else f"{mean:.3g}"


def pval(p) -> str:
    if p is None or not math.isfinite(p):
        return "-"
    return "< 0.001" if p < 0.001 else f"{p:.2g}"


def p_is(p) -> str:
    """``p = 0.02``, ``p < 0.001`` or ``no p-value``."""
    if p is None or not math.isfinite(p):
        return "no p-value"
    return "p < 0.001" if p < 0.001 else f"p = {p:.2g}"


def markdown(head: list[str], rows: list[list]) -> str:
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    lines += ["| " + " | ".join(str(c) for c in row) + " |" for row in rows]
    return "\n".join(lines)


def cells_table(cells: pd.DataFrame, labels: list[str]) -> str:
    """One row per cell: its choices, mean ± s.e. of every metric, n and converged (against the
    seed spread, and against each run's own noise)."""
    head = [*labels, *(LABELS[m] for m in sc.SHOWN), "n", "converged", "converged (own noise)"]
    rows = [[*(sc.cell_text(c[k]) for k in labels),
             *(mean_se(c[m], c[f"{m}.se"]) for m in sc.SHOWN),
             c["n"], c["converged"], c.get("converged_own", "?")]
            for _, c in cells.iterrows()]  # fmt: skip
    return markdown(head, rows)


def rankings_table(rankings: list[dict], table_of: dict) -> str:
    head = ["id", "table", "scenario", "ranked by", "best", "mean ± s.e.", "n", "converged",
            "runner-up", "mean ± s.e.", "n", "converged", "difference ± s.e.", "p (Welch)",
            "rests on non-converged"]  # fmt: skip
    rows = []
    for r in rankings:
        if r["best"] is None:
            rows.append([r["id"], table_of[r["id"]], r["scenario"], _by(r["metric"]), r["note"],
                         *["-"] * 10])  # fmt: skip
            continue
        second = "second" in r
        rows.append([
            r["id"], table_of[r["id"]], r["scenario"], _by(r["metric"]), r["best"],
            mean_se(r["best_mean"], r["best_se"]), r["best_n"], r["best_converged"],
            r.get("second", "-"),
            mean_se(r["second_mean"], r["second_se"]) if second else "-",
            r.get("second_n", "-"), r.get("second_converged", "-"),
            mean_se(r["difference"], r["se"]) if second else "-",
            pval(r["p"]) if second else "-",
            "**yes**" if r["rests_on_unconverged"] else "no",
        ])  # fmt: skip
    return markdown(head, rows)


def _by(metric: str) -> str:
    return f"energy / bound (success ≥ {sc.ARRIVE:.0%})" if metric == "efficiency" else metric


def ranking_sentences(rankings: list[dict], what: str) -> list[str]:
    out = []
    scenarios = list(dict.fromkeys(r["scenario"] for r in rankings))
    if len(scenarios) > 1:
        for s in scenarios:
            out += ranking_sentences([r for r in rankings if r["scenario"] == s], f"{what}, {s}")
        return out
    by = {r["metric"]: r for r in rankings}
    for metric in ("efficiency", "reward"):
        r = by.get(metric)
        if r is None:
            continue
        if r["best"] is None:
            out.append(f"{what}: no ranking by {_criterion(metric)}: {r['note']} [{r['id']}].")
            continue
        text = (f"{what}, by {_criterion(metric)}"
                + (f" (among the {r['cells']} cells where at least {sc.ARRIVE:.0%} arrive)"
                   if metric == "efficiency" else "")
                + f": best {r['best']} ({mean_se(r['best_mean'], r['best_se'])}, "
                  f"{_n(r['best_n'])})")  # fmt: skip
        if "second" in r:
            text += (
                f", then {r['second']} ({mean_se(r['second_mean'], r['second_se'])}); "
                f"difference {mean_se(r['difference'], r['se'])}, " + _verdict(r)
            )
        else:
            text += ", the only cell"
        text += f" [{r['id']}]."
        if r["rests_on_unconverged"]:
            shaky = [f"{r[k]} ({r[k + '_converged']})" for k in ("best", "second")
                     if k in r and r[k + "_converged"] != "yes"]  # fmt: skip
            text += " This ranking rests on cells not shown to have converged: " + ", ".join(shaky)
            text += "."
        out.append(text)
    e, w = by.get("efficiency"), by.get("reward")
    if e and w and e["best"] is not None and w["best"] is not None:
        if e["best"] == w["best"]:
            out.append(f"{what}: reward and energy / bound pick the same best cell, "
                       f"{e['best']} [{e['id']}, {w['id']}].")  # fmt: skip
        else:
            out.append(f"{what}: reward and energy / bound disagree: {w['best']} by reward, "
                       f"{e['best']} by energy / bound [{e['id']}, {w['id']}].")  # fmt: skip
    return out


def _criterion(metric: str) -> str:
    return "energy / bound" if metric == "efficiency" else metric


def _n(n) -> str:
    return "n = 1, no spread" if n == 1 else f"n = {n}"


def _verdict(r) -> str:
    if r.get("note"):
        return f"no test ({r['note']})"
    p = r["p"]
    if not math.isfinite(p):
        return "no test"
    word = "within noise" if p >= 0.05 else "a difference beyond noise"
    return f"{p_is(p)} (Welch, {word})"


def failing_sentence(cells: pd.DataFrame, labels: list[str], what: str) -> str | None:
    low = cells[cells["success_rate"] < sc.ARRIVE]
    if low.empty:
        return None
    parts = [f"{sc.cell_label(c, labels)} ({mean_se(c['success_rate'], c['success_rate.se'])})"
             for _, c in low.iterrows()]  # fmt: skip
    return (f"{what}: below {sc.ARRIVE:.0%} success, so not ranked by energy / bound (their "
            f"agents that do not arrive spend energy until the time limit): " + ", ".join(parts)
            + ".")  # fmt: skip


def convergence_section(a: Analysis) -> tuple[list[str], list[str]]:
    """The rule, the count and the runs that have not converged; and the summary's sentence."""
    runs = a.runs
    tested = runs["converged"].notna()
    still = runs[tested & ~runs["converged"].fillna(True).astype(bool)]
    own = (runs.get("reward.tolerance_from") == "own noise (n = 1)") & tested
    lines = [
        f"Per run, on its training curve (sampled actions): a straight line through the last "
        f"{conv.TAIL:.0%} of the iterations (at least {conv.MIN_TAIL}) gives the slope of reward "
        f"and of energy, its p-value and the drift (slope x tail length); the step is the mean "
        f"of the last tenth minus that of the tenth before. A metric is still moving when the "
        f"slope differs from zero (p < {conv.ALPHA}) and the drift or the step exceeds the "
        f"tolerance: the seed-to-seed standard deviation of the tail mean in the run's cell, or, "
        f"in a cell of one run, the run's own noise about its line. A run has converged when "
        f"neither reward nor energy is moving; `converged` in the tables: `yes`, `no (k/n)` "
        f"(k of the cell's n runs still moving), `?` (a curve too short to test). Every run's "
        f"numbers: `convergence.csv`.",
        "",
    ]
    if own.any():
        lines += [f"{int(own.sum())} run(s) are alone in their cell: no seed-to-seed spread, "
                  f"their test uses their own noise.", ""]  # fmt: skip
    rows = []
    for _, r in still.iterrows():
        rows.append(
            [
                r["run"],
                *(
                    f"{num(r[f'{m}.drift'])} / {num(r[f'{m}.step'])} / {num(r[f'{m}.tolerance'])}"
                    + (" **moving**" if r[f"{m}.moving"] else "")
                    for m in conv.CURVE_METRICS
                ),
            ]
        )
    if rows:
        lines += [markdown(["run", "reward: drift / step / tolerance",
                            "energy: drift / step / tolerance"], rows), ""]  # fmt: skip
    n_reward = int(runs["reward.moving"].fillna(False).sum()) if "reward.moving" in runs else 0
    n_energy = int(runs["energy.moving"].fillna(False).sum()) if "energy.moving" in runs else 0
    cells_ok = int((a.cells["converged"] == "yes").sum())
    sentence = (f"Convergence: {len(still)} of the {int(tested.sum())} tested distinct runs have "
                f"not converged (reward still moving in {n_reward}, energy in {n_energy}); "
                f"{cells_ok} of {len(a.cells)} cells have every run converged (section "
                f"Convergence).")  # fmt: skip
    if (~tested).any():
        sentence += f" {int((~tested).sum())} run(s) have curves too short to test."
    own_sentence = _own_noise_sentence(a, tested)
    if own_sentence:
        lines += [own_sentence, ""]
        sentence += " " + own_sentence
    return lines, [sentence]


def _own_noise_sentence(a: Analysis, tested: pd.Series) -> str:
    """The test against each run's own iteration-to-iteration noise, in one sentence."""
    runs = a.runs
    if "converged_own" not in runs:
        return ""
    still = tested & ~runs["converged_own"].fillna(True).astype(bool)
    n_reward = int(runs["reward.moving_own"].fillna(False).sum())
    n_energy = int(runs["energy.moving_own"].fillna(False).sum())
    cells_ok = int((a.cells.get("converged_own") == "yes").sum())
    return (f"Against each run's own noise alone (its residual standard deviation about the "
            f"tail's line as the tolerance): {int(still.sum())} of the {int(tested.sum())} are "
            f"still moving (reward in {n_reward}, energy in {n_energy}), and {cells_ok} of "
            f"{len(a.cells)} cells have every run converged (`converged (own noise)` in the "
            f"tables).")  # fmt: skip


def choices_table(part: pd.DataFrame) -> str:
    head = ["id", "axis", "choice", "over", *(LABELS[m] for m in sc.SHOWN), "n", "converged"]
    rows = [[c["id"], c["axis"], c["choice"], c["over"],
             *(mean_se(c[m], c[f"{m}.se"]) for m in sc.SHOWN), c["n"], c["converged"]]
            for _, c in part.iterrows()]  # fmt: skip
    return markdown(head, rows)


def contrasts_table(part: pd.DataFrame) -> str:
    head = ["id", "scenario", "slice", "metric", "best", "other", "other - best ± s.e.", "d",
            "p (Welch)", "n best", "n other", "note"]  # fmt: skip
    rows = [[c["id"], c["scenario"], c["slice"], LABELS[c["metric"]], c["best"], c["other"],
             mean_se(c["difference"], c["se"]), num(c["d"], 2), pval(c["p"]), c["n_a"], c["n_b"],
             c["note"]] for _, c in part.iterrows()]  # fmt: skip
    return markdown(head, rows)


def contrast_sentences(a: Analysis) -> list[str]:
    out = []
    if a.contrasts.empty:
        return out
    for (axis, scenario), part in a.contrasts.groupby(["axis", "scenario"], sort=False):
        for metric, rows in part.groupby("metric", sort=False):
            avg = rows[rows["slice"].str.startswith("averaged")]
            use = avg if len(avg) else rows
            tested = use[use["p"].notna()]
            beyond = tested[tested["p"] < 0.05]
            ids = ", ".join(use["id"])
            where = "averaged over the others" if len(avg) else "in its slice"
            text = (f"{axis} on {scenario} by {_criterion(metric)}, {where}: best "
                    f"{use['best'].iloc[0]}; {len(beyond)} of its {len(use)} contrasts "
                    f"differ beyond noise (p < 0.05)")  # fmt: skip
            if len(beyond):
                text += (
                    " ("
                    + ", ".join(
                        f"{r.other}: {mean_se(r.difference, r.se)}, {p_is(r.p)}"
                        for r in beyond.itertuples()
                    )
                    + ")"
                )
            if len(tested) < len(use):
                text += f"; {len(use) - len(tested)} untested (no spread)"
            out.append(text + f" [{ids}].")
    return out


def mvs_table(t: pd.DataFrame) -> str:
    head = ["id", "runs", "metric", "mean action", "sampled", "sampled - mean ± s.e.", "d_z",
            "p (paired t)", "n", "sampled lower in"]  # fmt: skip
    rows = [[r["id"], r["runs"], LABELS[r["metric"]], num(r["mean_a"]), num(r["mean_b"]),
             mean_se(r["difference"], r["se"]), num(r["d"], 2), pval(r["p"]), r["n"],
             f"{r['b_lower']}/{r['n']}"] for _, r in t.iterrows()]  # fmt: skip
    return markdown(head, rows)


def mvs_sentences(t: pd.DataFrame) -> list[str]:
    out = []
    for name, part in t.groupby("runs", sort=False):
        if name.startswith("scenario="):
            continue
        by = part.set_index("metric")
        bits = []
        for m in ("efficiency", "success_rate", "contacts_per_agent", "mean_speed", "reward"):
            r = by.loc[m]
            if r["n"] == 0:
                continue
            if r["note"] == "no spread":
                bits.append(f"{LABELS[m]} the same in both modes in every run [{r['id']}]")
                continue
            word = "higher" if r["difference"] > 0 else "lower"
            size = mean_se(abs(r["difference"]), r["se"])
            bits.append(f"{LABELS[m]} {word} with sampling by {size}"
                        f" ({p_is(r['p'])}; sampled lower in {r['b_lower']} of {r['n']} runs) "
                        f"[{r['id']}]")  # fmt: skip
        if bits:
            n = int(by["n"].max())
            out.append(f"Sampling against the mean action, paired over {name} (n = {n}): "
                       + "; ".join(bits) + ".")  # fmt: skip
    return out


def compare_section(a: Analysis) -> tuple[list[str], list[str]]:
    m = a.compared
    other = a.compared_name
    if m is None:
        return [], []
    if m.empty:
        s = f"No cell of {a.name} has the same choices as a cell of {other} [X]."
        return [s, ""], [s]
    labels = [c for c in sc.CELL if m[c].nunique() > 1] or ["scenario"]
    head = [*labels]
    for metric in ("efficiency", "reward", "success_rate"):
        head += [f"{LABELS[metric]} ({a.name})", f"{LABELS[metric]} ({other})"]
    head += [f"n ({a.name})", f"n ({other})", f"converged ({a.name})", f"converged ({other})"]
    rows = []
    for _, c in m.iterrows():
        row = [sc.cell_text(c[k]) for k in labels]
        for metric in ("efficiency", "reward", "success_rate"):
            row += [mean_se(c[metric], c[f"{metric}.se"]),
                    mean_se(c[f"{metric}.compared"], c[f"{metric}.se.compared"])]  # fmt: skip
        row += [c["n"], c["n.compared"], c["converged"], c["converged.compared"]]
        rows.append(row)
    lines = [f"{len(m)} cells of {a.name} have the same choices (scenario, perception, frame, "
             f"dynamics, c_c, c_e) as a cell of {other}. Mean action, mean ± s.e. over seeds.",
             "", markdown(head, rows), ""]  # fmt: skip
    sentences = []
    k = 1
    for scenario, _labels, mine, theirs in a.compared_rankings:
        rank_rows = []
        for r_a, r_b in zip(mine, theirs, strict=True):
            rid = f"X{k}"
            k += 1
            rank_rows.append([rid, scenario, _criterion(r_a["metric"]),
                              _best_text(r_a), _best_text(r_b)])  # fmt: skip
            if r_a["best"] is None or r_b["best"] is None:
                s = (
                    f"{scenario}, matched cells, by {_criterion(r_a['metric'])}: "
                    f"{_best_text(r_a)} in {a.name}, {_best_text(r_b)} in {other} [{rid}]."
                )
            else:
                same = "the same answer" if r_a["best"] == r_b["best"] else "different answers"
                s = (f"{scenario}, matched cells, by {_criterion(r_a['metric'])}: best "
                     f"{_best_text(r_a)} in {a.name}, {_best_text(r_b)} in {other}: {same} "
                     f"[{rid}].")  # fmt: skip
            sentences.append(s)
        lines += [markdown(["id", "scenario", "ranked by", f"best ({a.name})", f"best ({other})"],
                           rank_rows), ""]  # fmt: skip
    seed_lines, seed_sentence = _compared_seeds(a, f"X{k}")
    return lines + seed_lines, sentences + seed_sentence


def _compared_seeds(a: Analysis, rid: str) -> tuple[list[str], list[str]]:
    """The matched cells' seed-to-seed spreads of energy / bound over the seeds both studies
    ran, side by side, and the sentence that compares them."""
    t, other = a.compared_seeds, a.compared_name
    if t is None or t.empty:
        return [], []
    labels = [c for c in sc.CELL if t[c].nunique() > 1] or ["scenario"]
    rows = [[*(sc.cell_text(r[c]) for c in labels), r["seeds"].replace(" ", ", "),
             num(r["spread"], 2), num(r["spread.compared"], 2)]
            for _, r in t.iterrows()]  # fmt: skip
    lines = [f"{rid}: seed to seed, the matched cells with two or more seeds in both studies: the "
             f"spread (largest - smallest) of energy / bound over the seeds both ran.", "",
             markdown([*labels, "seeds", f"spread ({a.name})", f"spread ({other})"], rows),
             ""]  # fmt: skip
    mine, theirs = t["spread"], t["spread.compared"]
    less = int((mine < theirs).sum())
    cells = f"{len(t)} cell" + ("" if len(t) == 1 else "s")
    sentence = (f"Seed to seed, matched cells, energy / bound over the seeds both studies ran: in "
                f"the {cells} with two or more, a cell's seeds differ by "
                f"{num(mine.min(), 2)}-{num(mine.max(), 2)} (median {num(mine.median(), 2)}) in "
                f"{a.name} and by {num(theirs.min(), 2)}-{num(theirs.max(), 2)} (median "
                f"{num(theirs.median(), 2)}) in {other}; less in {a.name} in {less} of the "
                f"{len(t)} [{rid}].")  # fmt: skip
    return lines, [sentence]


def _seed_labels(cells: pd.DataFrame) -> list[str]:
    return [c for c in sc.CELL[1:] if cells[c].nunique() > 1] or ["perception", "frame", "dynamics"]


def _spread(v: float) -> str:
    return f"{v:.0f}" if abs(v) >= 100 else num(v, 2)


def _by_seed(r: pd.Series, metric: str) -> str:
    """``1.055 / 1.052 (0.0031)``: the values in seed order, then their spread."""
    values = " / ".join(num(v, 4) for v in r[f"{metric}.values"])
    return f"{values} ({_spread(r[f'{metric}.spread'])})"


def _comparable(part: pd.DataFrame, metric: str) -> tuple[pd.DataFrame, str]:
    """The cells whose spreads of `metric` compare: all of them, or for reward, where the
    reward coefficients differ, the cells of the most frequent coefficients (and the words
    that say so)."""
    coefficients = part[sc.REWARD_AXES].map(sc.cell_text).agg(", ".join, axis=1)
    if metric != "reward" or coefficients.nunique() == 1:
        return part, ""
    common = coefficients.value_counts(sort=True).index[0]
    pool = part[coefficients == common]
    named = ", ".join(f"{c}={v}" for c, v in zip(sc.REWARD_AXES, common.split(", "), strict=True))
    return pool, f" (the {len(pool)} cells with {named})"


def seeds_section(a: Analysis) -> tuple[list[str], list[str]]:
    """Every cell of two or more runs, seed by seed, and the spread of its seeds; per scenario,
    the summary's sentence: the range and median of the spreads, and the widest cell."""
    t = a.seeds
    if t.empty:
        return [], []
    lines = [
        "Each cell of two or more runs: every seed's final numbers (mean action), in seed order, "
        "and in brackets their spread (largest - smallest). Two cells whose difference is within "
        "the spread of their seeds are not ranked by one seed each.",
        "",
    ]
    sentences = []
    for scenario, part in t.groupby("scenario", sort=False):
        labels = _seed_labels(part)
        head = ["id", *labels, "seeds", *(LABELS[m] for m in sc.SEEDED)]
        rows = [
            [r["id"], *(sc.cell_text(r[c]) for c in labels), r["seeds"].replace(" ", ", "),
             *(_by_seed(r, m) for m in sc.SEEDED)]
            for _, r in part.iterrows()
        ]  # fmt: skip
        lines += [f"### {scenario}", "", markdown(head, rows), ""]
        spans, widest = [], {}
        for m in sc.SEEDED:
            pool, where = _comparable(part, m)
            s = pool[f"{m}.spread"]
            spans.append(f"{LABELS[m]}{where} by {_spread(s.min())}-{_spread(s.max())} "
                         f"(median {_spread(s.median())})")  # fmt: skip
            if s.max() > 0:  # no widest cell where every cell's seeds agree
                w = pool.loc[s.idxmax()]
                widest.setdefault(f"{sc.cell_label(w, labels)} [{w['id']}]", []).append(LABELS[m])
        if len(widest) == 1 and len(next(iter(widest.values()))) == len(sc.SEEDED):
            wide = f"; the widest in all {len(sc.SEEDED)}: {next(iter(widest))}"
        elif widest:
            wide = "; the widest: " + ", ".join(f"{cell} in {' and '.join(ms)}"
                                                for cell, ms in widest.items())  # fmt: skip
        else:
            wide = ""
        sentences.append(
            f"Seed to seed on {scenario} (mean action, the {len(part)} cells with two or more "
            f"runs), the seeds of a cell differ in " + ", ".join(spans) + f"{wide}."
        )
    return lines, sentences


def _best_text(r: dict) -> str:
    if r["best"] is None:
        return r["note"]
    text = f"{r['best']} ({mean_se(r['best_mean'], r['best_se'])}, {_n(r['best_n'])}"
    return (
        text + ("" if r["best_converged"] == "yes" else f", converged {r['best_converged']}") + ")"
    )


def _grid_title(g: Grid) -> str:
    fixed = ", ".join(f"{k}={sc.cell_text(v)}" for k, v in g.fixed.items() if k not in g.labels)
    return f"Grid {g.name}: {' x '.join(g.labels)}" + (f" ({fixed})" if fixed else "")


def render(a: Analysis) -> str:
    """The whole ``findings.md``."""
    n_rows, n_runs = len(a.final), len(a.runs)
    iters = sorted(set(a.final["iterations"].dropna().astype(int)))
    summary, body = [], []
    conv_lines, conv_sentences = convergence_section(a)
    summary += conv_sentences
    table_of = {}
    for g in a.grids:
        for r in g.rankings:
            table_of[r["id"]] = f"grid {g.name}"
    body += ["## Rankings", "",
             f"Best and runner-up cell of each grid, by energy / bound among the cells where at "
             f"least {sc.ARRIVE:.0%} of the agents arrive (an agent that never arrives spends "
             f"energy until the time limit, so a crowd that stands still looks cheap), and by "
             f"reward (the sweep's objective, SPEC 9.1); Welch's test between the two.", "",
             rankings_table([r for g in a.grids for r in g.rankings], table_of), ""]  # fmt: skip
    for g in a.grids:
        what = f"Grid {g.name}"
        summary += ranking_sentences(g.rankings, what)
        fail = failing_sentence(g.cells, g.labels, what)
        if fail:
            summary.append(fail)
        body += [f"## {_grid_title(g)}", "", cells_table(g.cells, g.labels), ""]
    body += ["## Each choice averaged over the others, and the best combination (SPEC 9.2)", "",
             "Per scenario and axis: the runs of the slices of the other choices that hold "
             "every choice of the axis (`over`: how many such slices), mean ± s.e. over those "
             "runs; then the best cell by energy / bound (success ≥ "
             f"{sc.ARRIVE:.0%}) and by reward.", ""]  # fmt: skip
    for scenario, part in a.choices.groupby("scenario", sort=False):
        body += [f"### {scenario}", "", choices_table(part), ""]
        summary += _choice_sentences(scenario, part)
    body += ["## Contrasts per design axis (Welch, independent runs)", "",
             "Within each slice of the other choices, and over the slices together: each "
             "choice against the best one (energy / bound: the best among the choices whose "
             f"runs reach {sc.ARRIVE:.0%} success on average); the difference other - best, its "
             "standard error, Cohen's d (difference over the root mean square of the two "
             "standard deviations), Welch's two-sided p and the run counts.", ""]  # fmt: skip
    if len(a.contrasts):
        for axis, part in a.contrasts.groupby("axis", sort=False):
            body += [f"### {axis}", "", contrasts_table(part), ""]
    summary += contrast_sentences(a)
    body += [
        "## Mean action against sampling (paired t-test over the distinct runs)",
        "",
        "The same trained policies evaluated both ways; each distinct run once (a run that "
        "several grids share is one pair).",
        "",
        mvs_table(a.mean_vs_sampling),
        "",
    ]
    summary += mvs_sentences(a.mean_vs_sampling)
    cmp_lines, cmp_sentences = compare_section(a)
    if cmp_lines:
        body += [f"## Compared with {a.compared_name}", "", *cmp_lines]
        summary += cmp_sentences
    seed_lines, seed_sentences = seeds_section(a)
    if seed_lines:
        body += ["## Seed to seed", "", *seed_lines]
        summary += seed_sentences
    body += ["## Convergence", "", *conv_lines]
    head = [
        f"# Findings of {a.name}",
        "",
        f"Generated by `crowdexp analyze study` from `final.csv` and `curves.parquet` alone: "
        f"{n_rows} rows, {n_runs} distinct runs (a run that several grids share is counted "
        f"once), {', '.join(map(str, iters))} training iterations. Final evaluation on unseen "
        f"seeds with the mean action unless said otherwise; mean ± standard error over seeds; "
        f"n = runs; a cell of one run has no standard error. Ids in brackets name the rows "
        f"each sentence reads.",
        "",
        "## Summary",
        "",
        *(f"- {s}" for s in summary),
        "",
    ]
    return "\n".join(head + body)


def summary_lines(text: str) -> list[str]:
    """The bullet lines of the ``## Summary`` section of a rendered ``findings.md``."""
    part = text.split("## Summary", 1)[1].split("\n## ", 1)[0]
    return [line for line in part.splitlines() if line.startswith("- ")]


def _choice_sentences(scenario: str, part: pd.DataFrame) -> list[str]:
    out = []
    for axis, rows in part.groupby("axis", sort=False):
        if axis.startswith("best by"):
            r = rows.iloc[0]
            mark = "" if r["converged"] == "yes" else f"; converged {r['converged']}"
            out.append(f"{scenario}: the {axis} is {r['choice']} (energy / bound "
                       f"{mean_se(r['efficiency'], r['efficiency.se'])}, reward "
                       f"{mean_se(r['reward'], r['reward.se'])}, n = {r['n']}{mark}) "
                       f"[{r['id']}].")  # fmt: skip
            continue
        ok = rows[rows["success_rate"] >= sc.ARRIVE]
        pool = ok if len(ok) else rows
        e = pool.loc[pool["efficiency"].idxmin()]
        none = "" if len(ok) else f"; no choice reaches {sc.ARRIVE:.0%} success"
        text = (f"{scenario}, {axis} averaged over the others (over {rows['over'].iloc[0]}): "
                f"lowest energy / bound {e['choice']} "
                f"({mean_se(e['efficiency'], e['efficiency.se'])}{none}) [{e['id']}]")  # fmt: skip
        cited = [e["id"]]
        if axis in sc.REWARD_AXES:
            text += " (rewards under different coefficients do not compare)"
        else:
            w = rows.loc[rows["reward"].idxmax()]
            text += (f", highest reward {w['choice']} ({mean_se(w['reward'], w['reward.se'])}) "
                     f"[{w['id']}]")  # fmt: skip
            cited.append(w["id"])
        shaky = rows[rows["id"].isin(cited) & (rows["converged"] != "yes")]
        if len(shaky):
            text += "; not converged: " + ", ".join(
                f"{r.choice} ({r.converged})" for r in shaky.itertuples()
            )
        out.append(text + ".")
    return out
