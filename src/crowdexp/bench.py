"""``crowdexp bench``: simulator and training throughput, written to ``outputs/bench/``
(``make bench`` passes ``out=results/bench``).

Simulator: agent-decisions per second (one decision = 10 physics substeps) with random actions,
per scenario, batch size B and perception model (``physics`` = physics and rewards only, no
observation); scenarios are presets or ``conf/scenario`` names (``scenarios=crowd1000
batches=1``). Each cell: warm-up, then the median of several timed blocks, both per second of
wall time and per second of this process's CPU time (``time.process_time``): on a shared
machine the CPU rate is the one to compare (it ignores time the process spent waiting for a
core), with ``threads=1``. ``quick=true`` runs a small table (B in 1, 64; fewer blocks).

Training (``what=ppo``): see :mod:`crowdexp.rl.throughput`.
"""

from __future__ import annotations

import csv
import platform
import re
import statistics
import time
from pathlib import Path

import torch

from crowdexp.errors import ConfigError
from crowdexp.sim.env import CrowdEnv
from crowdexp.sim.observations import ObservationConfig
from crowdexp.sim.scenarios import make_scenario

DEFAULTS = {
    "what": "sim",  # sim | ppo | baselines | all
    "scenarios": "circle12,crossway50,corridor50",
    "batches": "1,16,64,256",
    "perceptions": "physics,agents,rays,hybrid",
    "dynamics": "polar_vel",
    "threads": "1",
    "device": "cpu",
    "blocks": "5",
    "steps": "10",
    "iterations": "3",
    "out": "outputs/bench",
    "quick": "false",
}
QUICK = {"batches": "1,64", "blocks": "3", "steps": "5"}
RAYS_MAX_AGENTS = 2000  # ray perception has no cell lists yet: [B, N, N] disc tests


def parse(args: list[str]) -> dict[str, str]:
    given = {}
    for a in args:
        key, sep, value = a.partition("=")
        if not sep or key not in DEFAULTS:
            raise ConfigError(f"bench: unknown option {a!r}; allowed keys: {', '.join(DEFAULTS)}")
        given[key] = value
    if given.get("quick", "false") not in ("true", "false"):
        raise ConfigError(f"bench: quick={given['quick']!r}; allowed values: true, false")
    quick = QUICK if given.get("quick") == "true" else {}
    opts = {**DEFAULTS, **quick, **given}
    check_options(opts)
    return opts


PERCEPTIONS = ("physics", "agents", "rays", "hybrid")
WHATS = ("sim", "ppo", "baselines", "all")


def check_options(opts: dict[str, str]) -> None:
    """Every option's type, range and choices, and the memory of the largest cell (ConfigError)."""
    from crowdexp.errors import check_choice
    from crowdexp.sim.dynamics import DYNAMICS
    from crowdexp.sim.scenarios import preset_names
    from crowdexp.validation import check_writable_dir, memory_limit, parse_int, sim_bytes

    check_choice("bench: what", opts["what"], WHATS)
    check_choice("bench: dynamics", opts["dynamics"], DYNAMICS)
    if not re.fullmatch(r"cpu|cuda(:\d+)?", opts["device"]):
        raise ConfigError(f"bench: device={opts['device']!r}; allowed values: cpu, cuda, cuda:K")
    if opts["device"] != "cpu" and not torch.cuda.is_available():
        raise ConfigError(
            f"bench: device={opts['device']!r} but no CUDA device is available; allowed: cpu"
        )
    parse_int("threads", opts["threads"], ge=1, le=1024)
    parse_int("blocks", opts["blocks"], ge=1, le=10_000)
    parse_int("steps", opts["steps"], ge=1, le=200)
    parse_int("iterations", opts["iterations"], ge=1, le=10_000)
    for s in _items("scenarios", opts["scenarios"]):
        check_choice("bench: scenarios item", s, preset_names())
    for p in _items("perceptions", opts["perceptions"]):
        check_choice("bench: perceptions item", p, PERCEPTIONS)
    batches = [parse_int("batches item", b, ge=1) for b in _items("batches", opts["batches"])]
    need = max(sim_bytes(max(batches), make_scenario(s).n_agents, k=10, rays=84)
               for s in _items("scenarios", opts["scenarios"]))  # fmt: skip
    if need > memory_limit(opts["device"]):
        raise ConfigError(
            f"bench: batches={opts['batches']} needs about {need / 1e9:.1f} GB; allowed: at most "
            f"{memory_limit(opts['device']) / 1e9:.1f} GB (90 % of {opts['device']} memory)"
        )
    check_writable_dir("out", opts["out"])


def _items(key: str, text: str) -> list[str]:
    items = [x.strip() for x in text.split(",")]
    if not text.strip() or any(not x for x in items):
        raise ConfigError(f"bench: {key}={text!r}; allowed: a comma-separated list, e.g. 1,64")
    return items


