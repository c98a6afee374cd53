"""Every figure and findings file of the analysis, drawn from the run and curves tables
(:mod:`crowdexp.analysis.runs.table`) on the plotting layer :mod:`crowdexp.viz.plot`.

Whatever the source (run directories, a study's committed tables, a sweep's trials), the input
is the same two tables; each family of figures below takes them. Error bars and bands are
standard errors over runs (seeds) or, for a sweep's trials, over the objective's window of
iterations. Figures are built on ``matplotlib.figure.Figure`` with an Agg canvas (no pyplot);
each family keeps its resolution (:data:`~crowdexp.viz.plot.PAPER_DPI`, :data:`DPI`).

- :func:`make_figures` (``crowdexp figures``, the run directories under some roots): the top-5
  sweep trials per (dynamics, frame) (``sweep_top5``), the energy of each design choice per
  scenario (``choice_energy_<scenario>``), training curves (``training_curves_<scenario>``
  and ``_zoom``), the exponent and collision studies and the scenarios; each run's ``value``
  plotted (:data:`~crowdexp.analysis.runs.final_values.VALUES`: its final evaluation on unseen
  seeds with the mean action by default, ``sampled``, or ``tail``, the mean over the last 5 % of
  its training iterations), and each title says which. The sweep's bars show the tail (a sweep
  ranks its trials by it). A figure without data is a line naming what is missing; PNG and PDF.
- :func:`study_figures` (``crowdexp analyze study``, a study preset's tables): per grid
  ``<grid>.png`` (each cell's reward, energy / straight-line bound, success, contacts per
  agent, energy and mean speed; hatched: not converged; n per bar) and ``curves_<grid>.png``
  (training reward and energy, full and zoomed to the last half; a curve whose range dwarfs the
  rest gets its own panel); per scenario ``choices_<scenario>.png`` (SPEC 9.2's form: each
  choice averaged over the others, and the best cells); ``mean_vs_sampling.png`` (the paired
  difference sampled - mean action); ``compare.png`` (with another study: the matched cells
  against each other); ``findings.md`` (:mod:`crowdexp.analysis.study.findings`) and its tables
  as CSV: ``convergence.csv``, ``cells.csv``, ``rankings.csv``, ``choices.csv``,
  ``contrasts.csv``, ``mean_vs_sampling.csv``, ``seeds.csv`` (and ``compare.csv``,
  ``compare_seeds.csv``). A study with only a few runs gets the same files, with missing
  standard errors and tests said to be missing.
- :func:`tuning_files` (``crowdexp analyze tuning``, a tuned study beside its fixed one,
  :mod:`crowdexp.analysis.study.tuning`): ``tuning.png`` (per metric, each dynamics' fixed and
  tuned bars with their standard errors), ``comparison.csv``, ``pairwise.csv`` (every two
  dynamics of a side) and ``findings.md``.
- :func:`sweep_top5_bars` (``crowdexp analyze sweep``, sweeps side by side): per pair
  ``top5_<pair>.png``, ranks 1-5 of every sweep; :func:`campaign_top5_bars` (a tuning
  campaign): ``top5.png``, a column per pair, the reference trial hatched.

Shared drawing: :func:`se_bars` (bars with their standard errors, some hatched),
:func:`trial_numbers`, :func:`figure_legend`, :func:`palette`.
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pandas as pd
import seaborn as sns
from matplotlib.ticker import MaxNLocator

from crowdexp.analysis.runs.final_values import (
    PRIMARY,
    SHORT_LABELS,
    TAIL,
    VALUE_LABELS,
    VALUES,
    as_metrics,
    tail_rows,
)
from crowdexp.analysis.runs.table import TOP, combination, main_study, study_runs, top_trials
from crowdexp.analysis.study import cells as sc
from crowdexp.analysis.study import findings, tuning
from crowdexp.analysis.study.cells import sort_cells
from crowdexp.analysis.study.convergence import TEST_COLUMNS
from crowdexp.analysis.study.findings import Analysis, Grid, analyse, render
from crowdexp.analysis.study.tuning import Comparison
from crowdexp.errors import check_choice
from crowdexp.fileio import write_csv, write_text
from crowdexp.viz import plot
from crowdexp.viz.plot import LABELS, METRIC_LABELS, PAPER_DPI

BEST_MIN_SUCCESS = 0.9  # the "best combination" is the lowest energy among those this successful
PALETTE = "colorblind"
STYLES = ["-", "--", ":", "-."]
HATCH = "///"  # a cell that has not converged
DWARF = 3.0  # a curve whose range is this many times the others' gets its own panel
DPI = 100  # PNG only; the study's figures are many panels, kept light and quick to write
Result = list[Path] | str  # written files, or the message naming what is missing


# ------------------------------------------------------------------------------ shared drawing
def se_bars(ax, x, heights, se, width: float, hatched=(), hatch: str = HATCH, **style):
    """Bars of ``heights`` at ``x`` with error bars ``se`` (NaN: none); the bars where
    ``hatched`` is true get ``hatch``. ``style``: the rest of ``Axes.bar``'s arguments."""
    bars = ax.bar(x, heights, width, yerr=pd.Series(se).fillna(0).to_numpy(), **style)
    for bar, mark in zip(bars, hatched, strict=False):
        if mark:
            bar.set_hatch(hatch)
    return bars


def trial_numbers(ax, x, trials) -> None:
    """``#<trial>`` at the foot of each bar."""
    for xi, trial in zip(x, trials, strict=True):
        ax.annotate(f"#{trial}", (xi, 0), ha="center", va="bottom", fontsize=7)


