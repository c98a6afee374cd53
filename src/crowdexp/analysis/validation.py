"""``crowdexp validate``: pedestrian-science checks of trained policies and of the baselines.

    crowdexp validate fd policy=[orca,social_force,RUN_DIR] [densities=[0.5,1,2,3,4]]
    crowdexp validate rimea1 policy=...        # one walker, 2 m x 40 m: 26-34 s
    crowdexp validate juelich policy=...       # 10 m at 1 m/s in 10 s, also rotated by 45 deg
    crowdexp validate bottleneck policy=... [widths=[0.8,1.0,1.2,1.6,2.0,2.4]] [n_agents=100]
    crowdexp validate all policy=...           # the four in a row

(Lists may also be written ``policy=orca,social_force`` or, for one item, ``policy=orca``.)

A policy is ``orca``, ``social_force`` (driving ``cart_vel``, walking at 1.33 m/s when free; the
Juelich check asks them for 1 m/s; ``speed_sd=0.26`` gives the fundamental diagram's and the
bottleneck's agents desired speeds drawn from N(1.33, sd), clipped to [0.5, 1.9]) or a trained
run directory (its dynamics, observation model
and mean action; it walks at whatever speed it learned). Each check writes a CSV (and a figure)
under ``out`` (default ``outputs/validation``) and prints one line per policy. Measures come from
:mod:`crowdexp.analysis.pedestrian` (PedPy).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import ClassVar

import numpy as np
import pandas as pd
import torch

from crowdexp.analysis.pedestrian import (
    bottleneck_flow,
    crossing_time,
    density_speed,
    weidmann_speed,
)
from crowdexp.errors import ConfigError, check_choice
from crowdexp.sim.record import record_episode
from crowdexp.sim.validation_scenarios import MAX_DENSITY, Bottleneck, FlowCorridor, walker_corridor
from crowdexp.sim.world import DT
from crowdexp.validation import SEED_MAX, Float, Int

CHECKS = ("fd", "rimea1", "juelich", "bottleneck", "all")
BASELINES = ("orca", "social_force")
# fundamental diagram: corridor 3 m x 30 m fill, measured in x in [-2, 2] over t in [2, 8] s
FD_WIDTH, FD_FILL, FD_AREA_X, FD_WINDOW = 3.0, 30.0, (-2.0, 2.0), (2.0, 8.0)
RIMEA1 = {"length": 40.0, "width": 2.0, "speed": 1.33, "range": (26.0, 34.0)}
JUELICH = {"length": 10.0, "width": 2.0, "speed": 1.0, "expect": 10.0, "tol": 0.5}
BOTTLENECK_STEPS = 900  # 75 s: time for the room to empty


# ----------------------------------------------------------------------------------- policies
def policy_label(spec: str) -> str:
    return spec if spec in BASELINES else f"ppo:{Path(spec).name}"


def check_policy(spec: str) -> str:
    if spec in BASELINES:
        return spec
    from crowdexp.rundir import load_run_config

    try:
        load_run_config(Path(spec))
    except ConfigError:
        raise ConfigError(
            f"policy={spec!r} is neither a baseline nor a run directory; allowed values: "
            f"{', '.join(BASELINES)}, or a run directory (config.yaml, checkpoint.pt)"
        ) from None
    return spec


def run_episode(spec: str, scenario, max_steps: int, seed: int, speed: float = 1.33,
                speed_sd: float = 0.0) -> dict:  # fmt: skip
    """One episode of ``scenario`` (B = 1) driven by a baseline or a trained run's mean action;
    returns the recorded episode (:func:`crowdexp.sim.record.record_episode`). Baselines walk
    at ``speed`` when free, or per agent at N(speed, speed_sd) clipped to [0.5, 1.9] m/s."""
    from crowdexp.baselines.evaluate import baseline_policy
    from crowdexp.sim.env import CrowdEnv

    if spec in BASELINES:
        env = CrowdEnv(scenario, "cart_vel", 1, max_steps=max_steps, seed=seed)
        if speed_sd > 0:  # [1, N, 1] desired speeds, seeded
            g = torch.Generator().manual_seed(seed + 7919)
            draw = speed + speed_sd * torch.randn(1, scenario.n_agents, 1, generator=g)
            speed = draw.clamp(0.5, 1.9)
        policy = baseline_policy(spec, env, speed)
    else:
        from crowdexp.rundir import load_run_config
        from crowdexp.train import load_model, model_policy

        cfg = load_run_config(Path(spec))
        env = CrowdEnv(
            scenario, cfg.dynamics.kind, 1, reward=cfg.reward, perception=cfg.perception,
            frame=cfg.frame.kind, max_steps=max_steps, seed=seed,
        )  # fmt: skip
        policy = model_policy(load_model(Path(spec), cfg, env), "mean")
    return record_episode(env, policy, seed)


# ------------------------------------------------------------------------ fundamental diagram
def fundamental_diagram(policies: list[str], densities: list[float], seed: int = 0,
                        progress=None, speed_sd: float = 0.0) -> pd.DataFrame:  # fmt: skip
    """Speed against density in the middle of a filled corridor, per policy and density."""
    rows = []
    steps = math.ceil(FD_WINDOW[1] / DT) + 1
    x0, x1 = FD_AREA_X
    w = FD_WIDTH / 2
    area = [(x0, -w), (x1, -w), (x1, w), (x0, w)]
    for spec in policies:
        for rho in densities:
            sc = FlowCorridor(rho, FD_WIDTH, FD_FILL)
            traj = run_episode(spec, sc, steps, seed, speed_sd=speed_sd)
            dens, speed, frames = density_speed(traj, area, FD_WINDOW)
            rows.append({
                "policy": policy_label(spec), "set_density": rho, "n_agents": sc.n_agents,
                "density": dens, "speed": speed, "weidmann_speed": float(weidmann_speed(dens)),
                "frames": frames,
            })  # fmt: skip
            if progress:
                ref = rows[-1]["weidmann_speed"]
                progress(f"fd {policy_label(spec)} rho={rho}: density {dens:.2f}/m^2, "
                         f"speed {speed:.2f} m/s (Weidmann {ref:.2f})")  # fmt: skip
    return pd.DataFrame(rows)


def fd_rmse(table: pd.DataFrame) -> dict[str, float]:
    """RMSE [m/s] of the measured speeds to Weidmann's at the measured densities, per policy."""
    err = (table["speed"] - table["weidmann_speed"]) ** 2
    return {p: float(np.sqrt(e.mean())) for p, e in err.groupby(table["policy"], sort=False)}


