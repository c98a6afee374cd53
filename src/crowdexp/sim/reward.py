"""The 5-term reward (SPEC section 6). The Whittle energy E = e_s + e_w |v|^2 (SPEC section 7)
is integrated over the substeps in :func:`crowdexp.sim.env.advance`."""

from __future__ import annotations

from dataclasses import dataclass

import torch

from crowdexp.errors import ConfigError

TERMS = ("goal", "progress", "comfort", "collision", "urgency", "energy")


@dataclass
class RewardConfig:
    """Coefficients of the per-agent reward; every one is a config override (``reward.c_e=2``)."""

    c_g: float = 10.0  # goal reward, paid once on arrival
    c_p: float = 1.0  # progress: c_p * (d_{t-1} - d_t) [1/m]
    c_v: float = 0.75  # comfort-speed penalty weight
    c_e: float = 1.0  # comfort-speed exponent: -c_v * | |v| - v_0 |^c_e
    c_c: float = 0.05  # penalty per contact per substep
    c_t: float = 0.005  # urgency penalty per decision
    v_0: float = 1.33  # comfort speed [m/s]
    energy: bool = False  # pay -E_t dt per decision instead of the comfort and urgency terms
    e_s: float = 2.23  # Whittle energy: standing rate [J/(kg s)]
    e_w: float = 1.26  # Whittle energy: walking coefficient [J s/(kg m^2)]

    def __post_init__(self):
        for key in ("c_g", "c_p", "c_v", "c_c", "c_t", "v_0", "e_s", "e_w"):
            if getattr(self, key) < 0:
                raise ConfigError(f"reward.{key}={getattr(self, key)} must be >= 0")
        if self.c_e <= 0:
            raise ConfigError(f"reward.c_e={self.c_e} must be > 0")


def reward_terms(
    arrived: torch.Tensor,
    progress: torch.Tensor,
    speed: torch.Tensor,
    contacts: torch.Tensor,
    energy: torch.Tensor,
    live: torch.Tensor,
    cfg: RewardConfig,
) -> tuple[torch.Tensor, dict[str, torch.Tensor]]:
    """Weighted reward and unweighted terms for one decision. All inputs and outputs ``[B, N]``.

    Args:
        arrived: 1 where the agent reached its goal during this decision.
        progress: d_{t-1} - d_t [m].
        speed: speed after physics [m/s].
        contacts: contacts summed over the substeps.
        energy: energy spent during the decision [J/kg].
        live: agents not done before the decision (no reward after arrival).
    Returns:
        reward ``[B, N]`` and the unweighted terms by name (:data:`TERMS`), zero where not live.
    """
    m = live.to(speed.dtype)
    terms = {
        "goal": arrived * m,
        "progress": progress * m,
        "comfort": (speed - cfg.v_0).abs().pow(cfg.c_e) * m,
        "collision": contacts * m,
        "urgency": m,
        "energy": energy * m,
    }
    r = cfg.c_g * terms["goal"] + cfg.c_p * terms["progress"] - cfg.c_c * terms["collision"]
    if cfg.energy:
        r = r - terms["energy"]
    else:
        r = r - cfg.c_v * terms["comfort"] - cfg.c_t * terms["urgency"]
    return r, terms