def sim_throughput(scenario: str, batch: int, perception: str, dynamics: str, device: str,
                   blocks: int, steps: int) -> tuple[float, float]:  # fmt: skip
    """Median agent-decisions per wall second and per CPU second of ``env.step`` with random
    actions."""
    obs_cfg = ObservationConfig(perception="agents" if perception == "physics" else perception)
    env = CrowdEnv(make_scenario(scenario), dynamics, batch, observation=obs_cfg, device=device)
    if perception == "physics":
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


def bench_sim(opts: dict[str, str]) -> list[dict]:
    rows = []
    for scenario in opts["scenarios"].split(","):
        n_agents = make_scenario(scenario).n_agents
        for perception in opts["perceptions"].split(","):
            if perception in ("rays", "hybrid") and n_agents > RAYS_MAX_AGENTS:
                why = f"rays test all [B, N, N] discs; not run above {RAYS_MAX_AGENTS:,} agents"
                print(f"{scenario:11s} {perception:8s} skipped: {why}")
                continue
            for b in (int(x) for x in opts["batches"].split(",")):
                rate, cpu_rate = sim_throughput(
                    scenario, b, perception, opts["dynamics"], opts["device"],
                    int(opts["blocks"]), int(opts["steps"]),
                )  # fmt: skip
                row = {"scenario": scenario, "perception": perception, "B": b,
                       "agent_decisions_per_s": round(rate),
                       "agent_decisions_per_cpu_s": round(cpu_rate)}  # fmt: skip
                print(f"{scenario:11s} {perception:8s} B={b:<4d} {rate:>12,.0f} agent-decisions/s"
                      f"  {cpu_rate:>12,.0f} per CPU s", flush=True)  # fmt: skip
                rows.append(row)
    return rows


def bench_ppo(opts: dict[str, str]) -> list[dict]:
    """circle12, reference PPO: the update's ms per minibatch and GFLOP/s, rollout s/iteration."""
    from crowdexp.rl.throughput import bench_ppo as run

    return run(opts["device"], int(opts["iterations"]))


def bench_baselines(opts: dict[str, str]) -> list[dict]:
    """ORCA and social force driving the simulator (cart_vel): agent-decisions/s at B=64."""
    from crowdexp.baselines.evaluate import baseline_policy

    rows = []
    batch = 64
    for scenario in ("circle12", "crossway50"):
        for name in ("orca", "social_force"):
            env = CrowdEnv(make_scenario(scenario), "cart_vel", batch, device=opts["device"])
            policy = baseline_policy(name, env)
            obs = env.reset(0)
            for _ in range(3):  # warm-up
                obs = env.step(policy(obs))[0]
            rates, policy_rates = [], []
            for _ in range(int(opts["blocks"])):
                t_policy, t0 = 0.0, time.perf_counter()
                for _ in range(int(opts["steps"])):
                    tp = time.perf_counter()
                    action = policy(obs)
                    t_policy += time.perf_counter() - tp
                    obs = env.step(action)[0]
                n = batch * env.num_agents * int(opts["steps"])
                rates.append(n / (time.perf_counter() - t0))
                policy_rates.append(n / t_policy)
            rate, alone = round(statistics.median(rates)), round(statistics.median(policy_rates))
            row = {"scenario": scenario, "policy": name, "B": batch, "agent_decisions_per_s": rate,
                   "policy_only_agent_decisions_per_s": alone}  # fmt: skip
            print(f"{scenario:11s} {name:13s} B={batch} {rate:>10,} agent-decisions/s "
                  f"(policy alone {alone:,})")  # fmt: skip
            rows.append(row)
    return rows


def write(rows: list[dict], path: Path) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    with path.open("w", newline="") as f:
        w = csv.DictWriter(f, list(rows[0]))
        w.writeheader()
        w.writerows(rows)
    print(f"wrote {path}")


def bench_main(args: list[str]) -> int:
    opts = parse(args)
    torch.set_num_threads(int(opts["threads"]))
    out = Path(opts["out"])
    print(f"# {platform.processor() or platform.machine()}, torch {torch.__version__}, "
          f"{opts['threads']} thread(s), device {opts['device']}")  # fmt: skip
    if opts["what"] in ("sim", "all"):
        write(bench_sim(opts), out / f"sim_{opts['device'].split(':')[0]}.csv")
    if opts["what"] in ("ppo", "all"):
        write(bench_ppo(opts), out / f"ppo_{opts['device'].split(':')[0]}.csv")
    if opts["what"] in ("baselines", "all"):
        write(bench_baselines(opts), out / f"baselines_{opts['device'].split(':')[0]}.csv")
    return 0