def figure_legend(fig, ax, title: str | None = None, *, right: bool = False,
                  hatch: bool = False) -> None:  # fmt: skip
    """The legend entries of ``ax`` (its own legend removed) as one legend of ``fig``: below
    it in one row, or (``right``) at its upper right; ``hatch`` adds "not converged"."""
    from matplotlib.patches import Patch

    handles, labels = ax.get_legend_handles_labels()
    if ax.get_legend() is not None:
        ax.get_legend().remove()
    if hatch:
        handles.append(Patch(facecolor="white", edgecolor="0.25", hatch=HATCH))
        labels.append("not converged")
    if not handles:
        return
    if right:
        fig.legend(handles, labels, loc="outside right upper", title=title, frameon=False,
                   fontsize="small")  # fmt: skip
    else:
        fig.legend(handles, labels, loc="outside lower center", ncols=len(labels), title=title,
                   frameon=False)  # fmt: skip


def palette(n: int) -> list:
    """:data:`PALETTE` with its two orange-red colours apart (blue, orange, green, pink, ...)."""
    base = sns.color_palette(PALETTE, 10)
    order = [0, 1, 2, 4, 3, 5, 6, 7, 8, 9]
    return [base[order[i % 10]] for i in range(max(n, 1))]


# ------------------------------------------------------------------- crowdexp figures: sweeps
def sweep_table(runs: pd.DataFrame) -> pd.DataFrame:
    """The top-5 sweep trials of ``runs`` per (dynamics, frame) pair over every sweep, by the
    sweep's objective (the reward's training tail). A pruned trial is left out: its tail is
    that of a training stopped early, not the objective of a finished trial (Optuna ranks only
    COMPLETE trials)."""
    trials = runs[(runs["source"] == "sweep") & ~runs["pruned"].fillna(False).astype(bool)]
    trials = as_metrics(trials, TAIL)
    cols = ["sweep", "trial", "dynamics", "frame", "reward", "energy"]
    table = trials.dropna(subset=["dynamics", "frame", "reward"])
    table = table.sort_values("reward", ascending=False).groupby(["dynamics", "frame"]).head(TOP)
    return table[cols].reset_index(drop=True)


def sweep_bars(runs: pd.DataFrame, out: Path, where: str = "outputs") -> Result:
    """Top-5 reward and energy bars per (dynamics, frame), mean +- s.e. over the 5 trials."""
    top = sweep_table(runs)
    if top.empty:
        return (
            f"no sweep results: no top5.csv or trial_<n>/ run directories under "
            f"{where} (a sweep writes them to outputs/sweeps/<name>/)"
        )
    with plot.style():
        fig = plot.figure((12.0, 4.5))
        axes = fig.subplots(1, 2)
        for ax, metric in zip(axes, ("reward", "energy"), strict=True):
            if metric not in top.columns or top[metric].isna().all():
                ax.set_title(f"{metric}: not in the sweep results")
                continue
            sns.barplot(
                data=top, x="dynamics", y=metric, hue="frame", errorbar="se", capsize=0.15,
                order=plot.order(top["dynamics"], "dynamics"),
                hue_order=plot.order(top["frame"], "frame"), ax=ax,
            )  # fmt: skip
            ax.set(
                xlabel="dynamics (action space)",
                ylabel=f"{LABELS[metric]}\n[{SHORT_LABELS[TAIL]}: the sweep's objective]",
            )
        figure_legend(fig, axes[0], "frame")
        for ax in axes[1:]:
            if ax.get_legend():
                ax.get_legend().remove()
        n = top.groupby(["dynamics", "frame"]).size()
        fig.suptitle(
            f"Hyperparameter sweep: top-{n.max()} trials per (dynamics, frame), "
            f"mean ± standard error; {VALUE_LABELS[TAIL]}"
        )
        return plot.save(fig, out, "sweep_top5", dpi=PAPER_DPI, pdf=True)


# -------------------------------------------------------------- crowdexp figures: main study
def _best_combination(runs: pd.DataFrame) -> tuple[tuple, pd.DataFrame, str]:
    combos = runs.groupby(["perception", "frame", "dynamics"])[["energy", "success_rate"]].mean()
    ok = combos[combos["success_rate"] >= BEST_MIN_SUCCESS]
    rule = f"lowest energy with success ≥ {BEST_MIN_SUCCESS:.0%}"
    if ok.empty:
        ok, rule = combos, f"lowest energy (none reaches {BEST_MIN_SUCCESS:.0%} success)"
    best = ok["energy"].idxmin()
    mask = (runs[["perception", "frame", "dynamics"]] == list(best)).all(axis=1)
    return best, runs[mask], rule


def _no_value(runs: str, metric: str, value: str) -> str:
    """Why a figure of ``value`` has no data: no ``runs`` hold ``<value>.<metric>``; and, for an
    evaluation, that the training tail would draw it (a run without an evaluation has one)."""
    text = f"no {runs} with {value}.{metric} ({VALUE_LABELS[value]})"
    return text + ("; value=tail draws the training tail" if value != TAIL else "")


def choice_energy_bars(main: pd.DataFrame, scenario: str, out: Path,
                       value: str = PRIMARY) -> Result:  # fmt: skip
    """Final energy of each single design choice averaged over the others, plus the best
    combination, for one scenario (main-study runs; ``main``: :func:`as_metrics` of ``value``)."""
    runs = main[main["scenario"] == scenario].dropna(subset=["energy"])
    if runs.empty:
        return _no_value(f"training runs of scenario {scenario}", "energy", value)
    ylabel = f"{LABELS['energy']}\n[{SHORT_LABELS[value]}]"
    with plot.style():
        fig = plot.figure((13.0, 4.8))
        axes = fig.subplots(1, 4, sharey=True, width_ratios=[3, 3, 4, 1.6])
        for ax, key in zip(axes, ("perception", "frame", "dynamics"), strict=False):
            order = plot.order(runs[key], key)
            sns.barplot(
                data=runs, x=key, y="energy", hue=key, order=order, hue_order=order,
                errorbar="se", capsize=0.15, legend=False, ax=ax,
            )  # fmt: skip
            ax.set(xlabel=key, ylabel=ylabel)
        best, best_runs, rule = _best_combination(runs)
        label = "\n".join(best)
        sns.barplot(
            x=[label] * len(best_runs), y=best_runs["energy"].to_numpy(), errorbar="se",
            capsize=0.15, color="0.45", ax=axes[3],
        )  # fmt: skip
        success = best_runs["success_rate"].mean()
        axes[3].set(xlabel="best combination", title=f"success {success:.0%}")
        if "energy_lower_bound" in runs.columns and runs["energy_lower_bound"].notna().any():
            bound = runs["energy_lower_bound"].mean()
            for ax in axes:
                ax.axhline(bound, ls="--", color="0.25", lw=1.0, label="straight-line bound")
            axes[0].legend(loc="lower left", fontsize="small")
        fig.suptitle(
            f"{scenario}: energy per design choice, averaged over the other choices "
            f"(mean ± s.e., {len(runs)} run{'s' * (len(runs) != 1)})\n{VALUE_LABELS[value]}; "
            f"best combination: {rule}"
        )
        return plot.save(fig, out, f"choice_energy_{scenario}", dpi=PAPER_DPI, pdf=True)


