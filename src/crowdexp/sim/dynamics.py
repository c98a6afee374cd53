"""Action models (SPEC section 3): how 2 unbounded numbers per agent move it for a decision.

Each dynamics is a tiny strategy written once: :meth:`Dynamics.command` squashes the action once
per decision, and :meth:`Dynamics.plan` gives the velocities of the decision's substeps to
:func:`crowdexp.sim.env.advance` (a :class:`Plan`, on flat complex vectors ``[B * N]``, vx + i vy,
with everything that does not depend on collisions, such as headings, unit vectors and scaled
commands, computed once per decision).

A new model may instead write :meth:`Dynamics.velocity`, one substep at a time: the generic
stepwise plan then calls it once per substep (slower: nothing is computed ahead). A subclass
that writes ``velocity`` and no ``plan`` gets that stepwise plan, also under a built-in model.
The stepwise formulas of the four built-in models live in the tests, as the reference the plans
are checked against (``tests/test_dynamics_reference.py``).
"""

from __future__ import annotations

from dataclasses import dataclass

import torch

from crowdexp.params import param
from crowdexp.registry import build, option, options, register
from crowdexp.sim.physics import const
from crowdexp.sim.world import A_MAX, DAMPING, TURN_PER_SUBSTEP, V_MAX, H


def radial_tanh(a: torch.Tensor) -> torch.Tensor:
    """u = a / |a| * tanh(|a|), so |u| < 1. ``[..., 2] -> [..., 2]``."""
    norm = a.norm(dim=-1, keepdim=True)
    return a * (torch.tanh(norm) / norm.clamp_min(1e-12))


def unit(heading: torch.Tensor) -> torch.Tensor:
    """Forward vector (cos phi, sin phi). ``[...] -> [..., 2]``."""
    return torch.stack([heading.cos(), heading.sin()], -1)


@dataclass
class DynamicsConfig:
    """An action model has no parameters of its own (SPEC section 3 fixes v_max, a_max, the
    turn rate and the damping); its config only names it. A new model with parameters declares
    its own config dataclass with a ``kind`` field."""

    kind: str = param("polar_vel", "the registered action model")


class Dynamics:
    """Base class. State tensors: velocity ``[B, N, 2]``, heading ``[B, N]``, speed ``[B, N]``.

    A model writes :meth:`command` and either :meth:`plan` (all substeps of a decision) or
    :meth:`velocity` (one substep; the default plan calls it once per substep).
    """

    name = "base"
    carries_velocity = False  # True: velocity after collisions is the next substep's state
    polar = False  # True: the heading is controlled and the agent never moves backwards

    def __init_subclass__(cls, **kwargs):
        super().__init_subclass__(**kwargs)
        if "velocity" in cls.__dict__ and "plan" not in cls.__dict__:
            cls.plan = Dynamics.plan  # a model written per substep runs per substep

    def command(self, action: torch.Tensor) -> torch.Tensor:
        """Squash the raw action ``[B, N, 2]`` into the command held for all substeps."""
        raise NotImplementedError

    def velocity(self, cmd, vel, heading, speed) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """One substep, for models without a plan of their own: the held command ``cmd``, the
        velocity after collisions ``vel [B, N, 2]`` and heading, speed ``[B, N]`` -> (velocity
        ``[B, N, 2]``, heading ``[B, N]``, speed ``[B, N]``). For a polar model that carries
        velocity, the speed given is the speed along the heading after collisions."""
        raise NotImplementedError

    def plan(self, cmd, vel, heading, speed, substeps: int) -> Plan:
        """The substeps of one decision (see :class:`Plan`); by default one :meth:`velocity`
        call per substep."""
        return _StepwisePlan(self, cmd, vel, heading, speed)


