"""``crowdexp validate``: pedestrian-science checks of trained policies and of the baselines.

    crowdexp validate fd policy=[orca,social_force,cfsm,RUN_DIR] [densities=[0.5,1,2,3,4]]
                                               # closed ring, seeds=3, 30 s + 50 s
    crowdexp validate rimea1 policy=...        # one walker, 2 m x 40 m: 26-34 s
    crowdexp validate juelich policy=...       # 10 m at 1 m/s in 10 s, also rotated by 45 deg
    crowdexp validate bottleneck policy=... [widths=[0.8,1.0,1.2,1.6,2.0,2.4]] [n_agents=100]
    crowdexp validate all policy=...           # the four in a row

(Lists may also be written ``policy=orca,social_force`` or, for one item, ``policy=orca``.)

A policy is a baseline, ``orca``, ``social_force``, ``cfsm`` (the collision-free speed model;
all three drive ``cart_vel``, walking at their ``desired_speed`` when free, the comfort speed
1.33 m/s by default; RiMEA 1 asks them for 1.33 m/s and the Juelich check for 1 m/s whatever
their desired speed; ``speed_sd=0.26`` gives the fundamental diagram's and the bottleneck's
agents desired speeds drawn from N(desired_speed, sd), clipped to [0.5, 1.9]) given by its name
(its defaults) or by its config (:mod:`crowdexp.baselines.evaluate`: ``crowdexp validate ...
policy.time_gap=0.8``), or a trained run directory (its dynamics, observation model and mean
action; it walks at whatever speed it learned), or a shipped policy by name or path
(:mod:`crowdexp.runs.policies`: ``policy=circle6_demo``). Each check writes a CSV (and a figure)
under ``out`` (default ``outputs/validation``) and prints one line per policy; ``n_jobs=`` runs
of fd and of the bottleneck at a time give the same tables as one at a time; an interrupted
fundamental diagram resumes from the ring runs it finished (``fd_partial.csv``). Measures come from
:mod:`crowdexp.analysis.pedestrian.measures` (PedPy).
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pandas as pd
import torch

from crowdexp.analysis.pedestrian.measures import (
    SPEED_FRAMES,
    bottleneck_flow,
    crossing_time,
    ring_measures,
    stationarity,
    weidmann_speed,
)
from crowdexp.errors import ConfigError
from crowdexp.fileio import write_csv
from crowdexp.sim.record import record_episode
from crowdexp.sim.validation_scenarios import (
    MAX_DENSITY,
    Bottleneck,
    Ring,
    polygon_segments,
    walker_corridor,
)
from crowdexp.sim.world import DT

CHECKS = ("fd", "rimea1", "juelich", "bottleneck", "all")
# fundamental diagram: the closed ring (inner radius, width [m]), a 60 degree sector of it as
# measurement area, warm-up and measurement [s]
FD_RING_INNER, FD_RING_WIDTH, FD_RING_SIDES, FD_SECTOR_DEG = 2.5, 3.0, 48, 60.0
FD_WARMUP, FD_MEASURE = 30.0, 50.0
# stationary: the mean speed of everyone in the first and second half of the measurement differ
# by at most max(FD_STATIONARY_ABS, FD_STATIONARY_REL * mean)
FD_STATIONARY_ABS, FD_STATIONARY_REL = 0.05, 0.10
# the pass rule, fixed before any result: RMSE to Weidmann <= FD_PASS_RMSE over the set
# densities in FD_RULE_RANGE, mean of the seeds, every run stationary, full-length runs
FD_PASS_RMSE, FD_RULE_RANGE = 0.20, (0.5, 4.0)
FD_RULE = (
    f"pass if the RMSE of the mean speed along the ring to Weidmann's speed at the measured "
    f"(classic) density, over the set densities {FD_RULE_RANGE[0]:g}-{FD_RULE_RANGE[1]:g} /m^2, "
    f"is at most {FD_PASS_RMSE:.2f} m/s (mean of the seeds) and every run is stationary "
    f"(mean speeds of the two halves of the measurement within max({FD_STATIONARY_ABS:g} m/s, "
    f"{FD_STATIONARY_REL:.0%})); warm-up >= {FD_WARMUP:g} s, measurement >= {FD_MEASURE:g} s"
)
# RiMEA test 1 prescribes the walker's speed (1.33 m/s, whatever the comfort speed)
RIMEA1 = {"length": 40.0, "width": 2.0, "speed": 1.33, "range": (26.0, 34.0)}
JUELICH = {"length": 10.0, "width": 2.0, "speed": 1.0, "expect": 10.0, "tol": 0.5}
BOTTLENECK_STEPS = 900  # 75 s: time for the room to empty


# ----------------------------------------------------------------------------------- policies
# a policy spec: a baseline's config, a baseline's name (its defaults), or a run directory
def baseline_config(spec):
    """The baseline config ``spec`` stands for, or None for a trained run's directory."""
    from crowdexp.baselines.evaluate import policy_config, policy_names

    if not isinstance(spec, str):
        return spec
    return policy_config(spec) if spec in policy_names() else None