def _final_reward(curve: pd.DataFrame) -> float:
    """The reward's training tail (:func:`crowdexp.analysis.runs.final_values.tail_rows`)."""
    curve = curve.sort_values("iteration")
    return float(curve["reward"].tail(tail_rows(len(curve))).mean())


def _zoom_limits(curves: pd.DataFrame) -> tuple[tuple, tuple, tuple, float]:
    """Iteration, reward and energy limits around the high rewards: the combinations whose
    reward's training tail is at least the median one, from the first iteration at which one of
    them enters the reward window; ``curves``: mean over seeds per (combination, iteration)."""
    finals = curves.groupby("combination").apply(_final_reward, include_groups=False)
    cut = float(finals.median())
    top = curves[curves["combination"].isin(finals[finals >= cut].index)]
    hi = float(curves["reward"].max())
    pad = 0.08 * (hi - cut) if hi > cut else 1.0
    first = float(top.loc[top["reward"] >= cut - pad, "iteration"].min())
    last = float(curves["iteration"].max())
    late = top[top["iteration"] >= first]
    e_lo, e_hi = float(late["energy"].min()), float(late["energy"].max())
    e_pad = 0.1 * (e_hi - e_lo) if e_hi > e_lo else 1.0
    x_pad = 0.02 * (last - first) if last > first else 0.5
    return (first - x_pad, last + x_pad), (cut - pad, hi + pad), (e_lo - e_pad, e_hi + e_pad), cut


def training_curves(rows: pd.DataFrame, scenario: str, out: Path, zoom: bool = False) -> Result:
    """Reward and energy against iteration for every combination of one scenario, mean +- s.e.
    over seeds; columns = dynamics, colour = frame, line style = perception. ``zoom`` limits
    the axes to the combinations whose reward's training tail is above the median."""
    rows = rows[rows["scenario"] == scenario].dropna(subset=["reward"])
    if rows.empty:
        return f"no logged iterations of scenario {scenario}"
    rows = rows.assign(combination=combination(rows))
    dynamics = plot.order(rows["dynamics"], "dynamics")
    with plot.style():
        fig = plot.figure((3.6 * len(dynamics) + 2.2, 6.4))
        axes = np.asarray(fig.subplots(2, len(dynamics), sharex=True, sharey="row", squeeze=False))
        for j, dyn in enumerate(dynamics):
            part = rows[rows["dynamics"] == dyn]
            for i, metric in enumerate(("reward", "energy")):
                ax = axes[i, j]
                sns.lineplot(
                    data=part, x="iteration", y=metric, hue="frame", style="perception",
                    hue_order=plot.order(rows["frame"], "frame"),
                    style_order=plot.order(rows["perception"], "perception"),
                    errorbar="se", lw=1.2, legend=(i == 0 and j == 0), ax=ax,
                )  # fmt: skip
                ax.set(xlabel=LABELS["iteration"] if i == 1 else "", ylabel=LABELS[metric])
            axes[0, j].set_title(f"dynamics: {dyn}")
            axes[1, j].xaxis.set_major_locator(MaxNLocator(integer=True))
        figure_legend(fig, axes[0, 0])
        title = f"{scenario}: training curves, mean ± s.e. over seeds"
        name = f"training_curves_{scenario}"
        if zoom:
            by = rows.groupby(["combination", "iteration"], as_index=False)
            curves = by[["reward", "energy"]].mean()
            x_lim, reward_lim, energy_lim, cut = _zoom_limits(curves)
            for row, lim in ((axes[0], reward_lim), (axes[1], energy_lim)):
                if np.isfinite([*x_lim, *lim]).all():
                    row[0].set_xlim(*x_lim)
                    row[0].set_ylim(*lim)  # the axes of a row share x and y
            title += f", zoomed to rewards ≥ {cut:.3g} (the median training tail)"
            name += "_zoom"
        fig.suptitle(title)
        return plot.save(fig, out, name, dpi=PAPER_DPI, pdf=True)


# ------------------------------------------------------- crowdexp figures: exponent, collision
def _study_figure(study: pd.DataFrame, x: str, metrics: tuple[str, ...], name: str,
                  title: str, out: Path, log_x: bool, value: str) -> Result:  # fmt: skip
    """Rows = scenarios, columns = metrics; one line per combination, mean +- s.e. over seeds
    (``study``: :func:`as_metrics` of ``value``)."""
    if study[metrics[0]].isna().all():
        return _no_value(f"runs of the {name.replace('_', ' ')}", metrics[0], value)
    scenarios = sorted(study["scenario"].unique())
    with plot.style():
        fig = plot.figure((4.2 * len(metrics) + 2.6, 3.6 * len(scenarios)))
        axes = np.asarray(fig.subplots(len(scenarios), len(metrics), squeeze=False))
        for i, scenario in enumerate(scenarios):
            part = study[study["scenario"] == scenario]
            for j, metric in enumerate(metrics):
                ax = axes[i, j]
                sns.lineplot(
                    data=part, x=x, y=metric, hue="combination", marker="o", errorbar="se",
                    err_style="bars", legend=(j == len(metrics) - 1), ax=ax,
                )  # fmt: skip
                ax.set(
                    xlabel=LABELS[x],
                    ylabel=f"{LABELS[metric]}\n[{SHORT_LABELS[value]}]",
                    title=scenario,
                )
                if metric == "success_rate":
                    ax.set_ylim(-0.02, 1.02)
                if log_x:
                    positive = part.loc[part[x] > 0, x]
                    ax.set_xscale("symlog", linthresh=float(positive.min()) if len(positive) else 1)
            if axes[i, -1].get_legend():
                sns.move_legend(axes[i, -1], "upper left", bbox_to_anchor=(1.02, 1),
                                title="perception/frame/dynamics", fontsize="small")  # fmt: skip
        fig.suptitle(f"{title}\n{VALUE_LABELS[value]}")
        return plot.save(fig, out, name, dpi=PAPER_DPI, pdf=True)


