"""``crowdexp bench``: simulator (``what=sim``), training (``ppo``) and baseline throughput, as
CSV files (what is measured: :mod:`crowdexp.experiments.bench`)."""

from __future__ import annotations

import platform
import re
from dataclasses import dataclass
from pathlib import Path
from typing import ClassVar

import torch

from crowdexp.errors import ConfigError, check_choice
from crowdexp.experiments.bench import (
    PERCEPTIONS,
    PHYSICS,
    SCENARIOS,
    bench_baselines,
    bench_sim,
    sim_need,
    write,
)
from crowdexp.params import param
from crowdexp.sim.scenarios import make_scenario

WHATS = ("sim", "ppo", "baselines", "all")


@dataclass
class BenchOptions:
    """Options of ``crowdexp bench``."""

    what: str = param("sim", "sim | ppo | baselines | all")
    scenarios: list[str] = param(factory=lambda: [*SCENARIOS], doc="conf/scenario presets")
    batches: list[int] | None = param(
        None, "batch sizes B; null: [1,16,64,256] (quick: [1,64])", ge=1, le=65_536
    )
    perceptions: list[str] = param(factory=lambda: [*PERCEPTIONS], doc="physics: no obs.")
    dynamics: str = param("polar_vel", "action model of the simulator table")
    threads: int = param(1, "torch threads", ge=1, le=256)
    device: str = param("cpu", "cpu | cuda | cuda:K")
    blocks: int | None = param(
        None, "timed blocks per cell (their median); null: 5 (3 with quick=true)", ge=1, le=10_000
    )
    steps: int | None = param(
        None, "decisions per timed block; null: 10 (5 with quick=true)", ge=1, le=200
    )
    iterations: int = param(
        3, "PPO iterations timed (what=ppo), after one warm-up iteration", ge=1, le=10_000
    )
    out: str = param("outputs/bench", "CSV files go here (make bench: results/bench)")
    quick: bool = param(False, "a small table: B in 1, 64; fewer blocks and steps")

    DEFAULTS: ClassVar = {"batches": [1, 16, 64, 256], "blocks": 5, "steps": 10}
    QUICK: ClassVar = {"batches": [1, 64], "blocks": 3, "steps": 5}

    def __post_init__(self):
        """Fill what is left null with the defaults (or quick=true's)."""
        for key, value in (self.QUICK if self.quick else self.DEFAULTS).items():
            if getattr(self, key) is None:
                setattr(self, key, value)

    def validate(self) -> None:
        """Every option's type, range and choices, and the memory of the largest cell."""
        from crowdexp.command_options import check_list
        from crowdexp.memory import memory_limit
        from crowdexp.paths import check_writable_dir
        from crowdexp.registry import options
        from crowdexp.sim.scenarios import preset_names

        check_choice("bench: what", self.what, WHATS)
        check_choice("bench: dynamics", self.dynamics, options("dynamics"))
        if not re.fullmatch(r"cpu|cuda(:\d+)?", self.device):
            raise ConfigError(f"bench: device={self.device!r}; allowed values: cpu, cuda, cuda:K")
        if self.device != "cpu" and not torch.cuda.is_available():
            raise ConfigError(
                f"bench: device={self.device!r} but no CUDA device is available; allowed: cpu"
            )
        check_list("scenarios", self.scenarios, "presets, e.g. scenarios=[circle12,crossway50]")
        check_list("perceptions", self.perceptions, "e.g. perceptions=[physics,agents]")
        check_list("batches", self.batches, "batch sizes, e.g. batches=[1,64]")
        for s in self.scenarios:
            check_choice("bench: scenarios item", s, preset_names())
        for p in self.perceptions:
            check_choice("bench: perceptions item", p, [PHYSICS, *options("perception")])
        need = max(sim_need(max(self.batches), make_scenario(s), p)
                   for s in self.scenarios for p in self.perceptions)  # fmt: skip
        if need > memory_limit(self.device):
            raise ConfigError(
                f"bench: batches={self.batches} needs about {need / 1e9:.1f} GB; allowed: at most "
                f"{memory_limit(self.device) / 1e9:.1f} GB (90 % of {self.device} memory)"
            )
        check_writable_dir("out", self.out)


def bench_main(args: list[str]) -> int:
    """``crowdexp bench [what=sim|ppo|baselines|all] [quick=true] [out=...] ...``: the chosen
    tables as ``<out>/{sim,ppo,baselines}_<device>.csv``."""
    from crowdexp.command_options import parse_command
    from crowdexp.experiments.throughput import bench_ppo

    opts = parse_command(BenchOptions, args, "bench")
    torch.set_num_threads(opts.threads)
    out, device = Path(opts.out), opts.device.split(":")[0]
    print(f"# {platform.processor() or platform.machine()}, torch {torch.__version__}, "
          f"{opts.threads} thread(s), device {opts.device}")  # fmt: skip
    if opts.what in ("sim", "all"):
        rows = bench_sim(opts.scenarios, opts.perceptions, opts.batches, opts.dynamics,
                         opts.device, opts.blocks, opts.steps)  # fmt: skip
        write(rows, out / f"sim_{device}.csv")
    if opts.what in ("ppo", "all"):
        write(bench_ppo(opts.device, opts.iterations), out / f"ppo_{device}.csv")
    if opts.what in ("baselines", "all"):
        rows = bench_baselines(opts.device, opts.blocks, opts.steps)
        write(rows, out / f"baselines_{device}.csv")
    return 0