class Plan:
    """Velocities of the substeps of one decision on flat complex vectors ``[B * N]``.

    ``velocity(k, vel)``: the velocity of substep k, given ``vel``, the velocity after collisions
    of substep k - 1 (complex ``[B * N]``; ``None`` for k = 0, or where the model does not carry
    velocity, i.e. ``needs_vel`` is False). ``finish(vel)``: heading and speed ``[B, N]`` after
    the last substep, given the final velocity after collisions.

    ``repeatable``: ``velocity(k, vel)`` depends on nothing but k and vel (no state carried from
    one call to the next), so a substep may be computed again; :func:`crowdexp.sim.env.advance`
    then integrates a decision ahead of its contact tests (and redoes what a contact changes).
    """

    needs_vel = False
    repeatable = False

    def velocity(self, k: int, vel: torch.Tensor | None) -> torch.Tensor:
        raise NotImplementedError

    def finish(self, vel: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        raise NotImplementedError


def _flat_complex(v: torch.Tensor) -> torch.Tensor:
    """``[B, N, 2]`` real -> ``[B * N]`` complex (a view when contiguous)."""
    return torch.view_as_complex(v.reshape(-1, 2).contiguous())


class _StepwisePlan(Plan):
    """Any dynamics, one :meth:`Dynamics.velocity` call per substep."""

    def __init__(self, dyn, cmd, vel, heading, speed):
        self.dyn, self.cmd, self.vel, self.heading, self.speed = dyn, cmd, vel, heading, speed
        self.needs_vel = dyn.carries_velocity

    def _after_collisions(self, vel):
        self.vel = torch.view_as_real(vel).view(self.vel.shape)
        if self.dyn.polar:  # speed along the heading after collisions
            self.speed = (self.vel * unit(self.heading)).sum(-1).clamp_min(0)

    def velocity(self, k, vel):
        if vel is not None and self.needs_vel:
            self._after_collisions(vel)
        v, self.heading, self.speed = self.dyn.velocity(
            self.cmd, self.vel, self.heading, self.speed
        )
        return _flat_complex(v)

    def finish(self, vel):
        if self.needs_vel:
            self._after_collisions(vel)
        return self.heading, self.speed


@register("dynamics", "cart_vel", DynamicsConfig)
class CartVel(Dynamics):
    """Holonomic velocity: v = v_max * radial_tanh(a); the agent faces v."""

    name = "cart_vel"

    def command(self, action):
        return V_MAX * radial_tanh(action)

    def plan(self, cmd, vel, heading, speed, substeps):
        return _ConstantPlan(cmd, heading, speed)


class _ConstantPlan(Plan):
    """The same velocity in every substep (cart_vel)."""

    repeatable = True

    def __init__(self, v, heading, speed):
        self.v, self.heading, self.speed = _flat_complex(v), heading, speed

    def velocity(self, k, vel):
        return self.v

    def finish(self, vel):
        return self.heading, self.speed


@register("dynamics", "cart_acc", DynamicsConfig)
class CartAcc(Dynamics):
    """Holonomic acceleration with linear damping: v += (a_max u - lambda v) h."""

    name = "cart_acc"
    carries_velocity = True

    def command(self, action):
        return A_MAX * radial_tanh(action)

    def plan(self, cmd, vel, heading, speed, substeps):
        return _CartAccPlan(cmd, vel, heading, speed)


class _CartAccPlan(Plan):
    """v_k = (1 - lambda h) v_{k-1} + a h, with v_{k-1} the velocity after collisions."""

    repeatable = True
    needs_vel = True

    def __init__(self, cmd, vel, heading, speed):
        self.ah, self.vel0 = _flat_complex(cmd * H), _flat_complex(vel)
        self.heading, self.speed = heading, speed

    def velocity(self, k, vel):
        return torch.add(self.ah, self.vel0 if vel is None else vel, alpha=1 - DAMPING * H)

    def finish(self, vel):
        return self.heading, self.speed


def _headings(heading, turn, substeps):
    """``[K, B, N]`` headings after each of K substeps turning ``turn [B, N]`` per substep."""
    k = const(tuple(float(i) for i in range(1, substeps + 1)), heading)  # 1, ..., K
    return torch.addcmul(heading, turn, k.view(-1, 1, 1))


@register("dynamics", "polar_vel", DynamicsConfig)
class PolarVel(Dynamics):
    """Nonholonomic: turn tanh(a0) degrees per substep, speed v_max * max(tanh(a1), 0)."""

    name = "polar_vel"
    polar = True

    def command(self, action):
        # (tanh(a0) * turn, v_max * max(tanh(a1), 0)): clamping after the product is the same
        cmd = torch.tanh(action) * const((TURN_PER_SUBSTEP, V_MAX), action)
        cmd[..., 1].clamp_min_(0)
        return cmd

    def plan(self, cmd, vel, heading, speed, substeps):
        return _PolarVelPlan(cmd, heading, speed, substeps)


class _PolarVelPlan(Plan):
    """Headings known up front: v_k = s exp(i phi_k), all K at once."""

    repeatable = True

    def __init__(self, cmd, heading, speed, substeps):
        phi = _headings(heading, cmd[..., 0], substeps)  # [K, B, N]
        s = cmd[..., 1]
        self.v = torch.complex(phi.cos() * s, phi.sin() * s).view(substeps, -1).unbind(0)
        self.heading, self.speed = phi[-1], speed

    def velocity(self, k, vel):
        return self.v[k]

    def finish(self, vel):
        return self.heading, self.speed


@register("dynamics", "polar_acc", DynamicsConfig)
class PolarAcc(Dynamics):
    """Polar acceleration: turn as polar_vel; s <- max(0, s + (a_max tanh(a1) - lambda s) h)."""

    name = "polar_acc"
    carries_velocity = True
    polar = True

    def command(self, action):
        return torch.tanh(action) * const((TURN_PER_SUBSTEP, A_MAX), action)  # [B, N, 2]

    def plan(self, cmd, vel, heading, speed, substeps):
        return _PolarAccPlan(cmd, heading, speed, substeps)


class _PolarAccPlan(Plan):
    """s_k = max(0, (1 - lambda h) s'_{k-1} + a h), v_k = s_k exp(i phi_k), where
    s'_{k-1} = max(0, v_{k-1} . exp(i phi_{k-1})) is the speed after collisions."""

    repeatable = True
    needs_vel = True

    def __init__(self, cmd, heading, speed, substeps):
        phi = _headings(heading, cmd[..., 0], substeps)  # [K, B, N]
        c, s = phi.cos().view(substeps, -1), phi.sin().view(substeps, -1)
        self.u = torch.complex(c, s).unbind(0)  # K x [B * N]
        damp = 1 - DAMPING * H
        self.cu = torch.complex(c * damp, s * -damp).unbind(0)  # projects and damps
        self.ah = (cmd[..., 1] * H).reshape(-1)
        self.s0 = speed.reshape(-1) * (1 - DAMPING * H)
        self.heading, self.shape = phi[-1], speed.shape

    def velocity(self, k, vel):
        s = self.s0 if vel is None else (vel * self.cu[k - 1]).real.clamp_min(0)
        return (s + self.ah).clamp_min_(0) * self.u[k]

    def finish(self, vel):
        speed = (vel * self.u[-1].conj()).real.clamp_min(0)
        return self.heading, speed.reshape(self.shape)


def dynamics_names() -> list[str]:
    """The registered action models."""
    return sorted(options("dynamics"))


def make_dynamics(dynamics: str | DynamicsConfig) -> Dynamics:
    """The action model registered as ``dynamics`` (a name such as ``polar_vel``, or a config
    whose ``kind`` names it and whose other fields are the model's parameters)."""
    if isinstance(dynamics, str):
        dynamics = option("dynamics", dynamics).default()
    return build("dynamics", dynamics)