def exponent_curves(final: pd.DataFrame, out: Path, value: str = PRIMARY) -> Result:
    """Final energy (and mean speed) against the comfort-speed exponent c_e, per scenario
    (``final``: :func:`as_metrics` of ``value``)."""
    study = study_runs(final, "reward.c_e")
    if study.empty:
        return "no exponent study: no training runs that vary reward.c_e at fixed other choices"
    return _study_figure(
        study, "reward.c_e", ("energy", "mean_speed"), "exponent_study",
        "Comfort-speed exponent study (mean ± s.e. over seeds)", out, log_x=False, value=value,
    )  # fmt: skip


def collision_curves(final: pd.DataFrame, out: Path, value: str = PRIMARY) -> Result:
    """Final energy, contacts and success rate against the collision penalty c_c
    (``final``: :func:`as_metrics` of ``value``)."""
    study = study_runs(final, "reward.c_c")
    if study.empty:
        return "no collision study: no training runs that vary reward.c_c at fixed other choices"
    return _study_figure(
        study, "reward.c_c", ("energy", "contacts_per_agent", "success_rate"), "collision_study",
        "Collision penalty study (mean ± s.e. over seeds; symmetric-log x axis)", out,
        log_x=True, value=value,
    )  # fmt: skip


def scenario_figure(out: Path) -> Result:
    """Initial positions and goals of the four study scenarios."""
    from crowdexp.viz.scene import scenario_overview

    out.mkdir(parents=True, exist_ok=True)
    return [scenario_overview(out / "scenarios.png"), scenario_overview(out / "scenarios.pdf")]


# ------------------------------------------------------------------- crowdexp figures: all
def make_figures(runs: pd.DataFrame, curves: pd.DataFrame, out: str | Path = "outputs/figures",
                 value: str = PRIMARY, where: str = "outputs") -> dict[str, Result]:  # fmt: skip
    """Every figure that the run table ``runs`` and its ``curves`` allow, each run's ``value``
    plotted (:data:`~crowdexp.analysis.runs.final_values.VALUES`: ``mean_action``, ``sampled``
    or ``tail``); ``where`` names the source in the messages. Returns figure name -> written
    files, or the message naming what is missing."""
    check_choice("value", value, VALUES)
    out = Path(out)
    results: dict[str, Result] = {"sweep_top5": sweep_bars(runs, out, where)}
    final = as_metrics(runs, value) if len(runs) else runs
    main = main_study(final) if len(final) else final
    if main.empty:
        missing = f"no training runs (config.yaml + metrics.csv) under {where}"
        for key in ("choice_energy", "training_curves", "training_curves_zoom"):
            results[key] = missing
    choices = ["run", *(c for c in main.columns if c in ("scenario", "perception", "frame",
                                                        "dynamics"))]  # fmt: skip
    rows = curves.merge(main[choices], on="run")
    for scenario in sorted(main["scenario"].dropna().unique()):
        results[f"choice_energy_{scenario}"] = choice_energy_bars(main, scenario, out, value)
        results[f"training_curves_{scenario}"] = training_curves(rows, scenario, out)
        results[f"training_curves_{scenario}_zoom"] = training_curves(rows, scenario, out, True)
    results["exponent_study"] = exponent_curves(final, out, value)
    results["collision_study"] = collision_curves(final, out, value)
    results["scenarios"] = scenario_figure(out)
    return results


# -------------------------------------------------------------- crowdexp analyze study: bars
def _bars(ax, cells: pd.DataFrame, x: str, hue: str | None, metric: str, colours: dict):
    """Bars of ``cells[metric]`` ± ``<metric>.se``: groups by `x`, one bar per `hue` value."""
    xs = list(dict.fromkeys(cells[x]))
    hues = list(dict.fromkeys(cells[hue])) if hue else [None]
    width = 0.8 / len(hues)
    for j, h in enumerate(hues):
        part = cells if h is None else cells[cells[hue] == h]
        pos = [xs.index(v) + (j - (len(hues) - 1) / 2) * width for v in part[x]]
        colour = colours[h] if h is not None else colours[None]
        se_bars(ax, pos, part[metric], part[f"{metric}.se"], width * 0.92,
                part["converged"] != "yes", color=colour, edgecolor="0.25", linewidth=0.6,
                capsize=2, label=None if h is None else sc.cell_text(h))  # fmt: skip
    ax.set_xticks(range(len(xs)), [sc.cell_text(v) for v in xs], rotation=20)
    ax.set_ylabel(METRIC_LABELS[metric])
    if metric == "success_rate":
        ax.set_ylim(0, 1.05)


def _n_text(cells: pd.DataFrame) -> str:
    ns = sorted(set(cells["n"]))
    return f"n = {ns[0]} runs per bar" if len(ns) == 1 else f"n = {ns[0]}-{ns[-1]} runs per bar"