def policy_label(spec) -> str:
    cfg = baseline_config(spec)
    return cfg.kind if cfg is not None else f"ppo:{Path(spec).name}"


def check_policy(spec):
    """``spec`` itself if it is a baseline, else the directory of the trained run or shipped
    policy (by name or path, :func:`crowdexp.runs.policies.resolve`) it names, as a string;
    ConfigError otherwise (a damaged shipped policy: the line naming its file)."""
    from crowdexp.baselines.evaluate import policy_names

    if baseline_config(spec) is not None:
        return spec
    from crowdexp.runs.policies import check_shipped, is_shipped, resolve, shipped_help
    from crowdexp.runs.rundir import load_run_config

    path = resolve(spec)
    if is_shipped(path):
        check_shipped(path)
        return str(path)
    try:
        load_run_config(path)
    except ConfigError:
        raise ConfigError(
            f"policy={spec!r} is neither a baseline nor a run directory; allowed values: "
            f"{', '.join(policy_names())}, a run directory (config.yaml, checkpoint.pt), or a "
            f"shipped policy ({shipped_help()})"
        ) from None
    return str(path)


def make_driver(spec, scenario, max_steps: int, seed: int, speed: float | None = None,
                speed_sd: float = 0.0):  # fmt: skip
    """``(env, policy)``: a B = 1 environment of ``scenario`` and a baseline or a trained run's
    mean action driving it. Baselines walk at ``speed`` when free (default: their desired
    speed), or per agent at N(speed, speed_sd) clipped to [0.5, 1.9] m/s."""
    from crowdexp.baselines.evaluate import baseline_policy
    from crowdexp.sim.env import CrowdEnv

    cfg = baseline_config(spec)
    if cfg is not None:
        env = CrowdEnv(scenario, "cart_vel", 1, max_steps=max_steps, seed=seed)
        speed = cfg.desired_speed if speed is None else speed
        if speed_sd > 0:  # [1, N, 1] desired speeds, seeded
            g = torch.Generator().manual_seed(seed + 7919)
            draw = speed + speed_sd * torch.randn(1, scenario.n_agents, 1, generator=g)
            speed = draw.clamp(0.5, 1.9)
        return env, baseline_policy(cfg, env, speed)
    from crowdexp.runs.rundir import load_run_config
    from crowdexp.runs.train import load_model, model_policy

    cfg = load_run_config(Path(spec))
    env = CrowdEnv(
        scenario, cfg.dynamics.kind, 1, reward=cfg.reward, perception=cfg.perception,
        frame=cfg.frame.kind, max_steps=max_steps, seed=seed,
    )  # fmt: skip
    return env, model_policy(load_model(Path(spec), cfg, env), "mean")


def run_episode(spec, scenario, max_steps: int, seed: int, speed: float | None = None,
                speed_sd: float = 0.0) -> dict:  # fmt: skip
    """One episode of ``scenario`` (B = 1) driven by ``spec`` (:func:`make_driver`); returns the
    recorded episode (:func:`crowdexp.sim.record.record_episode`)."""
    env, policy = make_driver(spec, scenario, max_steps, seed, speed, speed_sd)
    return record_episode(env, policy, seed)


