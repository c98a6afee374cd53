"""Figures of the study (SPEC section 9) from whatever run directories exist.

``crowdexp figures [roots=outputs] [out=outputs/figures] [tables=outputs/tables]
[value=mean_action]`` aggregates every run under ``roots`` (:mod:`crowdexp.analysis.runs.table`),
writes the tables and then each figure that the runs allow; a figure without data is skipped
with one line naming what is missing. ``crowdexp render RUN_DIR`` draws one run's evaluation
episode (PNG and GIF).

Every value plotted per run is one of its final values (:mod:`crowdexp.analysis.runs.final_values`):
by default its final evaluation on unseen seeds with the mean action (``value=sampled``: with
sampled actions; ``value=tail``: the mean over the last 5 % of its training iterations), and
each figure's title and axes say which. The sweep's bars are the exception: a sweep ranks its
trials by the training tail (its objective), so they show the tail. Error bars and bands are
standard errors over runs (seeds). Figures are built on ``matplotlib.figure.Figure`` with an
Agg canvas (no pyplot) and drawn with seaborn; paper-style ones are written as PNG and PDF.
"""

from __future__ import annotations

from collections.abc import Iterable
from pathlib import Path

import numpy as np
import pandas as pd
import seaborn as sns
from matplotlib.figure import Figure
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
from crowdexp.analysis.runs.table import (
    as_paths,
    collect,
    combination,
    final_table,
    find_sweeps,
    main_study,
    study_runs,
)
from crowdexp.errors import ConfigError, check_choice
from crowdexp.viz import plot
from crowdexp.viz.plot import LABELS, ORDER, PAPER_DPI

BEST_MIN_SUCCESS = 0.9  # the "best combination" is the lowest energy among those this successful
Result = list[Path] | str  # written files, or the message naming what is missing


# ------------------------------------------------------------------------------------ helpers
def _roots_text(roots) -> str:
    return ", ".join(str(r) for r in as_paths(roots))


def _figure_legend(fig: Figure, ax, title: str | None = None) -> None:
    """Move the legend of ``ax`` below the figure, in one row."""
    legend = ax.get_legend()
    if legend is None:
        return
    handles, labels = ax.get_legend_handles_labels()
    legend.remove()
    fig.legend(handles, labels, loc="outside lower center", ncols=len(labels), title=title,
               frameon=False)  # fmt: skip


# ------------------------------------------------------------------------------------- sweeps
def _pair_columns(top: pd.DataFrame) -> pd.DataFrame:
    """``dynamics`` and ``frame`` of top5.csv rows: their own columns, else parsed from
    ``pair`` (``polar_vel-egocentric``, or any spelling that holds both names)."""
    top = top.copy()
    pair = top["pair"].astype(str) if "pair" in top.columns else pd.Series("", index=top.index)
    for key in ("dynamics", "frame"):
        if key not in top.columns:
            names = sorted(ORDER[key], key=len, reverse=True)
            top[key] = [next((n for n in names if n in p), None) for p in pair]
    return top


def sweep_table(final: pd.DataFrame, roots) -> pd.DataFrame:
    """The top-5 trials (by the sweep's objective: the reward's training tail) of each
    (dynamics, frame) pair over every sweep folder under ``roots``: the rows of its ``top5.csv``
    where it has one, and its trial run directories (their ``tail.*`` values) for the pairs that
    top5.csv lacks. A pruned trial is left out: its tail is that of a training stopped early,
    not the objective of a finished trial (Optuna ranks only COMPLETE trials)."""
    sweep_rows = final["source"] == "sweep"
    if "pruned" in final.columns:
        sweep_rows &= ~final["pruned"].fillna(False).astype(bool)
    trials = as_metrics(final[sweep_rows], TAIL)
    parts = []
    for sweep in find_sweeps(roots):
        mine = trials[trials["sweep"] == str(sweep)]
        if (sweep / "top5.csv").is_file():
            top5 = _pair_columns(pd.read_csv(sweep / "top5.csv"))
            listed = pd.MultiIndex.from_frame(top5[["dynamics", "frame"]])
            unlisted = ~pd.MultiIndex.from_frame(mine[["dynamics", "frame"]]).isin(listed)
            mine = pd.concat([top5, mine[unlisted]], ignore_index=True)
        parts.append(mine.assign(sweep=str(sweep)))
    cols = ["sweep", "trial", "dynamics", "frame", "reward", "energy"]
    if not parts:
        return pd.DataFrame(columns=cols)
    table = pd.concat(parts, ignore_index=True).dropna(subset=["dynamics", "frame", "reward"])
    table = table.sort_values("reward", ascending=False).groupby(["dynamics", "frame"]).head(5)
    return table[[c for c in cols if c in table.columns]].reset_index(drop=True)


