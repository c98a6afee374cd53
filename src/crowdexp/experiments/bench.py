"""What ``crowdexp bench`` measures (:mod:`crowdexp.commands.bench`): simulator and training
throughput, written to ``outputs/bench/`` (``make bench`` passes ``out=results/bench``).

Simulator: agent-decisions per second (one decision = 10 physics substeps) with random actions,
per scenario, batch size B and perception model (``physics`` = physics and rewards only, no
observation); scenarios are presets or ``conf/scenario`` names (``scenarios=crowd1000
batches=1``). Each cell: warm-up, then the median of several timed blocks, both per second of
wall time and per second of this process's CPU time (``time.process_time``): on a shared
machine the CPU rate is the one to compare (it ignores time the process spent waiting for a
core), with ``threads=1``. ``quick=true`` runs a small table (B in 1, 64; fewer blocks).

Training (``what=ppo``): :func:`crowdexp.experiments.throughput.bench_ppo`.
"""

from __future__ import annotations

import csv
import statistics
import time
from pathlib import Path

import torch

from crowdexp.fileio import atomic_open
from crowdexp.sim.env import CrowdEnv
from crowdexp.sim.scenarios import make_scenario

RAYS_MAX_AGENTS = 2000  # ray perception has no cell lists yet: [B, N, N] disc tests
PHYSICS = "physics"  # the "perception" of physics and rewards only (no observation)
SCENARIOS = ("circle12", "crossway50", "corridor50")
PERCEPTIONS = (PHYSICS, "agents", "rays", "hybrid")


def sim_need(batch: int, scenario, perception: str) -> float:
    """:func:`crowdexp.memory.sim_bytes` of one bench cell (the perception's defaults)."""
    from crowdexp.memory import sim_bytes
    from crowdexp.registry import option

    seen = option("perception", perception).default() if perception != PHYSICS else None
    return sim_bytes(batch, scenario.n_agents, getattr(scenario, "n_pillars", 0) or 0,
                     k=getattr(seen, "k_neighbours", 0), rays=getattr(seen, "n_rays", 0),
                     ray_agents=perception == "rays")  # fmt: skip


def sim_throughput(scenario: str, batch: int, perception: str, dynamics: str, device: str,
                   blocks: int, steps: int) -> tuple[float, float]:  # fmt: skip
    """Median agent-decisions per wall second and per CPU second of ``env.step`` with random
    actions."""
    seen = "agents" if perception == PHYSICS else perception
    env = CrowdEnv(make_scenario(scenario), dynamics, batch, perception=seen, device=device)
    if perception == PHYSICS:
        env.observer.observe = lambda s: {}  # physics and rewards only
    env.reset(0)
    g = torch.Generator(device=device).manual_seed(0)
    shape = (batch, env.num_agents, 2)
    for _ in range(3):  # warm-up
        env.step(torch.randn(shape, generator=g, device=device))
    wall, cpu = [], []
    for _ in range(blocks):
        actions = [torch.randn(shape, generator=g, device=device) for _ in range(steps)]
        if env.state.t + steps > env.max_steps:
            env.reset(0)
        _sync(device)
        t0, c0 = time.perf_counter(), time.process_time()
        for a in actions:
            env.step(a)
        _sync(device)
        t1, c1 = time.perf_counter(), time.process_time()
        wall.append(batch * env.num_agents * steps / (t1 - t0))
        cpu.append(batch * env.num_agents * steps / max(c1 - c0, 1e-9))
    return statistics.median(wall), statistics.median(cpu)


def _sync(device: str) -> None:
    if device.startswith("cuda"):
        torch.cuda.synchronize()


