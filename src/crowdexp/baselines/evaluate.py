"""Classical baselines as policies inside the simulator (``crowdexp evaluate policy=orca``):
ORCA, social force and the collision-free speed model (``cfsm``).

A baseline reads the simulator state (not the observation), computes velocities, and drives the
agents through the ``cart_vel`` dynamics, so that it produces exactly the metrics of a trained
policy (energy, success, contacts, time to goal, efficiency ratio).

Each baseline is an option of the registry's ``policy`` group (:mod:`crowdexp.registry`): a
policy class and a config dataclass of its tunable parameters, each field with its contract
(:func:`crowdexp.params.param`), so that ``policy.time_gap=0.8`` is checked and ``--help`` lists
it. :func:`policy_names` is the one list of the baselines' names::

    cfg = dataclasses.replace(policy_config("cfsm"), time_gap=0.8)
    policy = baseline_policy(cfg, env)  # obs -> cart_vel action [B, N, 2]
"""

from __future__ import annotations

from dataclasses import dataclass

import torch

from crowdexp.baselines import (
    cfsm,
    cfsm_velocity,
    orca,
    orca_velocity,
    preferred_velocity,
    social_force,
    social_force_velocity,
    velocity_to_cart_vel_action,
)
from crowdexp.errors import ConfigError
from crowdexp.params import param
from crowdexp.registry import build, option, options, parameters, register
from crowdexp.sim.world import COMFORT_SPEED, DT, RADIUS, V_MAX

GROUP = "policy"  # the registry group of the baselines
# ORCA plans with a radius 1 cm larger than the physical one, as RVO2 users commonly do: planning
# with the exact radius leaves float32 round-off touching (measured on crossway50: 124 contacts
# per agent per episode with 0.20 m, 1.8 with 0.21 m, 0 with 0.23 m but fewer arrivals).
ORCA_SAFETY = 0.01
# Wall time horizon [s]: with RVO2's usual 1 s, straight-line preferred velocities trapped an agent
# at a crossway block corner (crossway50: 48/50 arrived); 0.5 s lets it slide round (50/50).
ORCA_WALL_HORIZON = 0.5
# rules shared by the three models; a repulsion range of at least 0.01 m (0.02 m for cfsm's
# agent length of up to 1 m) keeps every exponent below 50, so the forces stay finite in float32
SPEED = dict(ge=0, le=V_MAX)  # a speed [m/s]: the dynamics' limit bounds it
SECONDS = dict(gt=0, le=60)  # a time constant [s]
METRES = dict(ge=0, le=100)  # a distance [m]
STRENGTH = dict(ge=0, le=1000)  # a repulsion strength
RANGE = dict(ge=0.01, le=10)  # a repulsion range [m]
COUNT = dict(ge=0, le=1000)  # constraints per agent


# -------------------------------------------------------------------------------- configs
@dataclass
class OrcaConfig:
    """ORCA's parameters (:func:`crowdexp.baselines.orca.orca_velocity`)."""

    kind: str = param("orca", "the registered baseline")
    desired_speed: float = param(COMFORT_SPEED, "walking speed when free [m/s]", **SPEED)
    slow_radius: float = param(orca.SLOW_RADIUS, "slowing down linearly within this distance of "
                               "the goal [m]", **METRES)  # fmt: skip
    safety_margin: float = param(ORCA_SAFETY, "planning radius minus the body radius [m]",
                                 ge=0, le=1)  # fmt: skip
    max_speed: float = param(V_MAX, "speed limit of the linear programs [m/s]", gt=0, le=V_MAX)
    time_horizon: float = param(orca.TIME_HORIZON, "agent-agent time horizon tau [s]", **SECONDS)
    time_horizon_obst: float = param(ORCA_WALL_HORIZON, "time horizon of walls and pillars [s] "
                                     "(>= a decision: no wall crossed)", ge=DT, le=60)  # fmt: skip
    neighbour_dist: float = param(orca.NEIGHBOUR_DIST, "agents farther than this are ignored [m]",
                                  gt=0, le=100)  # fmt: skip
    max_neighbours: int = param(orca.MAX_NEIGHBOURS, "nearest agents that give constraints",
                                **COUNT)  # fmt: skip
    max_segments: int = param(orca.MAX_SEGMENTS, "nearest wall segments that give constraints",
                              **COUNT)  # fmt: skip
    max_pillars: int = param(orca.MAX_PILLARS, "nearest pillars that give constraints", **COUNT)


