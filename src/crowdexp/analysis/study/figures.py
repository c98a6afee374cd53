"""Figures, tables and findings of a study preset, drawn from its committed tables alone.

``crowdexp analyze study [results=results/study_small] [out=<results>/figures]
[compare=<another study>]`` reads ``final.csv`` and ``curves.parquet``
(:mod:`crowdexp.analysis.study.tables`), computes every table once
(:func:`crowdexp.analysis.study.findings.analyse`) and writes:

- ``<grid>.png``: per grid, each cell's reward, energy / straight-line bound, success, contacts
  per agent, energy and mean speed (mean ± s.e. over seeds; hatched: not converged; n per bar);
- ``choices_<scenario>.png``: SPEC 9.2's form: each choice averaged over the others, and the
  best combination, the same six metrics;
- ``curves_<grid>.png``: training reward and energy, mean ± s.e. bands over seeds, full and
  zoomed (the last half of training); a curve whose range dwarfs the rest gets its own panel;
- ``mean_vs_sampling.png``: the paired difference sampled - mean action of every metric;
- ``compare.png`` (with ``compare=``): the matched cells of both studies against each other;
- ``findings.md`` and its tables as CSV: ``convergence.csv`` (one row per distinct run with
  ``converged``), ``cells.csv``, ``rankings.csv``, ``choices.csv``, ``contrasts.csv``,
  ``mean_vs_sampling.csv``, ``seeds.csv`` (and ``compare.csv``, ``compare_seeds.csv``).

No training and no ``outputs/`` are needed; a study with only a few runs (cells of one run,
no spread) gets the same files, with missing standard errors and tests said to be missing.
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pandas as pd
import seaborn as sns
from matplotlib.ticker import MaxNLocator

from crowdexp.analysis.runs.final_values import VALUE_LABELS
from crowdexp.analysis.study import cells as sc
from crowdexp.analysis.study.cells import sort_cells
from crowdexp.analysis.study.convergence import TEST_COLUMNS
from crowdexp.analysis.study.findings import LABELS, Analysis, Grid, analyse, render
from crowdexp.analysis.study.tables import StudyTables
from crowdexp.errors import ConfigError
from crowdexp.fileio import write_csv, write_text
from crowdexp.viz import plot
from crowdexp.viz.plot import METRIC_LABELS

PRIMARY = sc.PRIMARY
PALETTE = "colorblind"
STYLES = ["-", "--", ":", "-."]
HATCH = "///"  # a cell that has not converged
DWARF = 3.0  # a curve whose range is this many times the others' gets its own panel


DPI = 100  # PNG only; the study's figures are many panels, kept light and quick to write


# ------------------------------------------------------------------------------------- bars
def _bars(ax, cells: pd.DataFrame, x: str, hue: str | None, metric: str, colours: dict):
    """Bars of ``cells[metric]`` ± ``<metric>.se``: groups by `x`, one bar per `hue` value."""
    xs = list(dict.fromkeys(cells[x]))
    hues = list(dict.fromkeys(cells[hue])) if hue else [None]
    width = 0.8 / len(hues)
    for j, h in enumerate(hues):
        part = cells if h is None else cells[cells[hue] == h]
        pos = [xs.index(v) + (j - (len(hues) - 1) / 2) * width for v in part[x]]
        colour = colours[h] if h is not None else colours[None]
        bars = ax.bar(pos, part[metric], width * 0.92, yerr=part[f"{metric}.se"].fillna(0),
                      color=colour, edgecolor="0.25", linewidth=0.6, capsize=2,
                      label=None if h is None else sc.cell_text(h))  # fmt: skip
        for bar, mark in zip(bars, part["converged"], strict=True):
            if mark != "yes":
                bar.set_hatch(HATCH)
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
    colours = dict(zip(hues, _palette(len(hues)), strict=False))
    colours[None] = _palette(1)[0]
    with plot.style():
        fig = plot.figure((13.0, 6.6))
        axes = fig.subplots(2, 3).ravel()
        for ax, m in zip(axes, sc.SHOWN, strict=True):
            _bars(ax, g.cells, x, hue, m, colours)
            ax.set_xlabel(x)
        _legend(fig, axes[0], hue, hatch=not (g.cells["converged"] == "yes").all())
        fig.suptitle(f"grid {g.name}: {VALUE_LABELS[PRIMARY]}, mean ± s.e. over seeds, "
                     f"{_n_text(g.cells)}")  # fmt: skip
        return plot.save(fig, out, g.name, dpi=DPI)


def _legend(fig, ax, title, hatch: bool):
    from matplotlib.patches import Patch

    handles, labels = ax.get_legend_handles_labels()
    if hatch:
        handles.append(Patch(facecolor="white", edgecolor="0.25", hatch=HATCH))
        labels.append("not converged")
    if handles:
        fig.legend(handles, labels, loc="outside right upper", title=title, frameon=False,
                   fontsize="small")  # fmt: skip


def choices_figure(scenario: str, part: pd.DataFrame, out: Path) -> list[Path]:
    """``choices_<scenario>.png``: rows = metrics, columns = design axes (each choice averaged
    over the others) and the best cells; every panel on its own scale."""
    part = part.reset_index(drop=True)
    best = part["axis"].str.startswith("best by")
    axes_names = list(dict.fromkeys(part.loc[~best, "axis"]))
    columns = [*axes_names, *(["best"] if best.any() else [])]
    palette = _palette(len(columns))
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
                bars = ax.bar(
                    range(len(rows)),
                    rows[m],
                    0.75,
                    yerr=rows[f"{m}.se"].fillna(0),
                    color=palette[j],
                    edgecolor="0.25",
                    linewidth=0.6,
                    capsize=2,
                )
                for bar, mark in zip(bars, rows["converged"], strict=True):
                    if mark != "yes":
                        bar.set_hatch(HATCH)
                if m == "success_rate":
                    ax.set_ylim(0, 1.05)
                ax.set_xticks(range(len(rows)), ticks if i == len(sc.SHOWN) - 1 else [],
                              rotation=30, ha="right", fontsize="small")  # fmt: skip
                if j == 0:
                    ax.set_ylabel(LABELS[m])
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


def _palette(n: int) -> list:
    """:data:`PALETTE` with its two orange-red colours apart (blue, orange, green, pink, ...)."""
    base = sns.color_palette(PALETTE, 10)
    order = [0, 1, 2, 4, 3, 5, 6, 7, 8, 9]
    return [base[order[i % 10]] for i in range(max(n, 1))]


# ----------------------------------------------------------------------------------- curves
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
    palette = _palette(len(first))
    second = list(dict.fromkeys(runs[hue_cols[1]])) if len(hue_cols) > 1 else []
    style = {}
    for _, r in runs.iterrows():
        colour = palette[first.index(r[hue_cols[0]]) % len(palette)]
        line = STYLES[second.index(r[hue_cols[1]]) % len(STYLES)] if second else "-"
        style[r["hue"]] = (colour, line)
    return style


# ------------------------------------------------------------------------- mean vs sampling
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


# -------------------------------------------------------------------------------- the files
def _csv(df: pd.DataFrame, path: Path) -> Path:
    df = df.drop(columns=[c for c in df if df[c].map(type).eq(list).any()])  # runs, values
    write_csv(path, df, index=False, float_format="%.6g")
    return path


def _load(results: Path) -> tuple[pd.DataFrame, pd.DataFrame]:
    tables = StudyTables(results)
    final = tables.final()
    if final.empty:
        raise ConfigError(f"results={results}: no final.csv with finished runs there")
    return final, tables.curves()


def study_figures(results: Path, out: Path, compare: Path | None = None) -> list[Path]:
    """Every figure, table and ``findings.md`` of the study under `results` (beside the study
    under `compare`, when given); returns the written files."""
    final, curves = _load(results)
    other = None
    if compare is not None:
        if not (Path(compare) / "final.csv").exists():
            raise ConfigError(f"compare={compare}: no final.csv there (a study's results folder)")
        other = (Path(compare).name, *_load(Path(compare)))
    a = analyse(Path(results).name, final, curves, other)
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