def ring_episode(spec, ring: Ring, steps: int, seed: int, speed_sd: float = 0.0) -> dict:
    """``steps`` decisions of the closed ring driven by ``spec`` (:func:`make_driver`), as
    :func:`ring_walk`."""
    env, policy = make_driver(spec, ring, steps, seed, speed_sd=speed_sd)
    return ring_walk(env, policy, ring, steps, seed, policy_label(spec))


@torch.no_grad()
def ring_walk(env, policy, ring: Ring, steps: int, seed: int, label: str = "policy") -> dict:
    """``steps`` decisions of the closed ring (``env``, B = 1, on ``ring``) driven by ``policy``
    (``obs -> action``), the goals moved ahead of every agent after each
    (:meth:`Ring.move_goals`; the goal part of the observation is recomputed). Returns pos
    ``[T+1, N, 2]``, done ``[T+1, N]`` (all False), contacts ``[T+1]``, the contacts per
    agent so far (counted per substep, as :meth:`CrowdEnv.metrics`), and ``reward``, a dict of
    ``[T+1]`` arrays: the environment's reward per agent so far (``total``) and each paid term
    of it, weighted and signed (``progress``, ``comfort``, ...). RuntimeError naming ``label``
    if an agent arrives or leaves the ring (the density would no longer be the set one)."""
    from crowdexp.sim.observations import proprioception

    obs = env.reset(seed)
    s = env.state
    paid = {name: w for name, w in env.reward.weights().items() if w != 0.0}
    earned = {"total": [0.0], **{name: [0.0] for name in paid}}  # per agent, so far

    def regoal(obs):
        ring.move_goals(s)
        obs["self"] = proprioception(env.observer.frame, s.pos, s.heading, s.vel, s.goal,
                                     env.world_half)  # fmt: skip
        return obs

    obs = regoal(obs)
    pos, contacts = [s.pos[0].clone()], [env.metrics()["contacts_per_agent"][0]]
    for _ in range(steps):
        obs, reward, done, info = env.step(policy(obs))
        obs = regoal(obs)
        pos.append(s.pos[0].clone())
        contacts.append(env.metrics()["contacts_per_agent"][0])
        earned["total"].append(earned["total"][-1] + float(reward[0].mean()))
        for name, w in paid.items():
            earned[name].append(earned[name][-1] + w * float(info["terms"][name][0].mean()))
    traj = torch.stack(pos)  # [T+1, N, 2]
    r = traj.norm(dim=-1)
    if bool(done.any()) or not bool(((r > ring.inner) & (r < ring.outer)).all()):
        raise RuntimeError(f"ring: {label} lost agents (arrived or left the ring)")
    return {"pos": traj.numpy(), "done": np.zeros(traj.shape[:2], dtype=bool),
            "contacts": torch.stack(contacts).numpy(),
            "reward": {name: np.array(v) for name, v in earned.items()}}  # fmt: skip


# ------------------------------------------------------------------------ fundamental diagram
def ring_geometry(ring: Ring) -> tuple[list, list, list]:
    """(measurement area, outer wall polygon, inner wall polygon), polygons as lists of (x, y):
    the area is the part of the annulus between the two wall polygons within FD_SECTOR_DEG / 2
    of the +x axis, as the convex quadrilaterals between facing sides of the walls (equal
    areas; PedPy wants convex measurement areas)."""
    outer = [tuple(p) for p in polygon_segments(ring.outer, ring.sides)[:, :2].tolist()]
    inner = [tuple(p) for p in polygon_segments(ring.inner, ring.sides)[:, :2].tolist()]
    k = round(FD_SECTOR_DEG / 2 / (360 / ring.sides))  # sides on each side of the +x axis
    pieces = []
    for i in range(-k, k):
        a, b = i % ring.sides, (i + 1) % ring.sides
        pieces.append([inner[a], outer[a], outer[b], inner[b]])
    return pieces, outer, inner