def grid_figure(g: Grid, out: Path) -> list[Path]:
    """``<grid>.png``: the six metrics of every cell of the grid."""
    x = g.labels[0]
    hue = g.labels[1] if len(g.labels) > 1 else None
    hues = list(dict.fromkeys(g.cells[hue])) if hue else []
    colours = dict(zip(hues, palette(len(hues)), strict=False))
    colours[None] = palette(1)[0]
    with plot.style():
        fig = plot.figure((13.0, 6.6))
        axes = fig.subplots(2, 3).ravel()
        for ax, m in zip(axes, sc.SHOWN, strict=True):
            _bars(ax, g.cells, x, hue, m, colours)
            ax.set_xlabel(x)
        figure_legend(fig, axes[0], hue, right=True,
                      hatch=not (g.cells["converged"] == "yes").all())  # fmt: skip
        fig.suptitle(f"grid {g.name}: {VALUE_LABELS[PRIMARY]}, mean ± s.e. over seeds, "
                     f"{_n_text(g.cells)}")  # fmt: skip
        return plot.save(fig, out, g.name, dpi=DPI)


def choices_figure(scenario: str, part: pd.DataFrame, out: Path) -> list[Path]:
    """``choices_<scenario>.png``: rows = metrics, columns = design axes (each choice averaged
    over the others) and the best cells; every panel on its own scale."""
    part = part.reset_index(drop=True)
    best = part["axis"].str.startswith("best by")
    axes_names = list(dict.fromkeys(part.loc[~best, "axis"]))
    columns = [*axes_names, *(["best"] if best.any() else [])]
    colours = palette(len(columns))
    with plot.style():
        fig = plot.figure((max(2.4 * len(columns) + 1.0, 9.0), 1.9 * len(sc.SHOWN) + 1.2))
        grid = fig.subplots(len(sc.SHOWN), len(columns), squeeze=False)
        for j, column in enumerate(columns):
            rows = part[best] if column == "best" else part[part["axis"] == column]
            names = [("energy" if not a.startswith("best by reward") else "reward")
                     if column == "best" else c for a, c in zip(rows["axis"], rows["choice"],
                                                                 strict=True)]  # fmt: skip
            ticks = [f"{name} ({n})" for name, n in zip(names, rows["n"], strict=True)]
            for i, m in enumerate(sc.SHOWN):
                ax = grid[i][j]
                se_bars(ax, range(len(rows)), rows[m], rows[f"{m}.se"], 0.75,
                        rows["converged"] != "yes", color=colours[j], edgecolor="0.25",
                        linewidth=0.6, capsize=2)  # fmt: skip
                if m == "success_rate":
                    ax.set_ylim(0, 1.05)
                ax.set_xticks(range(len(rows)), ticks if i == len(sc.SHOWN) - 1 else [],
                              rotation=30, ha="right", fontsize="small")  # fmt: skip
                if j == 0:
                    ax.set_ylabel(findings.LABELS[m])
            title = column if column != "best" else "best cell by"
            grid[0][j].set_title(title, fontsize="medium")
        if best.any():
            text = "; ".join(
                f"by {a.removeprefix('best by ').split(' (')[0]}: {c}"
                for a, c in zip(part.loc[best, "axis"], part.loc[best, "choice"], strict=True)
            )
            keys = part.loc[best, "axis"].iloc[0].split(" (", 1)[1].split(")")[0]
            fig.supxlabel(f"best cells ({keys}): {text}", fontsize="small")
        fig.suptitle(
            f"{scenario}: each choice averaged over the others, and the best cells\n"
            f"{VALUE_LABELS[PRIMARY]}\n(mean ± s.e. over runs; (n) runs; hatched: not converged)"
        )
        return plot.save(fig, out, f"choices_{scenario}", dpi=DPI)


# ------------------------------------------------------------ crowdexp analyze study: curves
def _band_table(df: pd.DataFrame, metric: str) -> pd.DataFrame:
    g = df.groupby(["hue", "iteration"], sort=False)[metric]
    t = g.agg(["mean", "std", "count"]).reset_index()
    t["se"] = (t["std"] / np.sqrt(t["count"])).where(t["count"] > 1, 0.0)
    return t


def _dwarfing(bands: pd.DataFrame) -> str | None:
    """The hue whose mean curve spans more than :data:`DWARF` times the others together."""
    if bands["hue"].nunique() < 3:
        return None
    lo = bands.groupby("hue")["mean"].min()
    hi = bands.groupby("hue")["mean"].max()
    worst, ratio = None, DWARF
    for h in lo.index:
        rest_span = hi.drop(h).max() - lo.drop(h).min()
        span = max(hi.max(), hi[h]) - min(lo.min(), lo[h])
        if rest_span > 0 and span / rest_span > ratio:
            worst, ratio = h, span / rest_span
    return worst


def _draw(ax, bands: pd.DataFrame, style: dict, hues: list, x_from: float | None = None):
    lows, highs = [], []
    for h in hues:
        b = bands[bands["hue"] == h]
        if x_from is not None:
            b = b[b["iteration"] >= x_from]
        if b.empty:
            continue
        colour, line = style[h]
        ax.plot(b["iteration"], b["mean"], color=colour, linestyle=line, linewidth=1.3, label=h)
        ax.fill_between(b["iteration"], b["mean"] - b["se"], b["mean"] + b["se"], color=colour,
                        alpha=0.2, linewidth=0)  # fmt: skip
        lows.append((b["mean"] - b["se"]).min())
        highs.append((b["mean"] + b["se"]).max())
    if x_from is not None and lows and bands["iteration"].max() > x_from:
        lo, hi = min(lows), max(highs)
        pad = 0.05 * (hi - lo) if hi > lo else 1.0
        ax.set_ylim(lo - pad, hi + pad)
        ax.set_xlim(x_from, bands["iteration"].max())


