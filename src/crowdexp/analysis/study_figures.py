"""Figures and findings of a study preset, drawn from its committed tables alone.

``crowdexp analyze study [results=results/study_small] [out=<results>/figures]`` reads
``final.csv`` and ``curves.parquet`` (:mod:`crowdexp.analysis.study_tables`) and writes:

- ``pairs.png``: energy / straight-line bound and success rate of every (dynamics, frame) pair;
- ``perception.png``: the same for each perception model, per scenario;
- ``collision.png``, ``exponent.png``: efficiency, contacts and success against c_c and c_e;
- ``mean_vs_sampling.png``: every grid's runs evaluated with the mean action and with sampling;
- ``curves_<grid>.png``: training reward and energy, mean +- standard error over seeds;
- ``findings.md``: the tables of the README's findings (means +- standard errors, run counts).

Bars and bands are means with their standard error over seeds (seaborn ``errorbar="se"``).
No training and no ``outputs/`` are needed.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path

import pandas as pd
import seaborn as sns

from crowdexp.analysis.figures import ORDER, _figure, _save, _style
from crowdexp.analysis.study_tables import StudyTables
from crowdexp.errors import ConfigError

PRIMARY = "mean_action"  # the action mode of the headline numbers
HEADLINE = ["efficiency", "success_rate", "contacts_per_agent", "energy"]  # findings columns
METRIC_LABELS = {
    "efficiency": "energy / straight-line bound",
    "success_rate": "success rate",
    "contacts_per_agent": "contacts per agent",
    "energy": "energy [J/kg]",
    "reward": "episode reward",
}


def _mean_se(values: pd.Series) -> str:
    v = values.dropna()
    if len(v) == 0:
        return "-"
    se = v.std(ddof=1) / math.sqrt(len(v)) if len(v) > 1 else float("nan")
    return f"{v.mean():.3g} ± {se:.2g}" if math.isfinite(se) else f"{v.mean():.3g}"


def findings_table(final: pd.DataFrame, by: list[str], metrics: list[str], mode: str = PRIMARY):
    """Markdown table: one row per value of `by`, ``mean ± se`` of each metric, and ``n``."""
    head = [*by, *(METRIC_LABELS.get(m, m) for m in metrics), "n"]
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    ranks = {key: {v: i for i, v in enumerate(_order_of(final, key))} for key in by}
    final = final.sort_values(by, key=lambda col: col.map(ranks[col.name]), kind="stable")
    for keys, group in final.groupby(by, sort=False):
        keys = keys if isinstance(keys, tuple) else (keys,)
        cells = [str(k) for k in keys] + [_mean_se(group[f"{mode}.{m}"]) for m in metrics]
        lines.append("| " + " | ".join([*cells, str(len(group))]) + " |")
    return "\n".join(lines)


def _bars(final: pd.DataFrame, x: str, hue: str | None, name: str, out: Path, title: str):
    metrics = ["efficiency", "success_rate", "contacts_per_agent"]
    with _style():
        fig = _figure((4.2 * len(metrics), 3.6))
        axes = fig.subplots(1, len(metrics))
        for ax, m in zip(axes, metrics, strict=True):
            sns.barplot(data=final, x=x, y=f"{PRIMARY}.{m}", hue=hue, errorbar="se", ax=ax,
                        order=_order_of(final, x), hue_order=_order_of(final, hue) if hue else None,
                        palette="deep" if hue else None, legend=ax is axes[0])  # fmt: skip
            ax.set_ylabel(METRIC_LABELS[m])
            ax.tick_params(axis="x", rotation=20)
        fig.suptitle(f"{title} (mean action, mean ± s.e. over seeds)")
        return _save(fig, out, name, pdf=False)


def _order_of(df: pd.DataFrame, key: str | None) -> list | None:
    if key is None:
        return None
    present = list(dict.fromkeys(df[key].dropna()))
    known = [v for v in ORDER.get(key, []) if v in present]
    rest = sorted((v for v in present if v not in known), key=_numeric_first)
    return known + rest


def _numeric_first(v):
    try:
        return (0, float(v), "")
    except (TypeError, ValueError):
        return (1, 0.0, str(v))


def _curves(curves: pd.DataFrame, final: pd.DataFrame, grid: str, hue: str, out: Path):
    keep = ["run", hue, *(["scenario"] if grid == "perception" else [])]
    runs = final[final["grid"] == grid][keep]
    df = curves.merge(runs, on="run")
    if df.empty:
        return []
    facet = "scenario" if grid == "perception" else None
    facets = _order_of(df, facet) if facet else [None]
    with _style():
        fig = _figure((11.0, 3.2 * len(facets)))
        axes = fig.subplots(len(facets), 2, squeeze=False)
        for row, value in zip(axes, facets, strict=True):
            part = df if value is None else df[df[facet] == value]
            for ax, metric in zip(row, ("reward", "energy"), strict=True):
                sns.lineplot(data=part, x="iteration", y=metric, hue=hue, errorbar="se", ax=ax,
                             hue_order=_order_of(df, hue), palette="tab20" if grid == "pairs"
                             else "deep", legend=ax is axes[0][0])  # fmt: skip
                ax.set_ylabel(METRIC_LABELS[metric] + (f" ({value})" if value else ""))
        legend = axes[0][0].get_legend()
        if legend is not None:  # one legend for the figure, on its right
            handles, labels = axes[0][0].get_legend_handles_labels()
            legend.remove()
            fig.legend(handles, labels, loc="outside right upper", title=hue, fontsize="small",
                       frameon=False)  # fmt: skip
        fig.suptitle(f"{grid}: training curves (sampled actions), mean ± s.e. over seeds")
        return _save(fig, out, f"curves_{grid}", pdf=False)


def _mean_vs_sampling(final: pd.DataFrame, out: Path):
    long = []
    for mode in ("mean_action", "sampled"):
        part = final[["grid", f"{mode}.efficiency", f"{mode}.success_rate"]].copy()
        part.columns = ["grid", "efficiency", "success_rate"]
        part["mode"] = mode
        long.append(part)
    df = pd.concat(long, ignore_index=True)
    with _style():
        fig = _figure((9.0, 3.4))
        axes = fig.subplots(1, 2)
        for ax, m in zip(axes, ("efficiency", "success_rate"), strict=True):
            sns.barplot(data=df, x="grid", y=m, hue="mode", errorbar="se", ax=ax,
                        order=_order_of(df, "grid"), legend=ax is axes[0])  # fmt: skip
            ax.set_ylabel(METRIC_LABELS[m])
        fig.suptitle("mean action against sampling, per grid (mean ± s.e. over runs)")
        return _save(fig, out, "mean_vs_sampling", pdf=False)


def study_figures(results: Path, out: Path) -> list[Path]:
    """Every figure and ``findings.md`` of the tables under `results`; returns written files."""
    tables = StudyTables(results)
    final, curves = tables.final(), tables.curves()
    if final.empty:
        raise ConfigError(f"results={results}: no final.csv with finished runs there")
    final = final.copy()
    final["pair"] = final["dynamics"] + "/" + final["frame"]
    written: list[Path] = []
    sections = []
    grids = set(final["grid"])
    if "pairs" in grids:
        pairs = final[final["grid"] == "pairs"]
        written += _bars(pairs, "dynamics", "frame", "pairs", out, "circle12: (dynamics, frame)")
        written += _curves(curves, final, "pairs", "pair", out)
        sections.append(("Which (dynamics, frame) pair? (circle12, agent perception)",
                         findings_table(pairs, ["dynamics", "frame"], HEADLINE)))  # fmt: skip
    if "perception" in grids:
        perc = final[final["grid"] == "perception"]
        for scenario in _order_of(perc, "scenario"):
            part = perc[perc["scenario"] == scenario]
            written += _bars(part, "perception", None, f"perception_{scenario}", out,
                             f"{scenario}: perception model (egocentric polar_vel)")  # fmt: skip
        written += _curves(curves, final, "perception", "perception", out)
        sections.append(("Which perception model? (egocentric, polar_vel)",
                         findings_table(perc, ["scenario", "perception"], HEADLINE)))  # fmt: skip
    for grid, key in (("collision", "reward.c_c"), ("exponent", "reward.c_e")):
        if grid in grids:
            part = final[final["grid"] == grid]
            written += _bars(part, key, None, grid, out, f"circle12: {key}")
            written += _curves(curves, final, grid, key, out)
            sections.append((f"{key} (circle12, egocentric polar_vel, agents)",
                             findings_table(part, [key], HEADLINE)))  # fmt: skip
    written += _mean_vs_sampling(final, out)
    both = [findings_table(final, ["grid"], ["efficiency", "success_rate"], mode)
            for mode in ("mean_action", "sampled")]  # fmt: skip
    sections.append(("Mean action (first table) against sampling (second)", "\n\n".join(both)))
    out.mkdir(parents=True, exist_ok=True)
    text = [f"# Findings of {results.name} (mean action; mean ± s.e. over seeds; n runs)", ""]
    for title, table in sections:
        text += [f"## {title}", "", table, ""]
    (out / "findings.md").write_text("\n".join(text))
    return [*written, out / "findings.md"]


@dataclass
class StudyFiguresOptions:
    """Options of ``crowdexp analyze study``."""

    results: str = "results/study_small"  # the preset's tables (final.csv, curves.parquet)
    out: str = ""  # figures and findings.md go here; empty: <results>/figures


def study_main(args: list[str]) -> int:
    """``crowdexp analyze study [results=results/study_small] [out=<results>/figures]``."""
    from crowdexp.command_options import parse_command

    opts = parse_command(StudyFiguresOptions, args, "analyze study")
    results = Path(opts.results)
    out = Path(opts.out) if opts.out else results / "figures"
    for path in study_figures(results, out):
        print(f"wrote {path}")
    return 0
