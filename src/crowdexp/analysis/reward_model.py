"""Simplified reward model (SPEC section 10): one agent walks a distance d at constant speed v.

R(v) = gamma^T c_g [if it arrives within T_max]
       + sum_{i=0}^{T} gamma^i (c_p v dt - c_v |v - v_0|^c_e - c_t),
with T = min(T_max, ceil(d / (v dt))). Interpretations made here:

- The sum runs from i = 0 to T inclusive (T + 1 terms) exactly as written, also for the progress
  term, so the undiscounted progress is c_p v dt (T + 1), slightly more than d.
- ceil() is taken with a 1e-9 tolerance so that float noise (8 / (2 / 12) = 48.000000000000007)
  does not add a step; the agent arrives iff ceil(d / (v dt)) <= T_max.
- Walk energy (SPEC 7) is E(v) dt summed over the T steps walked, E = e_s + e_w v^2, undiscounted.
- Energy-based reward (d), the SPEC form and headline (``energy_reward``): the energy term alone,
  -sum_{i=0}^{T} gamma^i E(v) dt, with no goal, progress or other term. Like R(v) the sum has
  T + 1 terms as written (``energy_terms="T+1"``), so at gamma = 1 it is -(T + 1) E(v) dt, one
  step more than the walk energy, and its optimum lies a little below sqrt(e_s / e_w);
  ``energy_terms="T"`` sums i = 0..T-1, the T steps walked, which makes gamma = 1 exactly minus
  the walk energy. Optima are searched over the speed grid plus v = 0 (standing still: never
  arrives, T = T_max, pays e_s dt per step).
- The second, labelled variant (``energy_goal_progress_reward``) is what the SPEC 6 energy option
  pays: -E dt replaces R_v and R_t while the goal and progress terms stay,
  gamma^T c_g [arrived] + sum_{i=0}^{T} gamma^i (c_p v dt - E(v) dt) (always T + 1 terms).
- energy_reward_gamma_switch: the energy term alone never pays for arriving, so when discounting
  makes the T_max standing steps cheaper than any walk, v* of (d) jumps from a walking speed to
  v = 0. The key is the smallest gamma (bisection to gamma_tol) at which v* still walks to the
  goal; below it v* = 0. Bisection assumes one switch: the tests check it on a gamma grid. None
  in the JSON when v* does not walk even at gamma = 1.
- Normalisation is min-max to [0, 1] (a constant curve maps to 0); for (b) over 1 < v < 2
  (strict, configurable), for (a) over the whole plotted speed grid.
- Grids: speeds from v_min to v_max with step <= v_step (both ends included); ties in argmax go
  to the slowest speed.
- cv_threshold: because progress is not capped at d, the ceil() sawtooth makes a speed just below
  v_max (1.999 m/s, one step more) beat v_max = 2 m/s itself even at c_v = 0, so the literal test
  "v* == v_max" would give 0. v* therefore counts as "at v_max" when it needs at most
  vmax_band_steps (default 1) more steps than v_max does; vmax_band_steps=0 is the literal test.
  It is None in the JSON when no c_v in 0..cv_max qualifies.
- The reward coefficients are the simulator's: :class:`RewardModelParams` is a
  :class:`~crowdexp.sim.reward.RewardConfig` (same names, defaults, checks and rules as
  ``reward.<key>`` of a run, written here without the ``reward.`` prefix: ``c_v=0.5``) plus the
  model's own parameters. ``c_c`` (contacts) does not enter the one-agent model, and the model
  computes both the comfort form and the energy form whatever ``energy`` says.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, fields, replace
from pathlib import Path

import numpy as np

from crowdexp.errors import ConfigError, check_choice
from crowdexp.fileio import atomic_open, write_text
from crowdexp.jsonio import dumps
from crowdexp.params import param
from crowdexp.sim.reward import RewardConfig

_EPS = 1e-9
GRID_MAX = 1e5  # points of any one grid (speeds, c_e, c_v, gamma) or steps T_max


@dataclass
class RewardModelParams(RewardConfig):
    """The SPEC reward's coefficients (inherited from RewardConfig: c_g, c_p, c_v, c_e, c_c,
    c_t, v_0, energy, e_s, e_w) and the parameters of the one-agent model and its figures."""

    gamma: float = param(0.99, "discount factor, in (0, 1]", gt=0, le=1)
    T_max: int = param(200, "episode length, steps", ge=1, le=int(GRID_MAX))
    d: float = param(8.0, "distance to the goal, m", gt=0)
    dt: float = param(1.0 / 12.0, "decision interval, s", gt=0)
    v_min: float = param(0.001, "slowest speed of the grid, m/s (> 0)", gt=0)
    v_max: float = param(2.0, "fastest speed of the grid, m/s", gt=0)
    v_step: float = param(0.001, "speed grid step (or finer), m/s", gt=0)
    ce_min: float = param(1.0, "lower end of the c_e search for (b)", gt=0)
    ce_max: float = param(3.0, "upper end of the c_e search for (b)", gt=0)
    ce_step: float = param(0.01, "c_e search step (or finer)", gt=0)
    window_min: float = param(1.0, "(b) normalisation window lower bound (exclusive), m/s", ge=0)
    window_max: float = param(2.0, "(b) normalisation window upper bound (exclusive), m/s", ge=0)
    cv_max: float = param(5.0, "upper end of the c_v threshold search (from 0)", gt=0)
    cv_step: float = param(0.001, "c_v threshold search step (or finer)", gt=0)
    vmax_band_steps: int = param(
        1, "v* counts as v_max if it needs <= this many more steps than v_max", ge=0
    )
    cv_plot_max: float = param(1.5, "upper end of the c_v axis of figure (c)", gt=0)
    ce_values: list[float] = param(factory=lambda: [1.0, 1.5, 2.0, 3.0], doc="(c) c_e curves", gt=0)
    gammas: list[float] = param(
        factory=lambda: [0.9, 0.95, 0.99, 0.999, 1.0], doc="(c), (d)", gt=0, le=1
    )
    ce_gamma_panel: float = param(
        2.0, "c_e of the gamma panel of (c) (at c_e = 1 gamma changes nothing)", gt=0
    )
    energy_terms: str = param(
        "T+1", '(d) sums i = 0..T ("T+1", as written) or the T walked steps ("T")'
    )
    gamma_tol: float = param(
        1e-6, "bisection tolerance of energy_reward_gamma_switch", gt=0, lt=0.1
    )
    d_gamma_min: float = param(0.9, "lower end of the v*-versus-gamma curve of (d)", gt=0, lt=1)
    d_gamma_step: float = param(0.0005, "gamma step (or finer) of that curve", gt=0)
    out_dir: str = param("outputs/figures", "figures, CSV data, reward_model.json (make: results/)")

    def validate(self) -> None:
        validate(self)


HEADLINE_KEYS = (
    "ce_opt",
    "v_opt",
    "v_opt_ce2",
    "cv_threshold",
    "energy_reward_opt_v",  # (d), SPEC form: the energy term alone, at gamma
    "energy_reward_opt_v_gamma1",  # (d), SPEC form, at gamma = 1
    "energy_reward_gamma_switch",  # (d): below this gamma v* = 0 (standing still)
    "energy_goal_progress_reward_opt_v",  # (d) variant with goal and progress terms, at gamma
)
ENERGY_TERMS = ("T+1", "T")


def _grid(lo: float, hi: float, step: float) -> np.ndarray:
    """lo..hi inclusive with a spacing of at most `step`."""
    return np.round(np.linspace(lo, hi, max(2, math.ceil((hi - lo) / step - _EPS) + 1)), 10)


def speed_grid(p: RewardModelParams, include_zero: bool = False) -> np.ndarray:
    v = _grid(p.v_min, p.v_max, p.v_step)
    return np.concatenate([[0.0], v]) if include_zero else v


def _steps_needed(v, p: RewardModelParams) -> np.ndarray:
    """ceil(d / (v dt)) (inf for v <= 0)."""
    v = np.asarray(v, dtype=float)
    with np.errstate(divide="ignore"):
        x = np.where(v > 0, p.d / (np.where(v > 0, v, 1.0) * p.dt), np.inf)
    return np.ceil(x - _EPS)


def arrives(v, p: RewardModelParams) -> np.ndarray:
    """Whether walking at speed v reaches the goal within T_max steps."""
    return _steps_needed(v, p) <= p.T_max


def walk_steps(v, p: RewardModelParams) -> np.ndarray:
    """T = min(T_max, ceil(d / (v dt))) as integers (T_max for v <= 0)."""
    return np.minimum(_steps_needed(v, p), p.T_max).astype(int)


def _disc_sum(n_terms, gamma: float) -> np.ndarray:
    """sum_{i=0}^{n-1} gamma^i."""
    n = np.asarray(n_terms, dtype=float)
    return n if gamma == 1.0 else (1.0 - gamma**n) / (1.0 - gamma)


def _goal(v, p: RewardModelParams) -> np.ndarray:
    return np.where(arrives(v, p), p.gamma ** walk_steps(v, p) * p.c_g, 0.0)


def _out(x):
    return float(x) if np.ndim(x) == 0 else x


def reward(v, p: RewardModelParams):
    """R(v) of SPEC 10 (vectorised over v)."""
    v = np.asarray(v, dtype=float)
    per_step = p.c_p * v * p.dt - p.c_v * np.abs(v - p.v_0) ** p.c_e - p.c_t
    return _out(_goal(v, p) + _disc_sum(walk_steps(v, p) + 1, p.gamma) * per_step)


def walk_energy(v, p: RewardModelParams):
    """Energy of the walk, J/kg: (e_s + e_w v^2) dt over the T steps walked."""
    v = np.asarray(v, dtype=float)
    return _out(walk_steps(v, p) * (p.e_s + p.e_w * v**2) * p.dt)


def energy_reward(v, p: RewardModelParams):
    """(d), SPEC form: the energy term alone, -sum_{i=0}^{T} gamma^i E(v) dt (vectorised).

    T + 1 terms with ``energy_terms="T+1"`` (as written), T terms with ``"T"``.
    """
    v = np.asarray(v, dtype=float)
    n_terms = walk_steps(v, p) + (1 if p.energy_terms == "T+1" else 0)
    return _out(-_disc_sum(n_terms, p.gamma) * (p.e_s + p.e_w * v**2) * p.dt)


def energy_goal_progress_reward(v, p: RewardModelParams):
    """(d) variant, the SPEC 6 energy option: goal + sum_{i=0}^{T} gamma^i (c_p v dt - E(v) dt)."""
    v = np.asarray(v, dtype=float)
    per_step = (p.c_p * v - (p.e_s + p.e_w * v**2)) * p.dt
    return _out(_goal(v, p) + _disc_sum(walk_steps(v, p) + 1, p.gamma) * per_step)


def optimal_speed(p: RewardModelParams) -> float:
    """Reward-optimal speed on the speed grid."""
    v = speed_grid(p)
    return float(v[np.argmax(reward(v, p))])


def optimal_speed_vs_cv(c_vs, p: RewardModelParams, chunk: int = 512) -> np.ndarray:
    """v* for each c_v (R is linear in c_v, so this is a matrix argmax)."""
    v = speed_grid(p)
    base = reward(v, replace(p, c_v=0.0))
    slope = _disc_sum(walk_steps(v, p) + 1, p.gamma) * np.abs(v - p.v_0) ** p.c_e
    c_vs = np.asarray(c_vs, dtype=float)
    out = [
        v[np.argmax(base[None, :] - c[:, None] * slope[None, :], axis=1)]
        for c in np.array_split(c_vs, max(1, math.ceil(c_vs.size / chunk)))
    ]
    return np.concatenate(out)


def normalise(x: np.ndarray) -> np.ndarray:
    span = np.max(x) - np.min(x)
    return (x - np.min(x)) / span if span > 0 else np.zeros_like(x)


def normalised_mse(c_e: float, p: RewardModelParams) -> float:
    """MSE between normalised R(v) (with this c_e) and normalised -energy over the window."""
    v = speed_grid(p)
    v = v[(v > p.window_min) & (v < p.window_max)]
    r = normalise(reward(v, replace(p, c_e=c_e)))
    return float(np.mean((r - normalise(-walk_energy(v, p))) ** 2))


def mse_curve(p: RewardModelParams) -> tuple[np.ndarray, np.ndarray]:
    ces = _grid(p.ce_min, p.ce_max, p.ce_step)
    return ces, np.array([normalised_mse(c, p) for c in ces])


def ce_opt(p: RewardModelParams) -> float:
    ces, mses = mse_curve(p)
    return float(ces[np.argmin(mses)])


def at_vmax(v, p: RewardModelParams) -> np.ndarray:
    """Whether speed v counts as v_max: at most vmax_band_steps more steps than v_max needs."""
    return walk_steps(v, p) <= walk_steps(speed_grid(p)[-1], p) + p.vmax_band_steps


def cv_threshold(p: RewardModelParams) -> float:
    """Smallest c_v in 0..cv_max (grid) where, with c_e = 1, v* is no longer at v_max (or nan)."""
    q = replace(p, c_e=1.0)
    c_vs = _grid(0.0, p.cv_max, p.cv_step)
    left = ~at_vmax(optimal_speed_vs_cv(c_vs, q), q)
    return float(c_vs[np.argmax(left)]) if left.any() else math.nan


def energy_reward_opt_v(p: RewardModelParams) -> float:
    """v* of (d), SPEC form, over the speed grid plus v = 0 (ties: the slowest)."""
    v = speed_grid(p, include_zero=True)
    return float(v[np.argmax(energy_reward(v, p))])


def energy_goal_progress_reward_opt_v(p: RewardModelParams) -> float:
    """v* of the (d) variant with goal and progress terms, over the grid plus v = 0."""
    v = speed_grid(p, include_zero=True)
    return float(v[np.argmax(energy_goal_progress_reward(v, p))])


def energy_reward_gamma_switch(p: RewardModelParams) -> float:
    """Smallest gamma at which v* of (d) walks to the goal (below it v* = 0), or nan.

    Bisection on gamma in (0, 1] to ``gamma_tol``; the predicate is "v* arrives within T_max".
    """

    def walks(gamma: float) -> bool:
        return bool(arrives(energy_reward_opt_v(replace(p, gamma=gamma)), p))

    if not walks(1.0):
        return math.nan
    lo, hi = 0.0, 1.0  # walks(hi) holds; at gamma -> 0 only E(v) dt of step 0 counts: v = 0
    while hi - lo > p.gamma_tol:
        mid = 0.5 * (lo + hi)
        lo, hi = (lo, mid) if walks(mid) else (mid, hi)
    return hi


def headline(p: RewardModelParams) -> dict:
    return {
        "ce_opt": ce_opt(p),
        "v_opt": optimal_speed(p),
        "v_opt_ce2": optimal_speed(replace(p, c_e=2.0)),
        "cv_threshold": cv_threshold(p),
        "energy_reward_opt_v": energy_reward_opt_v(p),
        "energy_reward_opt_v_gamma1": energy_reward_opt_v(replace(p, gamma=1.0)),
        "energy_reward_gamma_switch": energy_reward_gamma_switch(p),
        "energy_goal_progress_reward_opt_v": energy_goal_progress_reward_opt_v(p),
    }


def _g(x: float) -> str:
    return f"{x:g}"


def cv_plot_grid(p: RewardModelParams) -> np.ndarray:
    return _grid(0.0, p.cv_plot_max, p.cv_plot_max / 300)


def d_gamma_grid(p: RewardModelParams) -> np.ndarray:
    return _grid(p.d_gamma_min, 1.0, p.d_gamma_step)


def figure_data(p: RewardModelParams) -> dict[str, dict[str, np.ndarray]]:
    """The curves of figures (a)-(d): {table name: {column: values}}, one CSV file each.

    - ``a``: per speed v, R(v) at c_e = 1 and 2, minus the walk energy, and each normalised.
    - ``b``: per c_e, the normalised MSE of (b).
    - ``c``: per c_v, v* for each c_e of ``ce_values`` (at gamma) and for each gamma of
      ``gammas`` (at c_e = ``ce_gamma_panel``).
    - ``d``: per speed v (0 included), (d) in SPEC form and the goal + progress variant, per gamma.
    - ``d_opt``: per gamma (``d_gamma_min``..1), v* of both forms of (d).
    """
    v = speed_grid(p)
    r1, r2 = (reward(v, replace(p, c_e=c)) for c in (1.0, 2.0))
    neg_e = -walk_energy(v, p)
    a = {"v": v, "reward_ce1": r1, "reward_ce2": r2, "neg_walk_energy": neg_e}
    a |= {f"{k}_norm": normalise(a[k]) for k in ("reward_ce1", "reward_ce2", "neg_walk_energy")}
    ces, mses = mse_curve(p)
    c_vs = cv_plot_grid(p)
    c = {"c_v": c_vs}
    for c_e in p.ce_values:
        c[f"v_star_ce{_g(c_e)}_gamma{_g(p.gamma)}"] = optimal_speed_vs_cv(c_vs, replace(p, c_e=c_e))
    for g in p.gammas:
        q = replace(p, gamma=g, c_e=p.ce_gamma_panel)
        c[f"v_star_ce{_g(p.ce_gamma_panel)}_gamma{_g(g)}"] = optimal_speed_vs_cv(c_vs, q)
    v0 = speed_grid(p, include_zero=True)
    d = {"v": v0}
    for g in p.gammas:
        d[f"energy_reward_gamma{_g(g)}"] = energy_reward(v0, replace(p, gamma=g))
    for g in p.gammas:
        d[f"energy_goal_progress_reward_gamma{_g(g)}"] = energy_goal_progress_reward(
            v0, replace(p, gamma=g)
        )
    gammas = d_gamma_grid(p)
    d_opt = {
        "gamma": gammas,
        "energy_reward_opt_v": np.array([energy_reward_opt_v(replace(p, gamma=g)) for g in gammas]),
        "energy_goal_progress_reward_opt_v": np.array(
            [energy_goal_progress_reward_opt_v(replace(p, gamma=g)) for g in gammas]
        ),
    }
    return {"a": a, "b": {"c_e": ces, "mse": mses}, "c": c, "d": d, "d_opt": d_opt}


def write_data(p: RewardModelParams, data: dict) -> dict[str, Path]:
    """Write each table of :func:`figure_data` as ``reward_model_<name>.csv`` into p.out_dir."""
    out = Path(p.out_dir)
    out.mkdir(parents=True, exist_ok=True)
    paths = {}
    for name, cols in data.items():
        path = out / f"reward_model_{name}.csv"
        table = np.column_stack([np.asarray(x, dtype=float) for x in cols.values()])
        with atomic_open(path, "w", newline="") as f:
            np.savetxt(f, table, fmt="%.10g", delimiter=",", header=",".join(cols), comments="")
        paths[name] = path
    return paths


def make_figures(p: RewardModelParams, data: dict | None = None) -> list[Path]:
    """Write reward_model_{a,b,c,d}.png into p.out_dir (from ``data``, else computed); return
    their paths."""
    from crowdexp.viz import plot

    data = figure_data(p) if data is None else data
    out = Path(p.out_dir)
    out.mkdir(parents=True, exist_ok=True)
    paths = []

    def save(fig, name):
        fig.tight_layout()
        plot.save_file(fig, out / name, dpi=120)
        paths.append(out / name)

    with plot.style(font_scale=1.0):
        a = data["a"]
        fig = plot.figure((7, 4.5), layout=None)
        ax = fig.subplots()
        for c_e in (1, 2):
            ax.plot(a["v"], a[f"reward_ce{c_e}_norm"], label=f"reward, $c_e$={c_e}")
        ax.plot(a["v"], a["neg_walk_energy_norm"], "k--", label="negative energy")
        ax.set(xlabel="speed v (m/s)", ylabel="normalised value (0-1)")
        ax.set_title("(a) Normalised reward and negative walk energy")
        ax.legend()
        save(fig, "reward_model_a.png")

        ces, mses = data["b"]["c_e"], data["b"]["mse"]
        i = int(np.argmin(mses))
        fig = plot.figure((7, 4.5), layout=None)
        ax = fig.subplots()
        ax.plot(ces, mses)
        ax.plot(ces[i], mses[i], "ro", label=f"minimum: $c_e$={ces[i]:.2f}, MSE={mses[i]:.2g}")
        ax.set(xlabel="comfort exponent $c_e$", ylabel="MSE (normalised reward vs -energy)")
        ax.set_title(f"(b) MSE over {p.window_min:g} < v < {p.window_max:g} m/s")
        ax.legend()
        save(fig, "reward_model_b.png")

        c = data["c"]
        thr = cv_threshold(p)
        fig = plot.figure((12, 4.5), layout=None)
        axes = fig.subplots(1, 2, sharey=True)
        for c_e in p.ce_values:
            axes[0].plot(c["c_v"], c[f"v_star_ce{_g(c_e)}_gamma{_g(p.gamma)}"], label=_g(c_e))
        if math.isfinite(thr):
            axes[0].axvline(thr, color="grey", ls=":", label=f"threshold {thr:.3f}")
        axes[0].legend(title="$c_e$")
        axes[0].set_title(f"(c) v* vs $c_v$ ($\\gamma$={p.gamma:g})")
        for g in p.gammas:
            axes[1].plot(c["c_v"], c[f"v_star_ce{_g(p.ce_gamma_panel)}_gamma{_g(g)}"], label=_g(g))
        axes[1].legend(title="$\\gamma$")
        axes[1].set_title(f"(c) v* vs $c_v$ ($c_e$={p.ce_gamma_panel:g})")
        axes[0].set_ylabel("reward-optimal speed v* (m/s)")
        for ax in axes:
            ax.set_xlabel("comfort weight $c_v$")
        save(fig, "reward_model_c.png")

        d, d_opt = data["d"], data["d_opt"]
        fig = plot.figure((18, 4.8), layout=None)
        axes = fig.subplots(1, 3)
        panels = (
            ("energy_reward", "(d) $-\\sum_{i=0}^{T} \\gamma^i E(v)\\,dt$ (energy term alone)"),
            ("energy_goal_progress_reward", "(d, variant) goal + progress $-$ E dt"),
        )
        for ax, (key, title) in zip(axes, panels, strict=False):
            for g in p.gammas:
                y = d[f"{key}_gamma{_g(g)}"]
                i = int(np.argmax(y))
                (line,) = ax.plot(d["v"], y, label=f"$\\gamma$={g:g}: v*={d['v'][i]:.3f}")
                ax.plot(d["v"][i], y[i], "o", color=line.get_color())
            ax.set(xlabel="speed v (m/s)", ylabel="discounted reward", title=title)
            ax.legend(fontsize="small")
        ax = axes[2]
        ax.plot(d_opt["gamma"], d_opt["energy_reward_opt_v"], label="energy term alone (SPEC)")
        ax.plot(d_opt["gamma"], d_opt["energy_goal_progress_reward_opt_v"], "--",
                label="goal + progress - E dt")  # fmt: skip
        switch = energy_reward_gamma_switch(p)
        if math.isfinite(switch):
            ax.axvline(switch, color="grey", ls=":", label=f"switch $\\gamma$={switch:.4f}")
        ax.set(xlabel="discount $\\gamma$", ylabel="optimal speed v* (m/s)")
        ax.set_title("(d) optimum vs $\\gamma$ (v* = 0: standing still)")
        ax.legend(fontsize="small")
        save(fig, "reward_model_d.png")
    return paths


def write_json(
    p: RewardModelParams, head: dict, data_files: dict[str, Path] | None = None
) -> tuple[Path, str]:
    """Write reward_model.json (headline numbers, the CSV file of each figure's curves, the
    parameters) as strict JSON (nan -> null); return its path and text."""
    files = {k: Path(x).name for k, x in (data_files or {}).items()}
    params = {f.name: getattr(p, f.name) for f in fields(RewardModelParams)}
    text = dumps({**head, "data_files": files, "params": params}, indent=2)
    path = Path(p.out_dir) / "reward_model.json"
    write_text(path, text + "\n")
    return path, text


def validate(p: RewardModelParams) -> None:
    """What involves several parameters (each number's own rule is on its field)."""
    from crowdexp.command_options import check_list

    check_choice("energy_terms", p.energy_terms, ENERGY_TERMS)
    check_choice("kind", p.kind, ["spec"])  # the model is the SPEC reward's
    check_list("gammas", p.gammas, "e.g. gammas=[0.9,1.0]")
    check_list("ce_values", p.ce_values, "e.g. ce_values=[1.0,2.0]")
    checks = [
        ("v_min", p.v_min < p.v_max, "in (0, v_max)"),
        ("ce_min", p.ce_min <= p.ce_max, "in (0, ce_max]"),
        ("window_min", p.window_min < p.window_max, "< window_max"),
    ]
    for key, ok, rule in checks:
        if not ok:
            raise ConfigError(f"{key}={getattr(p, key)!r} is out of range; allowed: {rule}")
    sizes = {"v_step": (p.v_max - p.v_min) / p.v_step, "ce_step": (p.ce_max - p.ce_min) / p.ce_step,
             "cv_step": p.cv_max / p.cv_step, "d_gamma_step": (1 - p.d_gamma_min) / p.d_gamma_step,
             "T_max": p.T_max}  # fmt: skip
    for key, n in sizes.items():
        if n > GRID_MAX:
            raise ConfigError(f"{key}={getattr(p, key)!r} makes a grid of {n:.3g} points; "
                              f"allowed: at most {GRID_MAX:g} (a coarser step)")  # fmt: skip
    v = speed_grid(p)
    if np.count_nonzero((v > p.window_min) & (v < p.window_max)) < 2:
        raise ConfigError(
            f"window_min={p.window_min:g}, window_max={p.window_max:g}: the window holds fewer "
            "than 2 grid speeds; allowed: a window wider than v_step inside [v_min, v_max]"
        )
