"""Typed run configuration: one dataclass per Hydra group, plus builders of the simulator.

Hydra lives at the command-line edge (:mod:`crowdexp.cli`); everything here is plain Python, so
``RunConfig(...)`` can be built by hand in a notebook or a test. :func:`compose_run` is the one
bridge: it composes ``conf/`` with overrides and returns a validated :class:`RunConfig`.
"""

from __future__ import annotations

import re
from dataclasses import dataclass, field

from crowdexp.errors import ConfigError, check_choice
from crowdexp.rl.networks import ModelConfig
from crowdexp.rl.ppo import PPOConfig
from crowdexp.sim.dynamics import DYNAMICS
from crowdexp.sim.observations import FRAMES, PERCEPTIONS, ObservationConfig
from crowdexp.sim.reward import RewardConfig
from crowdexp.sim.scenarios import SCENARIOS, Scenario, make_scenario

GROUPS = ("scenario", "perception", "frame", "dynamics", "reward", "model", "ppo")

# which ScenarioConfig fields each scenario kind takes
SCENARIO_PARAMS = {
    "circle": ("n_agents", "radius", "noise", "pillars", "world_half"),
    "corridor": ("n_agents", "formation", "world_half"),
    "crossway": ("n_agents", "formation", "world_half"),
    "random": ("n_agents", "half_size", "pillars", "world_half"),
}


@dataclass
class ScenarioConfig:
    """Where agents start and go (SPEC section 2); only the fields of `kind` are used."""

    name: str = "circle12"  # label of the preset, used in run names
    kind: str = "circle"  # circle | corridor | crossway | random
    n_agents: int = 12  # N
    radius: float = 6.0  # circle: radius of the start circle [m]
    noise: float = 0.5  # circle: uniform start/goal noise per axis [m]
    pillars: int = 0  # circle, random: number of random pillars
    formation: str = "grid"  # corridor, crossway: grid | random start formation
    half_size: float = 4.0  # random: starts and goals uniform in [-S, S]^2 [m]
    world_half: float = 10.0  # the world is [-world_half, world_half]^2, walled [m]


@dataclass
class PerceptionConfig:
    """Perception model (SPEC section 5) and its ray and neighbour settings."""

    kind: str = "agents"  # agents | rays | hybrid
    k_neighbours: int = 10  # K nearest agents/pillars perceived
    sight_radius: float = 10.0  # [m]
    n_rays: int = 21  # rays of the `rays` model
    ray_half_angle: float = 90.0  # [deg]
    ray_max_dist: float = 4.0  # [m]
    ray_stack: int = 4  # decisions of rays stacked
    hybrid_n_rays: int = 21  # wall/pillar rays of the `hybrid` model
    hybrid_half_angle: float = 80.0  # [deg]
    hybrid_max_dist: float = 16.0  # [m]
    hybrid_stack: int = 1  # decisions stacked for hybrid rays


@dataclass
class FrameConfig:
    """Reference frame of every observation part."""

    name: str = "egocentric"  # absolute | relative | egocentric


@dataclass
class DynamicsConfig:
    """Action model (SPEC section 3)."""

    name: str = "polar_vel"  # cart_vel | cart_acc | polar_vel | polar_acc


@dataclass
class RunConfig:
    """Everything one training run needs."""

    scenario: ScenarioConfig = field(default_factory=ScenarioConfig)
    perception: PerceptionConfig = field(default_factory=PerceptionConfig)
    frame: FrameConfig = field(default_factory=FrameConfig)
    dynamics: DynamicsConfig = field(default_factory=DynamicsConfig)
    reward: RewardConfig = field(default_factory=RewardConfig)
    model: ModelConfig = field(default_factory=ModelConfig)
    ppo: PPOConfig = field(default_factory=PPOConfig)
    seed: int = 0  # seed of the first run
    seeds: int = 1  # seeded copies: seed, seed + 1, ..., each in its own run directory
    n_jobs: int = -1  # parallel joblib workers for seeded copies (-1: one per core)
    threads: int = 1  # torch intra-op threads per run
    device: str = "cpu"  # cpu | cuda | cuda:K
    max_steps: int = 200  # decisions per episode (T_max)
    out_root: str = "outputs/runs"  # run directories go under this
    run_dir: str | None = None  # explicit run directory (single seed); default: derived
    resume: bool = False  # continue from the last checkpoint in the run directory
    checkpoint_every: int = 25  # iterations between checkpoints
    eval_episodes: int = 4  # evaluation episodes per action mode at the end
    log_every: int = 10  # iterations between progress lines
    progress: bool = True  # print progress lines

    def validate(self) -> None:
        """Raise ConfigError on a bad name or value anywhere in the tree."""
        from crowdexp.validation import check_memory, check_run

        check_run(self)  # every number: type, finiteness, range; names; memory estimate
        check_choice("scenario.kind", self.scenario.kind, SCENARIOS)
        check_choice("perception.kind", self.perception.kind, PERCEPTIONS)
        check_choice("frame.name", self.frame.name, FRAMES)
        check_choice("dynamics.name", self.dynamics.name, DYNAMICS)
        self.model.validate()
        self.ppo.validate()
        RewardConfig(**vars(self.reward))  # re-runs its checks
        if not re.fullmatch(r"cpu|cuda(:\d+)?", self.device):
            raise ConfigError(
                f"device={self.device!r} is not known; allowed values: cpu, cuda, cuda:K"
            )
        if self.device.startswith("cuda"):
            import torch

            if not torch.cuda.is_available():
                raise ConfigError(
                    f"device={self.device!r} but no CUDA device is available; allowed: cpu"
                )
        build_scenario(self.scenario)  # rejects layouts that cannot fit
        check_memory(self)  # sizes that cannot fit in memory, before allocating anything

    def label(self) -> str:
        """``<scenario>/<perception>-<frame>-<dynamics>``."""
        choice = f"{self.perception.kind}-{self.frame.name}-{self.dynamics.name}"
        return f"{self.scenario.name}/{choice}"


def build_scenario(cfg: ScenarioConfig) -> Scenario:
    check_choice("scenario.kind", cfg.kind, SCENARIOS)
    return make_scenario(cfg.kind, **{k: getattr(cfg, k) for k in SCENARIO_PARAMS[cfg.kind]})


def observation_config(cfg: RunConfig) -> ObservationConfig:
    p = vars(cfg.perception).copy()
    return ObservationConfig(frame=cfg.frame.name, perception=p.pop("kind"), **p)


def build_env(cfg: RunConfig, num_envs: int | None = None):
    """The batched simulator of a run (``ppo.num_envs`` environments unless given)."""
    from crowdexp.sim.env import CrowdEnv

    return CrowdEnv(
        build_scenario(cfg.scenario),
        cfg.dynamics.name,
        num_envs=num_envs or cfg.ppo.num_envs,
        reward=cfg.reward,
        observation=observation_config(cfg),
        max_steps=cfg.max_steps,
        device=cfg.device,
        seed=cfg.seed,
    )


def flat_choices(cfg: RunConfig) -> dict:
    """The design choices of a run as flat columns (for tables and figures)."""
    out = {
        "scenario": cfg.scenario.name,
        "perception": cfg.perception.kind,
        "frame": cfg.frame.name,
        "dynamics": cfg.dynamics.name,
        "seed": cfg.seed,
        "n_agents": cfg.scenario.n_agents,
    }
    out.update({f"reward.{k}": v for k, v in vars(cfg.reward).items()})
    return out
