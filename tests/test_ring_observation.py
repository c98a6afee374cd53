"""What a trained policy observes in the fundamental-diagram ring (issue 43: the demo policy walks
the ring the wrong way round). The ring hands every agent a goal 3 m ahead counter-clockwise after
each decision, and :func:`crowdexp.analysis.pedestrian.validation.ring_episode` recomputes the
goal part of the observation by hand: these tests hold that recomputation to the observer's own,
and the goal to straight ahead in the egocentric frame, so a backwards walk there is the policy's
choice, not a wrong observation (the measured speed's sign: ``test_validation.py``)."""

import math

import torch

from crowdexp.sim.env import CrowdEnv
from crowdexp.sim.observations import POS_SCALE, AgentsConfig, proprioception
from crowdexp.sim.validation_scenarios import Ring


def _ring_env(frame: str) -> tuple[Ring, CrowdEnv]:
    ring = Ring(1.0)
    env = CrowdEnv(ring, "cart_vel", 1, perception=AgentsConfig(), frame=frame, max_steps=20,
                   seed=3)  # fmt: skip
    return ring, env


def test_the_ring_goal_is_straight_ahead_in_the_egocentric_observation():
    ring, env = _ring_env("egocentric")
    obs = env.reset(3)
    ring.move_goals(env.state)
    obs = env.observer.observe(env.state)
    offset = obs["self"][0, :, 4:6] * POS_SCALE  # R_phi (g - p) [N, 2], the agent facing +x
    turn = torch.asin(1.33 / 12 / (2 * env.state.pos[0].norm(dim=-1)))  # inward, see ring_goals
    # ahead, and a little to the left (y > 0): inwards for a counter-clockwise walker
    want = torch.stack([ring.GOAL_LEAD * turn.cos(), ring.GOAL_LEAD * turn.sin()], -1)
    assert torch.allclose(offset, want, atol=1e-4)  # at the start every agent faces the tangent
    assert (offset[:, 0] > 0.99 * ring.GOAL_LEAD).all() and math.isclose(ring.GOAL_LEAD, 3.0)


def test_the_ring_episodes_recomputed_goal_observation_is_the_observers_own():
    for frame in ("egocentric", "relative", "absolute"):
        ring, env = _ring_env(frame)
        env.reset(3)
        g = torch.Generator().manual_seed(0)
        for _ in range(5):  # some steps, so that headings and velocities are the walk's own
            obs, _, _, _ = env.step(torch.randn(1, ring.n_agents, 2, generator=g))
            ring.move_goals(env.state)
            s = env.state
            mine = proprioception(env.observer.frame, s.pos, s.heading, s.vel, s.goal,
                                  env.world_half)  # fmt: skip
            assert torch.allclose(mine, env.observer.observe(s)["self"], atol=1e-6), frame