@dataclass
class SocialForceConfig:
    """The social force model's parameters
    (:func:`crowdexp.baselines.social_force.social_force_velocity`)."""

    kind: str = param("social_force", "the registered baseline")
    desired_speed: float = param(COMFORT_SPEED, "walking speed when free [m/s]", **SPEED)
    relaxation_time: float = param(social_force.RELAXATION_TIME, "tau: time to relax to the "
                                   "preferred velocity [s]", **SECONDS)  # fmt: skip
    agent_strength: float = param(social_force.AGENT_STRENGTH, "A: agent repulsion at contact "
                                  "[m/s^2]", **STRENGTH)  # fmt: skip
    agent_range: float = param(social_force.AGENT_RANGE, "B: agent repulsion range [m]", **RANGE)
    wall_strength: float = param(social_force.WALL_STRENGTH, "A_wall: wall and pillar repulsion "
                                 "at contact [m/s^2]", **STRENGTH)  # fmt: skip
    wall_range: float = param(social_force.WALL_RANGE, "B_wall: wall and pillar repulsion range "
                              "[m]", **RANGE)  # fmt: skip
    anisotropy: float = param(1.0, "lambda: weight of the agents behind (1: isotropic)", ge=0,
                              le=1)  # fmt: skip
    slow_radius: float = param(orca.SLOW_RADIUS, "slowing down linearly within this distance of "
                               "the goal [m]", **METRES)  # fmt: skip
    max_speed: float = param(V_MAX, "speed limit of the integrated velocity [m/s]", gt=0,
                             le=V_MAX)  # fmt: skip


@dataclass
class CfsmConfig:
    """The collision-free speed model's parameters (:func:`crowdexp.baselines.cfsm.cfsm_velocity`;
    the agent length is the paper's, the repulsions JuPedSim's)."""

    kind: str = param("cfsm", "the registered baseline")
    desired_speed: float = param(COMFORT_SPEED, "v0: walking speed when free [m/s]", **SPEED)
    time_gap: float = param(cfsm.TIME_GAP, "T: time gap, V = min(v0, (s - l) / T) [s]", **SECONDS)
    agent_length: float = param(cfsm.AGENT_LENGTH, "l: agent length between agents [m] "
                                "(JuPedSim's r_i + r_j: 0.4)", gt=0, le=1)  # fmt: skip
    neighbour_strength: float = param(cfsm.NEIGHBOUR_STRENGTH, "a: neighbour repulsion strength",
                                      **STRENGTH)  # fmt: skip
    neighbour_range: float = param(cfsm.NEIGHBOUR_RANGE, "D: neighbour repulsion range [m]",
                                   ge=0.02, le=10)  # fmt: skip
    wall_strength: float = param(cfsm.WALL_STRENGTH, "a_w: wall repulsion strength", **STRENGTH)
    wall_range: float = param(cfsm.WALL_RANGE, "D_w: wall repulsion range [m]", **RANGE)
    cutoff: float = param(cfsm.CUTOFF, "neighbours farther than this are ignored [m]", gt=0,
                          le=100)  # fmt: skip


# ------------------------------------------------------------------------------- policies
class BaselinePolicy:
    """``obs -> action [B, N, 2]`` of a baseline: :meth:`velocity` of the simulator state, as a
    ``cart_vel`` action. ``speed`` replaces the config's desired speed: a number, or per agent
    ``[B, N, 1]`` (:mod:`crowdexp.analysis.pedestrian.validation` draws one for ``speed_sd``)."""

    def __init__(self, cfg, env, speed: float | torch.Tensor | None = None):
        if env.dynamics.name != "cart_vel":
            raise ConfigError(
                f"policy={cfg.kind} drives cart_vel dynamics, not {env.dynamics.name}"
            )
        self.cfg, self.env = cfg, env
        self.speed = cfg.desired_speed if speed is None else speed

    @classmethod
    def from_config(cls, cfg, env, speed: float | torch.Tensor | None = None) -> BaselinePolicy:
        return cls(cfg, env, speed)

    def velocity(self, s) -> torch.Tensor:
        """``[B, N, 2]`` velocities [m/s] of every agent in the state ``s``."""
        raise NotImplementedError

    def __call__(self, obs) -> torch.Tensor:
        return velocity_to_cart_vel_action(self.velocity(self.env.state), V_MAX)


