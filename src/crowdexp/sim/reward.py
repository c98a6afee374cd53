"""The reward (SPEC section 6). The Whittle energy E = e_s + e_w |v|^2 (SPEC section 7) is
integrated over the substeps in :func:`crowdexp.sim.env.advance`.

A reward is a class with a config dataclass, registered in the ``reward`` group: it turns what
one decision did (:class:`Outcome`) into unweighted terms and sums them with signed weights.
:class:`SpecReward` is the 5-term reward of the SPEC (or, with ``energy=true``, the energy
variant); a reward with one more term subclasses it (docs/extending.md).
"""

from __future__ import annotations

from dataclasses import dataclass

import torch

from crowdexp.params import SCALE_MAX, param
from crowdexp.registry import build, option, register
from crowdexp.sim.physics import const
from crowdexp.sim.world import COMFORT_SPEED

TERMS = ("goal", "progress", "comfort", "collision", "urgency", "energy")


@dataclass
class Outcome:
    """What one decision did, per agent ``[B, N]``; ``state`` is the env state after it."""

    arrived: torch.Tensor  # 1 where the agent reached its goal during this decision
    progress: torch.Tensor  # d_{t-1} - d_t [m]
    speed: torch.Tensor  # speed after physics [m/s]
    contacts: torch.Tensor  # contacts summed over the substeps
    energy: torch.Tensor  # energy spent during the decision [J/kg]
    live: torch.Tensor  # agents not done before the decision (no reward after arrival)
    state: object = None  # crowdexp.sim.env.State after the decision


SCALE = dict(ge=0, le=SCALE_MAX)  # a reward scale: bounded so every term stays finite


@dataclass
class RewardConfig:
    """Coefficients of the per-agent reward; every one is a config override (``reward.c_e=2``)."""

    kind: str = param("spec", "the registered reward class")
    c_g: float = param(10.0, "goal reward, paid once on arrival", **SCALE)
    c_p: float = param(1.0, "progress: c_p * (d_{t-1} - d_t) [1/m]", **SCALE)
    c_v: float = param(0.75, "comfort-speed penalty weight", **SCALE)
    c_e: float = param(1.0, "comfort-speed exponent: -c_v * | |v| - v_0 |^c_e", gt=0, le=10)
    c_c: float = param(0.05, "penalty per contact per substep", **SCALE)
    c_t: float = param(0.005, "urgency penalty per decision", **SCALE)
    v_0: float = param(COMFORT_SPEED, "comfort speed [m/s]", ge=0, le=10)
    energy: bool = param(False, "pay -E_t dt per decision instead of the comfort and urgency "
                         "terms")  # fmt: skip
    e_s: float = param(2.23, "Whittle energy: standing rate [J/(kg s)]", **SCALE)
    e_w: float = param(1.26, "Whittle energy: walking coefficient [J s/(kg m^2)]", **SCALE)


@register("reward", "spec", RewardConfig)
class SpecReward:
    """r = c_g goal + c_p progress - c_c collision - (c_v comfort + c_t urgency | energy)."""

    term_names: tuple[str, ...] = TERMS  # every term is logged as total_<name>

    def __init__(self, cfg: RewardConfig):
        self.cfg = cfg
        self.e_s, self.e_w = cfg.e_s, cfg.e_w  # the energy metric's coefficients

    @classmethod
    def from_config(cls, cfg: RewardConfig) -> SpecReward:
        return cls(cfg)

    def terms(self, d: Outcome) -> dict[str, torch.Tensor]:
        """Unweighted terms ``[B, N]`` by name, zero where not live."""
        m = d.live.to(d.speed.dtype)
        comfort = (d.speed - const(self.cfg.v_0, d.speed)).abs()
        if self.cfg.c_e != 1.0:  # (x ** 1 is a copy of x)
            comfort = comfort.pow(self.cfg.c_e)
        # the masked terms in one product [5, B, N]
        goal, progress, comfort, collision, energy = (
            torch.stack([d.arrived, d.progress, comfort, d.contacts, d.energy]) * m
        ).unbind(0)
        return {
            "goal": goal,
            "progress": progress,
            "comfort": comfort,
            "collision": collision,
            "urgency": m,
            "energy": energy,
        }

    def weights(self) -> dict[str, float]:
        """Signed weight of each term in the reward (0: logged, not paid)."""
        c = self.cfg
        paid = {"goal": c.c_g, "progress": c.c_p, "collision": -c.c_c}
        if c.energy:
            return {**paid, "comfort": 0.0, "urgency": 0.0, "energy": -1.0}
        return {**paid, "comfort": -c.c_v, "urgency": -c.c_t, "energy": 0.0}

    def __call__(self, d: Outcome) -> tuple[torch.Tensor, dict[str, torch.Tensor]]:
        """Weighted reward ``[B, N]`` and the unweighted terms."""
        terms = self.terms(d)
        reward = torch.zeros_like(d.speed)
        paid = {name: w for name, w in self.weights().items() if w != 0.0}
        if paid:  # w * term of every paid term in one product [P, B, N], summed in order
            w = const(tuple(paid.values()), reward).view(-1, *[1] * reward.dim())
            for weighted in (torch.stack([terms[name] for name in paid]) * w).unbind(0):
                reward = reward + weighted
        return reward, terms


def make_reward(cfg=None):
    """The reward of a config (default: the SPEC reward), or a reward object as it is."""
    if cfg is None:
        cfg = RewardConfig()
    if hasattr(cfg, "terms") and hasattr(cfg, "weights"):
        return cfg
    option("reward", cfg.kind)
    return build("reward", cfg)