def bench_sim(scenarios: list[str], perceptions: list[str], batches: list[int], dynamics: str,
              device: str, blocks: int, steps: int) -> list[dict]:  # fmt: skip
    """The simulator table: one row per (scenario, perception, batch size B) of
    :func:`sim_throughput` (rays and hybrid skipped above :data:`RAYS_MAX_AGENTS` agents)."""
    rows = []
    for scenario in scenarios:
        n_agents = make_scenario(scenario).n_agents
        for perception in perceptions:
            if perception in ("rays", "hybrid") and n_agents > RAYS_MAX_AGENTS:
                why = f"rays test all [B, N, N] discs; not run above {RAYS_MAX_AGENTS:,} agents"
                print(f"{scenario:11s} {perception:8s} skipped: {why}")
                continue
            for b in batches:
                rate, cpu_rate = sim_throughput(
                    scenario, b, perception, dynamics, device, blocks, steps
                )
                row = {"scenario": scenario, "perception": perception, "B": b,
                       "agent_decisions_per_s": round(rate),
                       "agent_decisions_per_cpu_s": round(cpu_rate)}  # fmt: skip
                print(f"{scenario:11s} {perception:8s} B={b:<4d} {rate:>12,.0f} agent-decisions/s"
                      f"  {cpu_rate:>12,.0f} per CPU s", flush=True)  # fmt: skip
                rows.append(row)
    return rows


BASELINE_CASES = (("circle12", 64), ("crossway50", 64), ("crowd1000", 1))  # (scenario, B)


def bench_baselines(device: str, blocks: int, steps: int) -> list[dict]:
    """ORCA, social force and the collision-free speed model driving the simulator (cart_vel):
    agent-decisions per second of wall time and per CPU second (this process), with the
    simulator step and for the policy alone, at B=64 (circle12, crossway50) and B=1
    (crowd1000); the median of ``blocks`` timed blocks of ``steps`` decisions each."""
    from crowdexp.baselines.evaluate import baseline_policy, policy_config, policy_names

    rows = []
    for scenario, batch in BASELINE_CASES:
        for name in policy_names():
            env = CrowdEnv(make_scenario(scenario), "cart_vel", batch, device=device)
            policy = baseline_policy(policy_config(name), env)
            obs = env.reset(0)
            for _ in range(3):  # warm-up
                obs = env.step(policy(obs))[0]
            rates, policy_rates, cpu_rates, cpu_policy_rates = [], [], [], []
            for _ in range(blocks):
                t_policy, c_policy = 0.0, 0.0
                t0, c0 = time.perf_counter(), time.process_time()
                for _ in range(steps):
                    tp, cp = time.perf_counter(), time.process_time()
                    action = policy(obs)
                    t_policy += time.perf_counter() - tp
                    c_policy += time.process_time() - cp
                    obs = env.step(action)[0]
                n = batch * env.num_agents * steps
                rates.append(n / (time.perf_counter() - t0))
                cpu_rates.append(n / max(time.process_time() - c0, 1e-9))
                policy_rates.append(n / t_policy)
                cpu_policy_rates.append(n / max(c_policy, 1e-9))
            med = [round(statistics.median(r)) for r in
                   (rates, policy_rates, cpu_rates, cpu_policy_rates)]  # fmt: skip
            row = {"scenario": scenario, "policy": name, "B": batch,
                   "agent_decisions_per_s": med[0], "policy_only_agent_decisions_per_s": med[1],
                   "agent_decisions_per_cpu_s": med[2],
                   "policy_only_agent_decisions_per_cpu_s": med[3]}  # fmt: skip
            print(f"{scenario:11s} {name:13s} B={batch:<3d} {med[0]:>10,} agent-decisions/s "
                  f"(policy alone {med[1]:,}); per CPU s {med[2]:,} (policy alone "
                  f"{med[3]:,})")  # fmt: skip
            rows.append(row)
    return rows


def write(rows: list[dict], path: Path) -> None:
    """``rows`` (one dict per row, the first one's keys as columns) as the CSV file ``path``."""
    with atomic_open(path, "w", newline="") as f:
        w = csv.DictWriter(f, list(rows[0]))
        w.writeheader()
        w.writerows(rows)
    print(f"wrote {path}")