def plot_fd(table: pd.DataFrame, path: Path) -> Path:
    fig, ax = _figure()
    rho = np.linspace(0.2, MAX_DENSITY, 200)
    ax.plot(rho, weidmann_speed(rho), color="black", lw=2, label="Weidmann (1993)")
    rmse = fd_rmse(table)
    for name, part in table.groupby("policy", sort=False):
        ax.plot(part["density"], part["speed"], "o-", label=f"{name} (RMSE {rmse[name]:.2f})")
    ax.set_xlabel("density [1/m$^2$] (PedPy classic, measurement area)")
    ax.set_ylabel("mean speed [m/s]")
    ax.set_xlim(0, MAX_DENSITY)
    ax.set_ylim(0, 2.1)
    ax.set_title("Fundamental diagram: 3 m corridor, unidirectional", fontsize=10)
    ax.legend(fontsize=8)
    return _save(fig, path)


# ------------------------------------------------------------------ single-walker travel times
def travel_time(spec: str, length: float, width: float, speed: float, angle: float,
                seed: int = 0) -> float:  # fmt: skip
    """Seconds one walker takes for ``length`` m of a corridor rotated by ``angle`` degrees."""
    sc, start, axis = walker_corridor(length, width, angle)
    steps = math.ceil(3 * length / speed / DT)  # time for a walker 3x too slow
    traj = run_episode(spec, sc, steps, seed, speed)
    return crossing_time(traj, start.numpy(), axis.numpy(), length)


def rimea1(policies: list[str], seed: int = 0, progress=None) -> pd.DataFrame:
    """RiMEA test 1: one pedestrian, 40 m of a 2 m corridor at 1.33 m/s: 26-34 s."""
    lo, hi = RIMEA1["range"]
    rows = []
    for spec in policies:
        t = travel_time(spec, RIMEA1["length"], RIMEA1["width"], RIMEA1["speed"], 0.0, seed)
        rows.append({"policy": policy_label(spec), "travel_time_s": t, "min_s": lo, "max_s": hi,
                     "passed": bool(lo <= t <= hi)})  # fmt: skip
        if progress:
            verdict = "pass" if rows[-1]["passed"] else "FAIL"
            progress(f"rimea1 {policy_label(spec)}: {t:.2f} s ({verdict})")
    return pd.DataFrame(rows)