def fd_run(spec, rho: float, seed: int, speed_sd: float = 0.0, warmup: float = FD_WARMUP,
           measure: float = FD_MEASURE) -> dict:  # fmt: skip
    """One ring run: ``warmup`` s to forget the start, then ``measure`` s of measurement
    (:func:`ring_measures`) and the stationarity test of the mean speed of everyone
    (:func:`stationarity`), and the contacts per agent and second in the measurement window
    (``contacts_per_agent_s``; counted per substep, so an agent touching one body throughout
    registers 120 per second), and the reward the crowd earns there, per agent and second
    (``reward_per_agent_s``; the environment's reward: the SPEC's 5-term reward for a baseline,
    a trained run's own) and each paid term of it (``reward_<term>_per_agent_s``, weighted and
    signed, summing to it). Returns the row of the table (one torch thread)."""
    torch.set_num_threads(1)
    ring = Ring(rho, FD_RING_INNER, FD_RING_WIDTH, FD_RING_SIDES)
    pieces, outer, inner = ring_geometry(ring)
    steps = math.ceil((warmup + measure) / DT) + SPEED_FRAMES  # centred speeds to the end
    traj = ring_episode(spec, ring, steps, seed, speed_sd)
    m = ring_measures(traj, pieces, outer, inner, (warmup, warmup + measure))
    st = stationarity(m.pop("speed_series"), FD_STATIONARY_ABS, FD_STATIONARY_REL)
    first, last = round(warmup / DT), round((warmup + measure) / DT)  # decisions
    touches = traj["contacts"][last] - traj["contacts"][first]  # per agent, in the window
    window = {name: float(v[last] - v[first]) / measure for name, v in traj["reward"].items()}
    earned = {"reward_per_agent_s": window.pop("total"),
              **{f"reward_{name}_per_agent_s": v for name, v in window.items()}}  # fmt: skip
    return {
        "policy": policy_label(spec), "seed": seed, "set_density": rho, "n_agents": ring.n_agents,
        **m, "weidmann_speed": float(weidmann_speed(m["density"])),
        "weidmann_voronoi": float(weidmann_speed(m["voronoi_density"])),
        "speed_first_half": st["first_half"], "speed_second_half": st["second_half"],
        "stationary_allowed": st["allowed"], "stationary": st["stationary"],
        "contacts_per_agent_s": float(touches) / measure, **earned,
    }  # fmt: skip


def fd_task_key(spec, speed_sd: float, warmup: float, measure: float) -> str:
    """A short hash of everything a ring run's row depends on but its (density, seed): the
    policy (a baseline's whole config, or the contents of a trained policy's weights and config
    files) and the run's settings. The rows of an interrupted :func:`fundamental_diagram` are
    kept only under the same key."""
    import hashlib

    h = hashlib.sha1(repr((speed_sd, warmup, measure)).encode())
    cfg = baseline_config(spec)
    if cfg is not None:
        h.update(repr(cfg).encode())
    else:
        for f in sorted(Path(spec).iterdir()):
            if f.is_file() and f.suffix in (".pt", ".yaml", ".json"):
                h.update(f.name.encode() + f.read_bytes())
    return h.hexdigest()[:16]


def read_partial(partial: Path) -> pd.DataFrame | None:
    """The rows an interrupted :func:`fundamental_diagram` wrote to ``partial``, exactly as they
    were measured (written unrounded, read back round-trip), or None if there is no readable
    file."""
    # pandas >= 3 reads floats back exactly by default (and deprecates the argument)
    exact = {} if int(pd.__version__.split(".")[0]) >= 3 else {"float_precision": "round_trip"}
    try:
        table = pd.read_csv(partial, **exact)
    except (OSError, ValueError):
        return None
    return table if {"task_key", "set_density", "seed"} <= set(table.columns) else None


def in_order(run, tasks: list[tuple], n_jobs: int = 1):
    """``run(*task)`` for each task, yielded in the order of ``tasks`` as each finishes: in this
    process, or ``n_jobs`` at a time in joblib worker processes (-1: one per core). Every task is
    seeded, so the results do not depend on ``n_jobs``."""
    if n_jobs == 1:
        return (run(*task) for task in tasks)
    from joblib import Parallel, delayed

    return Parallel(n_jobs=n_jobs, return_as="generator")(delayed(run)(*t) for t in tasks)