def curves_figure(g: Grid, curves: pd.DataFrame, out: Path) -> list[Path]:
    """``curves_<grid>.png``: rows = (facet, metric), columns = full, zoomed, dwarfing curve."""
    labels = list(g.labels)
    facet = "scenario" if "scenario" in labels and len(labels) > 1 else None
    hue_cols = [c for c in labels if c != facet]
    runs = g.runs[["run", *labels]].copy()
    runs["hue"] = runs[hue_cols].map(sc.cell_text).agg("/".join, axis=1)
    cells = g.cells.copy()
    cells["hue"] = cells[hue_cols].map(sc.cell_text).agg("/".join, axis=1)
    mark = {(c[facet] if facet else None, c["hue"]): ("" if c["converged"] == "yes" else " †")
            + ("" if c.get("converged_own", "yes") == "yes" else " *")
            for _, c in cells.iterrows()}  # fmt: skip
    df = curves.merge(runs, on="run")
    if df.empty:
        return []
    hues = list(dict.fromkeys(sort_cells(runs, hue_cols)["hue"]))
    style = _curve_style(runs.drop_duplicates("hue"), hue_cols, hues)
    facets = list(dict.fromkeys(df[facet])) if facet else [None]
    panels = []
    for value in facets:
        part = df if value is None else df[df[facet] == value]
        for metric in ("reward", "energy"):
            bands = _band_table(part, metric)
            panels.append((value, metric, bands, _dwarfing(bands)))
    extra = any(p[3] is not None for p in panels)
    half = float(df["iteration"].min() + (df["iteration"].max() - df["iteration"].min()) / 2)
    with plot.style():
        fig = plot.figure((15.0 if extra else 11.0, 3.0 * len(panels) + 0.3 * len(hues) / 4 + 0.8))
        axes = fig.subplots(len(panels), 3 if extra else 2, squeeze=False)
        for row, (value, metric, bands, dwarf) in zip(axes, panels, strict=True):
            keep = [h for h in hues if h != dwarf and h in set(bands["hue"])]
            _draw(row[0], bands, style, keep)
            _draw(row[1], bands, style, keep, x_from=half)
            name = METRIC_LABELS[metric] + (f" ({value})" if value else "")
            row[0].set_ylabel(name)
            row[0].set_title("full" + (f", {dwarf} on the right" if dwarf else ""),
                             fontsize="small")  # fmt: skip
            row[1].set_title("zoomed: last half of training", fontsize="small")
            if extra:
                if dwarf:
                    _draw(row[2], bands, style, [dwarf])
                    row[2].set_title(f"{dwarf}{mark[(value, dwarf)]}: its own scale",
                                     fontsize="small")  # fmt: skip
                else:
                    row[2].set_axis_off()
        for ax in axes[-1]:
            ax.set_xlabel("iteration")
        from matplotlib.lines import Line2D

        title = "/".join(hue_cols) + " (not converged: † against the seeds' spread, * against "
        title += "each run's own noise)"
        for k, value in enumerate(facets):  # each facet its own marks
            shown = [h for h in hues if (value, h) in mark]
            handles = [Line2D([], [], color=style[h][0], linestyle=style[h][1]) for h in shown]
            names = [h + mark[(value, h)] for h in shown]
            if facet:
                axes[2 * k][0].legend(handles, names, title=title, fontsize="x-small",
                                      title_fontsize="x-small")  # fmt: skip
            else:
                fig.legend(
                    handles,
                    names,
                    loc="outside lower center",
                    title=title,
                    ncols=min(len(shown), 4),
                    fontsize="small",
                    frameon=False,
                )
        fig.suptitle(f"grid {g.name}: training curves (sampled actions), mean ± s.e. over "
                     f"seeds, {_n_text(g.cells).replace('bar', 'curve')}")  # fmt: skip
        return plot.save(fig, out, f"curves_{g.name}", dpi=DPI)


def _curve_style(runs: pd.DataFrame, hue_cols: list[str], hues: list[str]) -> dict:
    """Colour by the first hue column, line style by the second (distinct at a glance)."""
    first = list(dict.fromkeys(runs[hue_cols[0]]))
    colours = palette(len(first))
    second = list(dict.fromkeys(runs[hue_cols[1]])) if len(hue_cols) > 1 else []
    style = {}
    for _, r in runs.iterrows():
        colour = colours[first.index(r[hue_cols[0]]) % len(colours)]
        line = STYLES[second.index(r[hue_cols[1]]) % len(STYLES)] if second else "-"
        style[r["hue"]] = (colour, line)
    return style


# ---------------------------------------------- crowdexp analyze study: mean vs sampling, compare
def mean_vs_sampling_figure(t: pd.DataFrame, out: Path) -> list[Path]:
    """``mean_vs_sampling.png``: sampled - mean action, paired mean ± s.e., per run subset."""
    subsets = list(dict.fromkeys(t["runs"]))
    y = np.arange(len(subsets))[::-1]
    with plot.style():
        fig = plot.figure((15.0, 2.2 + 1.1 * len(subsets)))
        axes = fig.subplots(2, 3, sharey=True)
        for i, (ax, m) in enumerate(zip(axes.ravel(), sc.SHOWN, strict=True)):
            part = t[t["metric"] == m].set_index("runs").reindex(subsets)
            ax.errorbar(part["difference"], y, xerr=part["se"].fillna(0), fmt="o", capsize=3,
                        color=sns.color_palette(PALETTE, 1)[0])  # fmt: skip
            ax.axvline(0.0, color="0.4", linewidth=0.8)
            for yy, d, n, p in zip(y, part["difference"], part["n"], part["p"], strict=True):
                ax.annotate(
                    f"p{_p(p)}, n={int(n)}",
                    (d, yy),
                    xytext=(0, 6),
                    textcoords="offset points",
                    ha="center",
                    fontsize="x-small",
                )
            ax.set_ylim(-0.6, len(subsets) - 0.4)
            if i % 3 == 0:
                ax.set_yticks(y, [s.replace(" bring", "\nbring") for s in subsets],
                              fontsize="small")  # fmt: skip
            ax.set_xlabel(f"sampled - mean action: {METRIC_LABELS[m]}")
            ax.xaxis.set_major_locator(MaxNLocator(5))
        fig.suptitle(
            "final evaluation on unseen seeds: sampling against the mean action, paired over "
            "the distinct runs (mean ± s.e. of the difference; p: paired t-test)"
        )
        return plot.save(fig, out, "mean_vs_sampling", dpi=DPI)


