"""Action models (SPEC section 3): how 2 unbounded numbers per agent move it for one substep.

Each dynamics is a tiny strategy: :meth:`Dynamics.command` squashes the action once per decision,
:meth:`Dynamics.velocity` turns the held command into this substep's velocity (updating heading
and the carried speed), and :meth:`Dynamics.carries_velocity` says whether the velocity after
collisions feeds back into the state (acceleration models).
"""

from __future__ import annotations

import torch

from crowdexp.errors import check_choice
from crowdexp.sim.world import A_MAX, DAMPING, TURN_PER_SUBSTEP, V_MAX, H


def radial_tanh(a: torch.Tensor) -> torch.Tensor:
    """u = a / |a| * tanh(|a|), so |u| < 1. ``[..., 2] -> [..., 2]``."""
    norm = a.norm(dim=-1, keepdim=True)
    return a * (torch.tanh(norm) / norm.clamp_min(1e-12))


def unit(heading: torch.Tensor) -> torch.Tensor:
    """Forward vector (cos phi, sin phi). ``[...] -> [..., 2]``."""
    return torch.stack([heading.cos(), heading.sin()], -1)


class Dynamics:
    """Base class. State tensors: velocity ``[B, N, 2]``, heading ``[B, N]``, speed ``[B, N]``."""

    name = "base"
    carries_velocity = False  # True: velocity after collisions is the next substep's state
    polar = False  # True: the heading is controlled and the agent never moves backwards

    def command(self, action: torch.Tensor) -> torch.Tensor:
        """Squash the raw action ``[B, N, 2]`` into the command held for all substeps."""
        raise NotImplementedError

    def velocity(self, cmd, vel, heading, speed) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """One substep: returns (velocity ``[B, N, 2]``, heading ``[B, N]``, speed ``[B, N]``)."""
        raise NotImplementedError


class CartVel(Dynamics):
    """Holonomic velocity: v = v_max * radial_tanh(a); the agent faces v."""

    name = "cart_vel"

    def command(self, action):
        return V_MAX * radial_tanh(action)

    def velocity(self, cmd, vel, heading, speed):
        return cmd, heading, speed


class CartAcc(Dynamics):
    """Holonomic acceleration with linear damping: v += (a_max u - lambda v) h."""

    name = "cart_acc"
    carries_velocity = True

    def command(self, action):
        return A_MAX * radial_tanh(action)

    def velocity(self, cmd, vel, heading, speed):
        return vel + (cmd - DAMPING * vel) * H, heading, speed


class PolarVel(Dynamics):
    """Nonholonomic: turn tanh(a0) degrees per substep, speed v_max * max(tanh(a1), 0)."""

    name = "polar_vel"
    polar = True

    def command(self, action):
        t = torch.tanh(action)
        return torch.stack([t[..., 0] * TURN_PER_SUBSTEP, V_MAX * t[..., 1].clamp_min(0)], -1)

    def velocity(self, cmd, vel, heading, speed):
        heading = heading + cmd[..., 0]
        return cmd[..., 1:] * unit(heading), heading, speed


class PolarAcc(Dynamics):
    """Polar acceleration: turn as polar_vel; s <- max(0, s + (a_max tanh(a1) - lambda s) h)."""

    name = "polar_acc"
    carries_velocity = True
    polar = True

    def command(self, action):
        t = torch.tanh(action)
        return torch.stack([t[..., 0] * TURN_PER_SUBSTEP, A_MAX * t[..., 1]], -1)

    def velocity(self, cmd, vel, heading, speed):
        heading = heading + cmd[..., 0]
        speed = (speed + (cmd[..., 1] - DAMPING * speed) * H).clamp_min(0)
        return speed[..., None] * unit(heading), heading, speed


DYNAMICS: dict[str, type[Dynamics]] = {d.name: d for d in (CartVel, CartAcc, PolarVel, PolarAcc)}


def make_dynamics(name: str) -> Dynamics:
    check_choice("dynamics", name, DYNAMICS)
    return DYNAMICS[name]()
