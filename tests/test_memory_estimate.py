"""The memory estimate of the simulator (:func:`crowdexp.memory.sim_bytes`) against the
measured peak: within a factor of two from 12 to 10,000 agents, so that nothing that fits is
refused (``crowdexp bench scenarios=crowd10000 perceptions=agents`` runs).

Measured in a fresh process: the peak RSS (``VmHWM`` of ``/proc/self/status``, the high-water
mark that ``resource.getrusage``'s ``ru_maxrss`` also reports, but not inherited from the
parent as ``ru_maxrss`` is across ``fork`` + ``exec``) of a reset and 5 steps, less the RSS
after the imports. ``python tests/test_memory_estimate.py`` prints the whole table.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

PROBE = r"""
import json, sys
import torch
from crowdexp.sim.env import CrowdEnv
from crowdexp.sim.scenarios import make_scenario
torch.set_num_threads(1)
def rss(field="VmRSS"):
    with open("/proc/self/status") as f:
        return next(int(x.split()[1]) * 1024 for x in f if x.startswith(field))
base, out = rss(), []
for cell in json.loads(sys.argv[1]):  # smallest first: each peak is the process's peak so far
    scenario, batch, perception = cell
    env = CrowdEnv(make_scenario(scenario), "polar_vel", batch,
                   perception="agents" if perception == "physics" else perception)
    if perception == "physics":
        env.observer.observe = lambda s: {}
    env.reset(0)
    g = torch.Generator().manual_seed(0)
    for _ in range(5):
        env.step(torch.randn(batch, env.num_agents, 2, generator=g))
    out.append(rss("VmHWM") - base)
    del env
print(json.dumps(out))
"""
TABLE = [("circle12", 64, "agents"), ("circle12", 1024, "agents"), ("crossway50", 256, "rays"),
         ("crowd1000", 16, "agents"), ("crowd1000", 1, "rays"), ("crowd1000", 4, "hybrid"),
         ("crowd10000", 1, "physics"), ("crowd10000", 1, "agents"),
         ("crowd10000", 4, "agents")]  # fmt: skip


def _clean_env(src: str) -> dict[str, str]:
    """The environment of a fresh shell (nothing an earlier test set), ``src`` importable."""
    keep = ("PATH", "HOME", "LANG", "TMPDIR")
    path = src + os.pathsep + os.environ.get("PYTHONPATH", "")
    return {**{k: os.environ[k] for k in keep if k in os.environ}, "PYTHONPATH": path}


def measured(*cells) -> list[float]:
    """Peak RSS over the RSS after imports, per cell, in one fresh process (give the cells in
    increasing size: VmHWM is the peak so far)."""
    src = str(Path(__file__).resolve().parents[1] / "src")
    env = _clean_env(src)
    argv = [sys.executable, "-c", PROBE, json.dumps(cells)]
    out = subprocess.run(argv, capture_output=True, text=True, env=env, check=True, timeout=300)
    return [float(x) for x in json.loads(out.stdout.splitlines()[-1])]


def estimated(scenario: str, batch: int, perception: str) -> float:
    from crowdexp.experiments.bench import sim_need
    from crowdexp.sim.scenarios import make_scenario

    return sim_need(batch, make_scenario(scenario), perception)


def test_the_estimate_is_within_a_factor_of_two_of_the_peak():
    cells = [("circle12", 64, "agents"), ("crowd10000", 1, "agents")]
    for cell, peak in zip(cells, measured(*cells), strict=True):
        ratio = estimated(*cell) / peak
        assert 0.5 <= ratio <= 2.0, (cell, ratio, peak)


def test_bench_of_ten_thousand_agents_is_not_refused():
    from crowdexp.command_options import parse_command
    from crowdexp.commands.bench import BenchOptions

    opts = parse_command(BenchOptions, ["scenarios=crowd10000", "perceptions=agents"], "bench")
    # validate() passed: not refused (it was: "needs about 277.9 GB"); the default batches up
    # to 256 environments of 10,000 agents need about 15 GB (measured at 4: 0.28 GB)
    assert estimated("crowd10000", max(opts.batches), "agents") < 20e9


TRAIN_PROBE = r"""
import json, sys, tempfile
from crowdexp.compose import compose_run
import crowdexp.runs.train as T
def rss(field="VmRSS"):
    with open("/proc/self/status") as f:
        return next(int(x.split()[1]) * 1024 for x in f if x.startswith(field))
cfg = compose_run([*sys.argv[1:], f"run_dir={tempfile.mkdtemp()}/run", "progress=false"])
T.finish = lambda *a, **k: {}  # training only, no final evaluation
base = rss()
T.train(cfg)
print(json.dumps(rss("VmHWM") - base))
"""
TRAIN_TABLE = [
    ["scenario=circle12", "ppo.iterations=2", "ppo.num_envs=8"],
    ["scenario=crowd1000", "ppo.iterations=1", "max_steps=20"],
    ["scenario=crowd10000", "ppo.iterations=1", "max_steps=10", "ppo.epochs=1"],
]


def measured_training(overrides: list[str]) -> float:
    src = str(Path(__file__).resolve().parents[1] / "src")
    env = {**os.environ, "PYTHONPATH": src + os.pathsep + os.environ.get("PYTHONPATH", "")}
    argv = [sys.executable, "-c", TRAIN_PROBE, *overrides]
    out = subprocess.run(argv, capture_output=True, text=True, env=env, check=True, timeout=900)
    return float(out.stdout.splitlines()[-1])


if __name__ == "__main__":
    print("| scenario | envs | perception | measured MB | estimated MB | ratio |")
    print("|---|---|---|---|---|---|")
    for cell in TABLE:  # one process per cell: each its own peak
        m, e = measured(cell)[0], estimated(*cell)
        print(
            f"| {cell[0]} | {cell[1]} | {cell[2]} | {m / 1e6:.1f} | {e / 1e6:.1f} | {e / m:.2f} |"
        )
    from crowdexp.compose import compose_run
    from crowdexp.memory import estimate_bytes

    print("\n| training | measured MB | estimated MB | ratio |\n|---|---|---|---|")
    for overrides in TRAIN_TABLE:
        m, e = measured_training(overrides), sum(estimate_bytes(compose_run(overrides)).values())
        print(f"| {' '.join(overrides)} | {m / 1e6:.1f} | {e / 1e6:.1f} | {e / m:.2f} |")