def _p(p) -> str:
    return ": -" if not math.isfinite(p) else ("<0.001" if p < 0.001 else f"={p:.2g}")


def compare_figure(a: Analysis, out: Path) -> list[Path]:
    """``compare.png``: each matched cell, this study (y) against the other (x). Colour: the
    cell's dynamics (or the first choice that varies), marker: its frame (or the second); any
    further choice that varies is written beside the point; filled: converged in both."""
    from matplotlib.lines import Line2D

    m = a.compared.reset_index(drop=True)
    metrics = ["efficiency", "reward", "success_rate"]
    keys = dict.fromkeys(("dynamics", "frame", *sc.CELL))  # in this order, each once
    varying = [c for c in keys if c in m and m[c].nunique() > 1]
    hue, shape = (varying + [None, None])[:2]
    rest = varying[2:]
    hues, shapes = ([*dict.fromkeys(sort_cells(m, [k])[k])] if k else [None] for k in (hue, shape))
    colours = dict(zip(hues, sns.color_palette(PALETTE, max(len(hues), 1)), strict=False))
    markers = dict(zip(shapes, "osD^vP*X", strict=False))
    both = m["converged"].eq("yes") & m["converged.compared"].eq("yes")
    with plot.style():
        fig = plot.figure((13.0, 4.4))
        axes = fig.subplots(1, 3)
        for ax, metric in zip(axes, metrics, strict=True):
            for i, r in m.iterrows():
                colour = colours[r[hue] if hue else None]
                ax.errorbar(r[f"{metric}.compared"], r[metric],
                            xerr=np.nan_to_num(r[f"{metric}.se.compared"]),
                            yerr=np.nan_to_num(r[f"{metric}.se"]), capsize=2, color=colour,
                            marker=markers[r[shape]] if shape else "o", linestyle="none",
                            markerfacecolor=colour if both[i] else "none")  # fmt: skip
                if rest:
                    ax.annotate("/".join(str(r[c]) for c in rest), (r[f"{metric}.compared"],
                                r[metric]), xytext=(3, 3), textcoords="offset points",
                                fontsize=6, color="0.3")  # fmt: skip
            lo = np.nanmin([m[metric].min(), m[f"{metric}.compared"].min()])
            hi = np.nanmax([m[metric].max(), m[f"{metric}.compared"].max()])
            ax.plot([lo, hi], [lo, hi], color="0.5", linewidth=0.8)
            ax.set_xlabel(f"{METRIC_LABELS[metric]} ({a.compared_name})")
            ax.set_ylabel(f"{METRIC_LABELS[metric]} ({a.name})")
        handles = [Line2D([], [], color=colours[h], marker="o", linestyle="none", label=str(h))
                   for h in hues if hue]  # fmt: skip
        handles += [Line2D([], [], color="0.3", marker=markers[k], linestyle="none",
                           markerfacecolor="none", label=str(k))
                    for k in shapes if shape]  # fmt: skip
        handles += [
            Line2D(
                [], [], color="0.3", marker="o", linestyle="none", label=label, markerfacecolor=face
            )
            for label, face in (("converged in both", "0.3"), ("not in one", "none"))
        ]
        fig.legend(handles=handles, loc="outside right center", frameon=False, fontsize="small")
        fig.suptitle(f"{a.name} against {a.compared_name}: {len(m)} cells with the same choices; "
                     f"{VALUE_LABELS[PRIMARY]}")  # fmt: skip
        return plot.save(fig, out, "compare", dpi=DPI)


# -------------------------------------------------------------- crowdexp analyze study: files
def _csv(df: pd.DataFrame, path: Path) -> Path:
    df = df.drop(columns=[c for c in df if df[c].map(type).eq(list).any()])  # runs, values
    write_csv(path, df, index=False, float_format="%.6g")
    return path


def study_figures(
    name: str,
    runs: pd.DataFrame,
    curves: pd.DataFrame,
    out: Path,
    other: tuple[str, pd.DataFrame, pd.DataFrame] | None = None,
) -> list[Path]:
    """Every figure, table and ``findings.md`` of the study ``name`` from its run and curves
    tables (:func:`crowdexp.analysis.runs.table.from_study`), beside ``other`` (``(name, runs,
    curves)`` of another study) when given; returns the written files."""
    a = analyse(name, runs, curves, other)
    out.mkdir(parents=True, exist_ok=True)
    written: list[Path] = []
    for g in a.grids:
        written += grid_figure(g, out)
        written += curves_figure(g, curves, out)
    for scenario, part in a.choices.groupby("scenario", sort=False):
        written += choices_figure(scenario, part, out)
    written += mean_vs_sampling_figure(a.mean_vs_sampling, out)
    tables = {
        "convergence.csv": a.runs[["run", "grids", *sc.CELL, "seed", "converged",
                                   *[c for c in TEST_COLUMNS if c in a.runs]]],
        "cells.csv": a.cells,
        "rankings.csv": pd.DataFrame([{"grid": g.name, **r} for g in a.grids for r in g.rankings]),
        "choices.csv": a.choices,
        "contrasts.csv": a.contrasts,
        "mean_vs_sampling.csv": a.mean_vs_sampling,
        "seeds.csv": a.seeds,
    }  # fmt: skip
    if a.compared is not None:
        tables["compare.csv"] = a.compared
        if a.compared_seeds is not None:
            tables["compare_seeds.csv"] = a.compared_seeds
        if len(a.compared):
            written += compare_figure(a, out)
    for name, df in tables.items():
        written.append(_csv(df, out / name))
    write_text(out / "findings.md", render(a))
    return [*written, out / "findings.md"]