def sweep_bars(final: pd.DataFrame, roots, out: Path) -> Result:
    """Top-5 reward and energy bars per (dynamics, frame), mean +- s.e. over the 5 trials."""
    top = sweep_table(final, roots)
    if top.empty:
        return (
            f"no sweep results: no top5.csv or trial_<n>/ run directories under "
            f"{_roots_text(roots)} (a sweep writes them to outputs/sweeps/<name>/)"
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
        _figure_legend(fig, axes[0], "frame")
        for ax in axes[1:]:
            if ax.get_legend():
                ax.get_legend().remove()
        n = top.groupby(["dynamics", "frame"]).size()
        fig.suptitle(
            f"Hyperparameter sweep: top-{n.max()} trials per (dynamics, frame), "
            f"mean ± standard error; {VALUE_LABELS[TAIL]}"
        )
        return plot.save(fig, out, "sweep_top5", dpi=PAPER_DPI, pdf=True)


# ---------------------------------------------------------------------------- main study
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
        _figure_legend(fig, axes[0, 0])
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


# ----------------------------------------------------------------------------------- studies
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


# ------------------------------------------------------------------------------------- driver
def make_figures(
    roots: str | Path | Iterable[str | Path] = ("outputs",),
    out: str | Path = "outputs/figures",
    df: pd.DataFrame | None = None,
    value: str = PRIMARY,
) -> dict[str, Result]:
    """Every figure the runs under ``roots`` allow (``df``: their :func:`collect` table, when
    already loaded), each run's ``value`` plotted
    (:data:`~crowdexp.analysis.runs.final_values.VALUES`: ``mean_action``, ``sampled`` or
    ``tail``). Returns figure name -> written files, or the message naming what is missing."""
    check_choice("value", value, VALUES)
    out = Path(out)
    df = collect(roots) if df is None else df
    final = final_table(df)
    results: dict[str, Result] = {"sweep_top5": sweep_bars(final, roots, out)}
    final = as_metrics(final, value) if len(final) else final
    main = main_study(final) if len(final) else final
    if main.empty:
        missing = f"no training runs (config.yaml + metrics.csv) under {_roots_text(roots)}"
        for key in ("choice_energy", "training_curves", "training_curves_zoom"):
            results[key] = missing
    rows = df[df["run_dir"].isin(main["run_dir"])]
    for scenario in sorted(main["scenario"].dropna().unique()):
        results[f"choice_energy_{scenario}"] = choice_energy_bars(main, scenario, out, value)
        results[f"training_curves_{scenario}"] = training_curves(rows, scenario, out)
        results[f"training_curves_{scenario}_zoom"] = training_curves(rows, scenario, out, True)
    results["exponent_study"] = exponent_curves(final, out, value)
    results["collision_study"] = collision_curves(final, out, value)
    results["scenarios"] = scenario_figure(out)
    return results


# ------------------------------------------------------------------------------- per run
def load_trajectory(run_dir: str | Path) -> dict[str, np.ndarray]:
    """A run's ``trajectory.npz`` (written by :func:`crowdexp.sim.record.record_episode`)."""
    from crowdexp.runs.rundir import load_npz

    return load_npz(Path(run_dir) / "trajectory.npz")


def render_run(run_dir: str | Path, episodes: int = 1, rebuild: bool = False,
               fps: int = 12, stride: int = 2, out: Path | None = None) -> list[Path]:  # fmt: skip
    """Write ``trajectory.png`` and ``trajectory.gif`` into ``run_dir`` from its
    ``trajectory.npz``, recorded again from ``checkpoint.pt`` when missing (or ``rebuild``).
    ``out``: a shipped policy's directory instead (:mod:`crowdexp.runs.policies`, read-only):
    its episode is recorded into ``out/trajectory.npz`` and drawn there."""
    from crowdexp.runs.lock import RunLock
    from crowdexp.viz.scene import save_trajectory_gif, save_trajectory_png

    run_dir = Path(run_dir)
    if out is not None:
        from crowdexp.runs.policies import record_policy

        out = Path(out)
        if rebuild or not (out / "trajectory.npz").is_file():
            record_policy(run_dir, out / "trajectory.npz")
        traj = load_trajectory(out)
        return [
            save_trajectory_png(traj, out / "trajectory.png"),
            save_trajectory_gif(traj, out / "trajectory.gif", fps=fps, stride=stride),
        ]
    if not (run_dir / "config.yaml").is_file():
        raise ConfigError(f"{run_dir} is not a run directory (no config.yaml)")
    with RunLock(run_dir, "rendering"):  # it writes into the run: not while it trains
        if rebuild or not (run_dir / "trajectory.npz").is_file():
            if not (run_dir / "checkpoint.pt").is_file():
                raise ConfigError(
                    f"{run_dir} has no trajectory.npz and no checkpoint.pt to record one"
                )
            from crowdexp.runs.evaluate import evaluate_run

            evaluate_run(run_dir, episodes=episodes, trajectory=True)
        traj = load_trajectory(run_dir)
        return [
            save_trajectory_png(traj, run_dir / "trajectory.png"),
            save_trajectory_gif(traj, run_dir / "trajectory.gif", fps=fps, stride=stride),
        ]
