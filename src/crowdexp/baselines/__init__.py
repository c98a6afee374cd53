"""Classical crowd baselines: ORCA, the social force model and the collision-free speed model,
batched ``[B, N]`` in torch.

All return velocities; :func:`velocity_to_cart_vel_action` turns them into actions of the
``cart_vel`` dynamics so that a baseline can drive the simulator like a policy.
"""

from __future__ import annotations

import torch

from crowdexp.baselines.cfsm import cfsm_velocity
from crowdexp.baselines.orca import orca_velocity, preferred_velocity
from crowdexp.baselines.social_force import social_force_velocity

__all__ = [
    "cfsm_velocity",
    "orca_velocity",
    "preferred_velocity",
    "social_force_velocity",
    "velocity_to_cart_vel_action",
]


def velocity_to_cart_vel_action(v: torch.Tensor, v_max: float = 2.0) -> torch.Tensor:
    """Invert the ``cart_vel`` squashing ``velocity = v_max * a / |a| * tanh(|a|)``.

    ``u = v / v_max``, ``a = u / |u| * atanh(min(|u|, 1 - 1e-6))``; zero stays zero, speeds at or
    above ``v_max`` map to the largest finite action (about 7.25 in norm).

    Args:
        v: ``[B, N, 2]`` velocities [m/s].
        v_max: the dynamics' maximum speed [m/s].
    Returns:
        ``[B, N, 2]`` unbounded actions.
    """
    u = v / v_max
    norm = u.norm(dim=-1, keepdim=True)
    scale = torch.atanh(norm.clamp(max=1 - 1e-6)) / norm.clamp_min(torch.finfo(u.dtype).tiny)
    return torch.where(norm > 0, u * scale, torch.zeros_like(u))