@register(GROUP, "orca", OrcaConfig)
class OrcaPolicy(BaselinePolicy):
    """ORCA towards the preferred velocity, planning with the body radius plus a margin; pillars
    keep the body radius."""

    def velocity(self, s) -> torch.Tensor:
        c = self.cfg
        pref = preferred_velocity(s.pos, s.goal, self.speed, c.slow_radius)
        return orca_velocity(
            s.pos, s.vel, pref, ~s.done, self.env.segments, s.pillars, RADIUS + c.safety_margin,
            c.max_speed, c.time_horizon, c.time_horizon_obst, DT, c.neighbour_dist,
            c.max_neighbours, max_segments=c.max_segments, max_pillars=c.max_pillars,
            pillar_radius=RADIUS,
        )  # fmt: skip


@register(GROUP, "social_force", SocialForceConfig)
class SocialForcePolicy(BaselinePolicy):
    """Helbing's social force model, integrated over one decision."""

    def velocity(self, s) -> torch.Tensor:
        c = self.cfg
        return social_force_velocity(
            s.pos, s.vel, s.goal, ~s.done, self.env.segments, s.pillars, RADIUS, self.speed,
            c.relaxation_time, c.agent_strength, c.agent_range, c.wall_strength, c.wall_range,
            DT, c.max_speed, anisotropy=c.anisotropy, slow_radius=c.slow_radius,
        )  # fmt: skip


@register(GROUP, "cfsm", CfsmConfig)
class CfsmPolicy(BaselinePolicy):
    """The collision-free speed model: the paper's agent length, JuPedSim's repulsions
    (:mod:`crowdexp.baselines.cfsm`)."""

    def velocity(self, s) -> torch.Tensor:
        c = self.cfg
        return cfsm_velocity(
            s.pos, s.goal, s.heading, ~s.done, self.env.segments, s.pillars, RADIUS, self.speed,
            c.time_gap, c.neighbour_strength, c.neighbour_range, c.wall_strength, c.wall_range,
            c.cutoff, length=c.agent_length,
        )  # fmt: skip


def policy_names() -> tuple[str, ...]:
    """The baselines' names, in the order they are registered: orca, social_force, cfsm."""
    return tuple(options(GROUP))


def policy_config(name: str):
    """The config of baseline ``name`` with its defaults; ConfigError naming the allowed names."""
    return option(GROUP, name).default()


def baseline_policy(cfg, env, speed: float | torch.Tensor | None = None) -> BaselinePolicy:
    """``obs -> action [B, N, 2]`` of the baseline ``cfg`` (a config of :func:`policy_config`)
    walking at ``speed`` [m/s] when free (default: ``cfg.desired_speed``; a number, or per agent
    ``[B, N, 1]``); ``env`` must use the ``cart_vel`` dynamics."""
    return build(GROUP, cfg, env=env, speed=speed)


def evaluate_baseline(cfg, run, episodes: int) -> dict:
    """The evaluation JSON of a trained run, for the baseline ``cfg`` in the crowd of the run
    config ``run`` (a :class:`crowdexp.config.RunConfig` with ``cart_vel`` dynamics: its scenario,
    environments and episode length); ``choices`` names its parameters as ``policy.<param>``."""
    from crowdexp.config import build_env, flat_choices
    from crowdexp.runs.train import evaluate_policy

    if run.dynamics.kind != "cart_vel":
        raise ConfigError(
            f"policy={cfg.kind} drives cart_vel dynamics, not dynamics={run.dynamics.kind}; "
            "allowed: dynamics=cart_vel (the default with policy=)"
        )
    env = build_env(run)
    metrics = evaluate_policy(env, baseline_policy(cfg, env), episodes)
    params = {f"policy.{k}": v for k, v in parameters(cfg).items()}
    choices = {**flat_choices(run), "policy": cfg.kind, **params}
    # the baselines are deterministic: the sampled and mean-action evaluations coincide
    return {"policy": cfg.kind, "choices": choices, "sampled": metrics, "mean_action": metrics}
