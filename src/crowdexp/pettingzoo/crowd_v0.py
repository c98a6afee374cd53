"""Versioned PettingZoo entry point of the crowd simulator (PettingZoo's naming convention).

    from crowdexp.pettingzoo import crowd_v0

    par = crowd_v0.parallel_env(scenario="circle12", dynamics="polar_vel", max_steps=200)
    aec = crowd_v0.env(scenario="circle12")  # the AEC form, through PettingZoo's conversion

Keyword arguments are those of :class:`crowdexp.pettingzoo.env.CrowdParallelEnv`
(``scenario`` a preset name or a Scenario, ``dynamics``, ``perception``, ``frame``,
``reward``, ``max_steps``, ``seed``, ``render_mode``). The version suffix changes when the
observations, actions, rewards or episode rules change in a way that makes old results
incomparable.
"""

from __future__ import annotations

from pettingzoo import AECEnv
from pettingzoo.utils.conversions import parallel_to_aec

from crowdexp.pettingzoo.env import CrowdParallelEnv

raw_env = CrowdParallelEnv  # the unwrapped class


def parallel_env(**kwargs) -> CrowdParallelEnv:
    """The parallel environment: every live agent acts at every step."""
    return CrowdParallelEnv(**kwargs)


def env(**kwargs) -> AECEnv:
    """The AEC environment (agents act in turn), from :func:`parallel_env` by PettingZoo's own
    ``parallel_to_aec`` (which adds the order-enforcing wrapper)."""
    return parallel_to_aec(parallel_env(**kwargs))