def fundamental_diagram(policies: list, densities: list[float], seeds: list[int],
                        progress=None, speed_sd: float = 0.0, warmup: float = FD_WARMUP,
                        measure: float = FD_MEASURE, n_jobs: int = 1,
                        partial: Path | None = None) -> pd.DataFrame:  # fmt: skip
    """Speed against density in the closed ring, one :func:`fd_run` per policy, density and seed
    (``n_jobs`` of them at a time, in joblib worker processes when more than one), in that
    order. With ``partial``, a CSV file, the rows so far are written there after each run,
    unrounded, and a rerun keeps those of its runs that a killed one finished (same policy,
    settings, density and seed, :func:`fd_task_key`): the table is the same as an uninterrupted
    run's."""
    tasks = [(spec, rho, seed) for spec in policies for rho in densities for seed in seeds]
    keys = [(fd_task_key(spec, speed_sd, warmup, measure), float(rho), int(seed))
            for spec, rho, seed in tasks]  # fmt: skip
    done: dict[tuple, dict] = {}
    earlier = read_partial(partial) if partial is not None else None
    if earlier is not None:
        for row in earlier.to_dict("records"):
            key = (row["task_key"], float(row["set_density"]), int(row["seed"]))
            if key in keys:
                done[key] = row
        if done and progress:
            progress(f"fd: {len(done)} of {len(tasks)} ring runs kept from {partial} (a run "
                     "that was stopped)")  # fmt: skip
    todo = [(task, key) for task, key in zip(tasks, keys, strict=True) if key not in done]
    runs = in_order(fd_run, [(*task, speed_sd, warmup, measure) for task, _ in todo], n_jobs)
    for (_, key), r in zip(todo, runs, strict=True):
        done[key] = {**r, "task_key": key[0]}
        if partial is not None:
            write_csv(partial, pd.DataFrame([done[k] for k in keys if k in done]), index=False)
        if progress:
            flag = ""
            if not r["stationary"]:
                flag = (f"  NON-STATIONARY: {r['speed_first_half']:.2f} -> "
                        f"{r['speed_second_half']:.2f} m/s (allowed "
                        f"{r['stationary_allowed']:.2f})")  # fmt: skip
            ref = r["weidmann_speed"]
            progress(f"fd {r['policy']} rho={r['set_density']:g} seed={r['seed']}: density "
                     f"{r['density']:.2f} (Voronoi {r['voronoi_density']:.2f}) /m^2, speed "
                     f"{r['speed']:.2f} m/s (Weidmann {ref:.2f}){flag}")  # fmt: skip
    return pd.DataFrame([done[k] for k in keys]).drop(columns="task_key")


def fd_rmse(table: pd.DataFrame, speed: str = "speed", reference: str = "weidmann_speed"):
    """RMSE [m/s] of the measured speeds to Weidmann's at the measured densities, per policy
    (all rows of a policy together)."""
    err = (table[speed] - table[reference]) ** 2
    return {p: float(np.sqrt(e.mean())) for p, e in err.groupby(table["policy"], sort=False)}


