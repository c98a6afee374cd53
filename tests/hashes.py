"""Seeded fingerprints of the simulator and of training, to compare before and after a redesign.

    make hashes > before.txt        # at the old commit (or: python tests/hashes.py)
    make hashes > after.txt         # at the new one
    diff before.txt after.txt       # a redesign must not move a number: no line may differ

One line per (scenario, dynamics, frame, perception) of 20 decisions of 3 environments with
seeded random actions: a SHA-256 of every observation, reward, done flag, position, velocity,
heading and speed, as
bytes (bit-identical or not; no tolerance). Then one line per tiny seeded training run (circle6,
2 iterations): the hash of its metrics (timings left out) and of its final parameters. Not a test
(pytest does not collect it): hashes of float arithmetic hold on one machine and one torch build,
and this is for comparing two commits there.
"""

from __future__ import annotations

import csv
import hashlib
import itertools
import sys
import tempfile
from pathlib import Path

import torch

SCENARIOS = ("circle12", "crossway50", "corridor50", "random20")
DYNAMICS = ("cart_vel", "cart_acc", "polar_vel", "polar_acc")
FRAMES = ("egocentric", "relative", "absolute")
PERCEPTIONS = ("agents", "rays", "hybrid")
TIMING = ("time", "cpu", "_s")  # metrics columns that are timings, not numbers of the run


def _digest(h, value) -> None:
    if isinstance(value, dict):
        for key in sorted(value):
            h.update(key.encode())
            _digest(h, value[key])
    elif isinstance(value, torch.Tensor):
        h.update(value.detach().cpu().contiguous().numpy().tobytes())
    elif isinstance(value, (tuple, list)):
        for v in value:
            _digest(h, v)
    else:
        h.update(repr(value).encode())


def simulator_hash(scenario: str, dynamics: str, frame: str, perception: str) -> str:
    from crowdexp.sim.env import CrowdEnv
    from crowdexp.sim.scenarios import make_scenario

    env = CrowdEnv(make_scenario(scenario), dynamics, 3, perception=perception, frame=frame)
    h = hashlib.sha256()
    _digest(h, env.reset(0))
    g = torch.Generator().manual_seed(0)
    for _ in range(20):
        obs, reward, done, _ = env.step(torch.randn(3, env.num_agents, 2, generator=g))
        st = env.state
        _digest(h, (obs, reward, done, st.pos, st.vel, st.heading, st.speed))
    return h.hexdigest()[:16]


def training_hash(overrides: list[str]) -> str:
    from crowdexp.compose import compose_run
    from crowdexp.runs.train import train

    with tempfile.TemporaryDirectory() as tmp:
        cfg = compose_run([*overrides, f"run_dir={tmp}", "progress=false"])
        train(cfg)
        h = hashlib.sha256()
        with (Path(tmp) / "metrics.csv").open() as f:
            for row in csv.DictReader(f):
                _digest(h, {k: v for k, v in row.items() if not k.endswith(TIMING)})
        _digest(h, torch.load(Path(tmp) / "checkpoint.pt", weights_only=False)["model"])
    return h.hexdigest()[:16]


def main() -> int:
    torch.set_num_threads(1)
    for s, d, f, p in itertools.product(SCENARIOS, DYNAMICS, FRAMES, PERCEPTIONS):
        print(f"sim {s} {d} {f} {p} {simulator_hash(s, d, f, p)}", flush=True)
    tiny = ["scenario=circle6", "ppo.iterations=2", "ppo.epochs=2", "ppo.num_envs=2",
            "max_steps=30", "eval_episodes=1"]  # fmt: skip
    for d in DYNAMICS:
        print(f"train circle6 {d} {training_hash([*tiny, f'dynamics={d}'])}", flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