def juelich(policies: list[str], seed: int = 0, progress=None) -> pd.DataFrame:
    """10 m of a 2 m corridor at 1 m/s takes 10 s (+-0.5 s), along x and rotated by 45 deg."""
    rows = []
    for spec in policies:
        for angle in (0.0, 45.0):
            t = travel_time(spec, JUELICH["length"], JUELICH["width"], JUELICH["speed"], angle,
                            seed)  # fmt: skip
            ok = abs(t - JUELICH["expect"]) <= JUELICH["tol"]
            rows.append({"policy": policy_label(spec), "angle_deg": angle, "travel_time_s": t,
                         "expected_s": JUELICH["expect"], "passed": bool(ok)})  # fmt: skip
            if progress:
                progress(f"juelich {policy_label(spec)} {angle:g} deg: {t:.2f} s "
                         f"({'pass' if ok else 'FAIL'})")  # fmt: skip
    return pd.DataFrame(rows)


# ---------------------------------------------------------------------------------- bottleneck
def bottleneck(policies: list[str], widths: list[float], n_agents: int = 100, seed: int = 0,
               progress=None, speed_sd: float = 0.0) -> pd.DataFrame:  # fmt: skip
    """Flow through a bottleneck against its width (PedPy N(t) at the bottleneck's exit)."""
    rows = []
    for spec in policies:
        for w in widths:
            sc = Bottleneck(n_agents, w)
            traj = run_episode(spec, sc, BOTTLENECK_STEPS, seed, speed_sd=speed_sd)
            line = [(sc.depth, -w / 2), (sc.depth, w / 2)]
            flow = bottleneck_flow(traj, line)
            rows.append({"policy": policy_label(spec), "width": w, "n_agents": n_agents, **flow,
                         "specific_flow": flow["flow"] / w})  # fmt: skip
            if progress:
                progress(f"bottleneck {policy_label(spec)} w={w}: flow {flow['flow']:.2f}/s, "
                         f"{flow['crossed']}/{n_agents} through")  # fmt: skip
    return pd.DataFrame(rows)


def bottleneck_fit(table: pd.DataFrame) -> dict[str, dict]:
    """Per policy: least-squares line flow = slope * width + intercept, its R^2, whether
    everyone got through at every width, and whether the flow grows about linearly with width
    (slope > 0 and R^2 >= 0.9)."""
    out = {}
    for name, part in table.groupby("policy", sort=False):
        ok = part["flow"].notna()
        w, j = part["width"][ok].to_numpy(), part["flow"][ok].to_numpy()
        if len(w) < 2:
            out[name] = {"slope": math.nan, "intercept": math.nan, "r2": math.nan, "passed": False}
            continue
        slope, icpt = np.polyfit(w, j, 1)
        res = j - (slope * w + icpt)
        tot = ((j - j.mean()) ** 2).sum()
        r2 = float(1 - (res**2).sum() / tot) if tot > 0 else math.nan
        everyone = bool((part["crossed"] == part["n_agents"]).all())
        passed = bool(slope > 0 and r2 >= 0.9 and ok.all())
        out[name] = {"slope": float(slope), "intercept": float(icpt), "r2": r2,
                     "all_through": everyone, "passed": passed}  # fmt: skip
    return out


def plot_bottleneck(table: pd.DataFrame, path: Path) -> Path:
    fig, ax = _figure()
    fit = bottleneck_fit(table)
    for name, part in table.groupby("policy", sort=False):
        f = fit[name]
        ax.plot(part["width"], part["flow"], "o-",
                label=f"{name} ({f['slope']:.2f}/(m s), R$^2$ {f['r2']:.2f})")  # fmt: skip
    w = np.linspace(0.6, 2.6, 10)
    ax.plot(w, 1.9 * w, "k--", lw=1, label="1.9 w (specific flow of experiments)")
    ax.set_xlabel("bottleneck width [m]")
    ax.set_ylabel("flow [1/s] (PedPy N(t), 10-90 %)")
    ax.set_title("Bottleneck flow against width", fontsize=10)
    ax.legend(fontsize=8)
    return _save(fig, path)