# ------------------------------------------------------------- crowdexp analyze tuning: files
def tuning_figure(c: Comparison, out: Path) -> list[Path]:
    """``tuning.png``: per metric, each dynamics' fixed and tuned bars side by side with their
    standard errors; hatched: a cell not converged against its runs' own noise; a dynamics
    without tuned runs says why, one whose best is the reference trial says ``= fixed``."""
    colours = palette(2)
    cells = c.table.drop_duplicates("dynamics")
    names = list(cells["dynamics"])
    with plot.style():
        fig = plot.figure((13.0, 7.2))
        axes = fig.subplots(2, len(tuning.METRICS) // 2).ravel()
        for ax, metric in zip(axes, tuning.METRICS, strict=True):
            part = c.table[c.table["metric"] == metric].set_index("dynamics").loc[names]
            x = np.arange(len(names))
            for k, side in enumerate(("fixed", "tuned")):
                unsettled = [not tuning.settled(v) for v in part[f"{side}_converged_own"]]
                se_bars(ax, x + (k - 0.5) * 0.4, part[f"{side}_mean"], part[f"{side}_se"], 0.38,
                        unsettled, color=colours[k], edgecolor="0.25", linewidth=0.6,
                        capsize=2, label=getattr(c, f"{side}_name"))  # fmt: skip
            for xi, status in zip(x, part["status"], strict=True):
                if status != "tuned":
                    ax.annotate("= fixed" if status == "reference" else status, (xi + 0.2, 0),
                                xycoords=("data", "axes fraction"), xytext=(0, 3),
                                textcoords="offset points", ha="center", va="bottom",
                                rotation=90, fontsize=7, color="0.3")  # fmt: skip
            ax.set_xticks(x, names, rotation=20)
            ax.set_ylabel(METRIC_LABELS[metric])
            if metric == "success_rate":
                ax.set_ylim(0, 1.05)
        figure_legend(fig, axes[0], hatch=True)
        fig.suptitle(f"{c.tuned_name} against {c.fixed_name}, {c.frame} cells: "
                     f"{VALUE_LABELS[PRIMARY]}, mean ± s.e. over seeds\n(hatched: not every run "
                     f"of the cell converged against its own noise)", fontsize=10)  # fmt: skip
        return plot.save(fig, out, "tuning", dpi=DPI)


def tuning_files(c: Comparison, out: Path) -> list[Path]:
    """``tuning.png``, ``comparison.csv``, ``pairwise.csv`` and ``findings.md`` of a tuned study
    against its fixed one (:func:`crowdexp.analysis.study.tuning.compare`); returns the written
    files."""
    out.mkdir(parents=True, exist_ok=True)
    written = tuning_figure(c, out)
    written.append(_csv(c.table, out / "comparison.csv"))
    written.append(_csv(tuning.gap_table(c), out / "pairwise.csv"))
    write_text(out / "findings.md", tuning.render(c))
    return [*written, out / "findings.md"]


# ---------------------------------------------------------------- crowdexp analyze sweep: bars
def sweep_top5_bars(runs: pd.DataFrame, out: Path) -> list[Path]:
    """``top5_<pair>.png`` of sweeps side by side (the run table of their trials, sweeps in
    its order): per pair, the ranks 1-5 of every sweep, reward and energy (their training tail:
    the objective) with their standard errors over the objective's window."""
    top = top_trials(runs)
    labels = list(dict.fromkeys(runs["sweep"]))
    written = []
    for pair, part in top.groupby("pair", sort=False):
        with plot.style():
            fig = plot.figure((11.0, 4.2))
            axes = fig.subplots(1, 2)
            width = 0.8 / len(labels)
            for ax, metric in zip(axes, ("reward", "energy"), strict=True):
                for k, label in enumerate(labels):
                    mine = part[part["sweep"] == label]
                    x = mine["rank"].to_numpy() + (k - (len(labels) - 1) / 2) * width
                    se_bars(ax, x, mine[f"tail.{metric}"], mine[f"tail_se.{metric}"], width,
                            capsize=3, label=label)  # fmt: skip
                    trial_numbers(ax, x, mine["trial"])
                ax.set(xlabel="rank in the sweep (trial number on the bar)",
                       ylabel=f"final {LABELS[metric]}", xticks=range(1, TOP + 1))  # fmt: skip
            axes[0].legend(title="pruner")
            fig.suptitle(f"Sweep top-5 trials, {pair}: mean over the objective's window "
                         "± standard error")  # fmt: skip
            written += plot.save(fig, out, f"top5_{pair}", dpi=PAPER_DPI)
    return written


def campaign_top5_bars(runs: pd.DataFrame, reference: set, out: Path) -> list[Path]:
    """``top5.png`` of a tuning campaign (the run table of its trials): a column per pair,
    reward above and energy below, ranks 1-5 as bars with their standard errors; the trials
    whose ``(pair, trial)`` is in ``reference`` (the reference hyperparameters) hatched."""
    top = top_trials(runs)
    pairs = list(dict.fromkeys(top["pair"]))
    with plot.style():
        fig = plot.figure((3.0 * max(len(pairs), 1) + 1.0, 6.0))
        axes = fig.subplots(2, max(len(pairs), 1), squeeze=False)
        for col, pair in enumerate(pairs):
            part = top[top["pair"] == pair]
            for row, metric in enumerate(("reward", "energy")):
                ax = axes[row][col]
                marked = [k in reference for k in zip(part["pair"], part["trial"], strict=True)]
                se_bars(ax, part["rank"], part[f"tail.{metric}"], part[f"tail_se.{metric}"], 0.7,
                        marked, hatch="//", capsize=3, color=f"C{row}", edgecolor="black",
                        linewidth=0.5)  # fmt: skip
                trial_numbers(ax, part["rank"], part["trial"])
                ax.set_xticks(range(1, TOP + 1))
                if row == 0:
                    ax.set_title(pair, fontsize=9)
                if row == 1:
                    ax.set_xlabel("rank (trial number on the bar)")
                if col == 0:
                    ax.set_ylabel(f"final {LABELS[metric]}")
        fig.suptitle("Top-5 trials per pair: mean over the objective's window ± standard "
                     "error\n(hatched: the reference hyperparameters)", fontsize=9)  # fmt: skip
        return plot.save(fig, out, "top5", dpi=PAPER_DPI)