def fd_summary(table: pd.DataFrame, full_length: bool = True) -> pd.DataFrame:
    """Per policy: the RMSE to Weidmann of each seed over the set densities in FD_RULE_RANGE
    (classic density and mean speed; and Voronoi), its mean and sd over the seeds, whether
    every run was stationary, the mean contacts and reward per agent and second over its runs
    (NaN for a table of before they were measured), and the verdict of the pass rule
    (FD_RULE): ``pass``, ``FAIL``, or ``no verdict`` when the runs were shorter than the rule
    asks (``full_length`` False)."""
    lo, hi = FD_RULE_RANGE
    part = table[(table["set_density"] >= lo) & (table["set_density"] <= hi)]
    rows = []
    for name, pol in part.groupby("policy", sort=False):
        per_seed = [fd_rmse(g)[name] for _, g in pol.groupby("seed")]
        vor = [
            fd_rmse(g, "voronoi_speed", "weidmann_voronoi")[name] for _, g in pol.groupby("seed")
        ]
        mean = float(np.mean(per_seed))
        stationary = bool(pol["stationary"].all())
        verdict = "pass" if mean <= FD_PASS_RMSE and stationary else "FAIL"
        rows.append({
            "policy": name, "seeds": len(per_seed), "rmse_mean": mean,
            "rmse_sd": float(np.std(per_seed, ddof=1)) if len(per_seed) > 1 else 0.0,
            "rmse_min": float(np.min(per_seed)), "rmse_max": float(np.max(per_seed)),
            "voronoi_rmse_mean": float(np.mean(vor)),
            "voronoi_rmse_sd": float(np.std(vor, ddof=1)) if len(vor) > 1 else 0.0,
            "all_stationary": stationary, "verdict": verdict if full_length else "no verdict",
            **{col: float(pol[col].mean()) if col in pol else float("nan")
               for col in ("contacts_per_agent_s", "reward_per_agent_s")},
        })  # fmt: skip
    return pd.DataFrame(rows)


def plot_fd(table: pd.DataFrame, path: Path) -> Path:
    """Speed against density (classic and Voronoi) beside Weidmann's curve, and, for a table
    with ``reward_per_agent_s``, a third panel: the reward each crowd earns in the ring against
    the set density."""
    from crowdexp.viz import plot

    earned = "reward_per_agent_s" in table
    fig = plot.figure((15.0 if earned else 10.0, 4.5))
    axes = fig.subplots(1, 3 if earned else 2)
    axes[1].sharey(axes[0])  # speeds on one scale, labelled on the left
    axes[1].tick_params(labelleft=False)
    rho = np.linspace(0.2, MAX_DENSITY, 200)
    summary = fd_summary(table).set_index("policy")
    kinds = [
        ("density", "speed", "rmse", "classic density, mean speed"),
        ("voronoi_density", "voronoi_speed", "voronoi_rmse", "Voronoi density and speed"),
    ]
    for ax, (dcol, vcol, rcol, title) in zip(axes[:2], kinds, strict=True):
        ax.plot(rho, weidmann_speed(rho), color="black", lw=2, label="Weidmann (1993)")
        for name, part in table.groupby("policy", sort=False):
            g = part.groupby("set_density")
            s = summary.loc[name]
            label = f"{name}: RMSE {s[rcol + '_mean']:.2f} +- {s[rcol + '_sd']:.2f}"
            ax.errorbar(g[dcol].mean(), g[vcol].mean(), xerr=g[dcol].std(), yerr=g[vcol].std(),
                        fmt="o-", capsize=3, ms=4, label=label)  # fmt: skip
        kind = "classic" if dcol == "density" else "Voronoi"
        ax.set_xlabel(f"density [1/m$^2$] (PedPy {kind})")
        ax.set_xlim(0, MAX_DENSITY)
        low = float(table[["speed", "voronoi_speed"]].min().min())
        ax.set_ylim(min(0.0, low - 0.1), 2.1)  # a policy walking backwards has speeds < 0
        ax.axhline(0, color="grey", lw=0.5)
        ax.set_title(f"closed ring, 3 m wide: {title}", fontsize=10)
        ax.legend(fontsize=7)
    axes[0].set_ylabel("mean speed along the ring [m/s] (mean, sd over seeds)")
    if earned:
        ax = axes[2]
        for name, part in table.groupby("policy", sort=False):
            g = part.groupby("set_density")["reward_per_agent_s"]
            ax.errorbar(g.mean().index, g.mean(), yerr=g.std(), fmt="o-", capsize=3, ms=4,
                        label=name)  # fmt: skip
        ax.axhline(0, color="grey", lw=0.5)
        ax.set_xlabel("set density [1/m$^2$]")
        ax.set_xlim(0, MAX_DENSITY)
        ax.set_ylabel("reward per agent and second (mean, sd over seeds)")
        ax.set_title("the reward each crowd earns in the ring", fontsize=10)
        ax.legend(fontsize=7)
    return _save(fig, path)


