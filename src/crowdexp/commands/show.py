"""``crowdexp show``: draw one environment of a run config (and what one agent perceives), or
the overview of the four study scenarios."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

from crowdexp.errors import ConfigError
from crowdexp.params import param
from crowdexp.viz.scene import scenario_overview, show_state

# ---------------------------------------------------------------------------------- CLI
FIGURE_SUFFIXES = (".png", ".pdf", ".svg")


@dataclass
class ShowOptions:
    """Options of ``crowdexp show``; every other ``key=value`` is a run override that sets up
    the environment (``scenario=``, ``perception=``, ``perception.n_rays=``, ``frame=``,
    ``dynamics=``, ``seed=``, ...), with ``crowdexp train``'s defaults."""

    agent: int | None = param(
        None, "overlay what this agent perceives (its rays, its neighbours)", ge=0
    )
    out: str = param(
        "", "figure file (.png, .pdf, .svg); empty: outputs/figures/scene_<scenario>.png"
    )
    overview: bool = param(
        False,
        "the initial positions and goals of the four study scenarios instead (seed 0; "
        "empty out: outputs/figures/scenarios.png)",
    )

    def validate(self) -> None:
        if self.out and Path(self.out).suffix.lower() not in FIGURE_SUFFIXES:
            raise ConfigError(
                f"out={self.out!r} is not a figure file; allowed: a .png, .pdf or .svg path"
            )
        if self.overview and self.agent is not None:
            raise ConfigError("agent: the overview draws no agent's perception; allowed: "
                              "agent=... without overview=true")  # fmt: skip


def show_main(args: list[str]) -> int:
    """``crowdexp show [agent=3] [out=...] [run overrides: scenario=crossway50 perception=rays
    seed=0 ...]``: reset one environment of that run config and write a picture of it (with
    ``agent``: what that agent perceives). ``crowdexp show overview=true [out=...]``: the four
    study scenarios side by side (``make figures``: ``results/figures/scenarios.png``)."""
    from crowdexp.command_options import parse_command, split_run_overrides
    from crowdexp.compose import compose_run
    from crowdexp.config import build_env
    from crowdexp.paths import check_writable_dir

    own, overrides = split_run_overrides(ShowOptions, args)
    opts = parse_command(ShowOptions, own, "show")
    if opts.overview:
        if overrides:
            raise ConfigError(f"{overrides[0]}: the overview draws the four study scenarios as "
                              "their presets set them up; allowed: out= only")  # fmt: skip
        out = Path(opts.out or "outputs/figures/scenarios.png")
        check_writable_dir("out", out.parent)
        print(scenario_overview(out))
        return 0
    cfg = compose_run(overrides)
    out = Path(opts.out or f"outputs/figures/scene_{cfg.scenario.label()}.png")
    check_writable_dir("out", out.parent)
    env = build_env(cfg, num_envs=1)
    if opts.agent is not None and opts.agent >= env.num_agents:
        raise ConfigError(
            f"agent={opts.agent} is out of range; allowed: an integer in [0, {env.num_agents - 1}]"
        )
    env.reset(cfg.seed)
    print(show_state(env, out, agent=opts.agent))
    return 0