# ------------------------------------------------------------------------------------- output
def _figure():
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    fig = Figure(figsize=(6.0, 4.5), layout="constrained")
    FigureCanvasAgg(fig)
    return fig, fig.add_subplot()


def _save(fig, path: Path) -> Path:
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110)
    return path


def _write(table: pd.DataFrame, path: Path) -> Path:
    path.parent.mkdir(parents=True, exist_ok=True)
    table.to_csv(path, index=False, float_format="%.4g")
    return path


# ---------------------------------------------------------------------------------------- CLI
@dataclass
class ValidateOptions:
    """Options of ``crowdexp validate``."""

    check: str = ""  # fd | rimea1 | juelich | bottleneck | all (positional)
    policy: list[str] = field(default_factory=lambda: [*BASELINES])  # baselines, run directories
    densities: list[float] = field(default_factory=lambda: [0.5, 1, 2, 3, 4])  # fd [1/m^2]
    widths: list[float] = field(default_factory=lambda: [0.8, 1.0, 1.2, 1.6, 2.0, 2.4])  # [m]
    n_agents: int = 100  # bottleneck: agents in the room
    speed_sd: float = 0.0  # fd, bottleneck: sd of the baselines' desired speeds [m/s]
    seed: int = 0  # layout seed
    out: str = "outputs/validation"  # CSV files and figures go here
    threads: int = 1  # torch threads

    RULES: ClassVar = {
        "densities": Float(gt=0, lt=MAX_DENSITY),
        "widths": Float(gt=0.4, lt=19.0),
        "n_agents": Int(ge=2),
        "speed_sd": Float(ge=0, lt=1),
        "seed": Int(ge=0, le=SEED_MAX),
        "threads": Int(ge=1, le=1024),
    }

    def validate(self) -> None:
        from crowdexp.command_options import check_list, check_rules
        from crowdexp.validation import check_writable_dir

        check_choice("validate: check", self.check, CHECKS)
        check_rules(self)
        allowed = f"{', '.join(BASELINES)}, or run directories, e.g. policy=[orca,RUN_DIR]"
        check_list("policy", self.policy, allowed)
        check_list("densities", self.densities, "densities, e.g. densities=[0.5,1,2]")
        check_list("widths", self.widths, "widths, e.g. widths=[0.8,1.2]")
        for spec in self.policy:
            check_policy(spec)
        check_writable_dir("out", self.out)


def validate_main(args: list[str]) -> int:
    """``crowdexp validate CHECK [policy=[...]] [densities=[...]] ...`` (module docstring)."""
    from crowdexp.command_options import parse_command

    opts = parse_command(ValidateOptions, args, "validate", ("check",))
    policies, seed, speed_sd, out = opts.policy, opts.seed, opts.speed_sd, Path(opts.out)
    torch.set_num_threads(opts.threads)
    chosen = ("fd", "rimea1", "juelich", "bottleneck") if opts.check == "all" else (opts.check,)

    def log(line: str) -> None:
        print(f"  {line}", flush=True)

    for name in chosen:
        if name == "fd":
            table = fundamental_diagram(policies, opts.densities, seed, log, speed_sd)
            print(f"wrote {_write(table, out / 'fd.csv')} and {plot_fd(table, out / 'fd.png')}")
            for p, e in fd_rmse(table).items():
                print(f"fd RMSE to Weidmann: {p}: {e:.3f} m/s")
        elif name in ("rimea1", "juelich"):
            table = (rimea1 if name == "rimea1" else juelich)(policies, seed, log)
            print(f"wrote {_write(table, out / f'{name}.csv')}")
            for p, part in table.groupby("policy", sort=False):
                times = ", ".join(f"{t:.2f} s" for t in part["travel_time_s"])
                verdict = "pass" if part["passed"].all() else "FAIL"
                print(f"{name}: {p}: {times}: {verdict}")
        else:
            table = bottleneck(policies, opts.widths, opts.n_agents, seed, log, speed_sd)
            plot = plot_bottleneck(table, out / "bottleneck.png")
            print(f"wrote {_write(table, out / 'bottleneck.csv')} and {plot}")
            for p, f in bottleneck_fit(table).items():
                verdict = "pass" if f["passed"] else "FAIL"
                print(f"bottleneck: {p}: flow = {f['slope']:.2f} w + {f['intercept']:.2f} "
                      f"(R^2 {f['r2']:.2f}): {verdict}")  # fmt: skip
    return 0