# ------------------------------------------------------------------ single-walker travel times
def travel_time(spec, length: float, width: float, speed: float, angle: float,
                seed: int = 0) -> float:  # fmt: skip
    """Seconds one walker takes for ``length`` m of a corridor rotated by ``angle`` degrees."""
    sc, start, axis = walker_corridor(length, width, angle)
    steps = math.ceil(3 * length / speed / DT)  # time for a walker 3x too slow
    traj = run_episode(spec, sc, steps, seed, speed)
    return crossing_time(traj, start.numpy(), axis.numpy(), length)


def rimea1(policies: list, seed: int = 0, progress=None) -> pd.DataFrame:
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


def juelich(policies: list, seed: int = 0, progress=None) -> pd.DataFrame:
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
def bottleneck_run(spec, width: float, n_agents: int, seed: int, speed_sd: float = 0.0) -> dict:
    """One policy's flow through a bottleneck ``width`` m wide, ``n_agents`` starting in the
    room: one row of :func:`bottleneck`."""
    sc = Bottleneck(n_agents, width)
    traj = run_episode(spec, sc, BOTTLENECK_STEPS, seed, speed_sd=speed_sd)
    flow = bottleneck_flow(traj, [(sc.depth, -width / 2), (sc.depth, width / 2)])
    return {"policy": policy_label(spec), "width": width, "n_agents": n_agents, **flow,
            "specific_flow": flow["flow"] / width}  # fmt: skip


def bottleneck(policies: list, widths: list[float], n_agents: int = 100, seed: int = 0,
               progress=None, speed_sd: float = 0.0, n_jobs: int = 1) -> pd.DataFrame:  # fmt: skip
    """Flow through a bottleneck against its width (PedPy N(t) at the bottleneck's exit), one
    :func:`bottleneck_run` per policy and width (``n_jobs`` of them at a time), in that order."""
    tasks = [(spec, w, n_agents, seed, speed_sd) for spec in policies for w in widths]
    rows = []
    for row in in_order(bottleneck_run, tasks, n_jobs):
        rows.append(row)
        if progress:
            progress(f"bottleneck {row['policy']} w={row['width']}: flow {row['flow']:.2f}/s, "
                     f"{row['crossed']}/{n_agents} through")  # fmt: skip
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
    from crowdexp.viz import plot

    fig = plot.figure((6.0, 4.5))
    return fig, fig.add_subplot()


def _save(fig, path: Path) -> Path:
    from crowdexp.viz import plot

    return plot.save_file(fig, path, dpi=110)


def write_table(table: pd.DataFrame, path: Path) -> Path:
    write_csv(path, table, index=False, float_format="%.4g")
    return path


# the figures drawn from a check's table: table -> (figure, drawing function)
FIGURES = {"fd.csv": ("fd.png", plot_fd), "bottleneck.csv": ("bottleneck.png", plot_bottleneck)}


def figure_from_table(table: Path, out: Path | None = None) -> Path:
    """The figure of one check's CSV table (:data:`FIGURES`), drawn from the table as written
    (rounded as :func:`write_table` rounds it), into ``out`` (default: beside the table). ``crowdexp
    validate`` draws its figures this way, so redrawing them from committed tables gives the
    same bytes."""
    name, draw = FIGURES[table.name]
    return draw(pd.read_csv(table), (table.parent if out is None else out) / name)


def figures_from_tables(results: Path, out: Path | None = None) -> list[Path]:
    """``fd.png`` and ``bottleneck.png`` from the ``fd.csv`` and ``bottleneck.csv`` in
    ``results`` (those that are there; ConfigError if neither is), no simulation run."""
    tables = [results / name for name in FIGURES if (results / name).is_file()]
    if not tables:
        raise ConfigError(f"results={results}: no {' or '.join(FIGURES)} there; allowed: a "
                          "folder that crowdexp validate out=... wrote")  # fmt: skip
    return [figure_from_table(t, out) for t in tables]
