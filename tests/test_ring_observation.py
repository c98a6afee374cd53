"""Why the demo policy walks the fundamental-diagram ring the wrong way round (issue 43).

The ring hands every agent a goal 3 m ahead counter-clockwise after each decision, and
:func:`crowdexp.analysis.pedestrian.validation.ring_walk` recomputes the goal part of the
observation by hand. The chain from the ring's goals to the measured speed is right: the
recomputation is the observer's own, the goal is straight ahead in the egocentric frame, and a
policy that walks towards the goal it observes is measured walking forwards at its own speed, in
every frame. The cause is the policy: trained on circle6, where every goal is the antipode of the
start, it walks a clockwise roundabout computed from where it is and barely reads its goal; fed
the mirror image of the ring (goals clockwise) it walks forwards at about its free speed.
"""

import math

import numpy as np
import pytest
import torch

from crowdexp.analysis.pedestrian.measures import SPEED_FRAMES, ring_measures
from crowdexp.analysis.pedestrian.validation import (
    check_policy,
    make_driver,
    ring_geometry,
    ring_walk,
)
from crowdexp.sim.dynamics import V_MAX
from crowdexp.sim.env import CrowdEnv
from crowdexp.sim.observations import POS_SCALE, AgentsConfig, proprioception
from crowdexp.sim.scenarios import make_scenario
from crowdexp.sim.validation_scenarios import Ring
from crowdexp.sim.world import DT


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


# ------------------------------------------------------------------ the cause: the policy itself
WARMUP, MEASURE = 5.0, 10.0  # [s] of the ring walk: a short fundamental-diagram run


def _ring_speed(env, policy, ring: Ring, seed: int = 0) -> float:
    """The fundamental diagram's mean speed along the ring [m/s] (PedPy, counter-clockwise
    positive) of a short walk of ``ring`` driven by ``policy``."""
    steps = math.ceil((WARMUP + MEASURE) / DT) + SPEED_FRAMES
    traj = ring_walk(env, policy, ring, steps, seed)
    pieces, outer, inner = ring_geometry(ring)
    return ring_measures(traj, pieces, outer, inner, (WARMUP, WARMUP + MEASURE))["speed"]


def _goal_offset(frame: str, me: torch.Tensor) -> torch.Tensor:
    """The world-frame goal offset g - p [m] ``[B, N, 2]`` read back from proprioception ``me``
    ``[B, N, 8]`` (:func:`proprioception`'s layout in each frame)."""
    if frame == "absolute":  # p / W, g / W, heading, v
        return (me[..., 2:4] - me[..., 0:2]) * POS_SCALE
    if frame == "relative":  # p / W, heading, (g - p) / W, v
        return me[..., 4:6] * POS_SCALE
    ahead = torch.view_as_complex(me[..., 4:6].contiguous())  # R_phi (g - p) / W
    facing = torch.view_as_complex(me[..., 2:4].contiguous())  # exp(i phi)
    return torch.view_as_real(ahead * facing) * POS_SCALE


@pytest.mark.parametrize("frame", ["egocentric", "relative", "absolute"])
def test_a_policy_that_walks_to_its_observed_goal_is_measured_walking_forwards(frame):
    """cart_vel towards the goal read from the observation alone, at 1.2 m/s: the ring, its
    observation and the measurement together give +1.2 m/s, within the crowd's jostling."""
    ring, env = _ring_env(frame)
    speed = 1.2

    def follower(obs):
        way = _goal_offset(frame, obs["self"])
        u = way / way.norm(dim=-1, keepdim=True) * (speed / V_MAX)  # radial tanh of a is u
        return u / u.norm(dim=-1, keepdim=True) * torch.atanh(u.norm(dim=-1, keepdim=True))

    assert 1.1 < _ring_speed(env, follower, ring) < 1.25


def _demo() -> str:
    return check_policy("circle6_demo")  # the shipped policy's directory


def _alone(env, obs, pos, heading, goal) -> dict:
    """The egocentric agent observation of agents standing still at ``pos [1, N, 2]`` facing
    ``heading [1, N]`` with goals ``goal [1, N, 2]``, each seeing no neighbour (``obs``: an
    observation of ``env`` for the shapes)."""
    me = proprioception("egocentric", pos, heading, torch.zeros_like(pos), goal, env.world_half)
    return {"self": me, "neighbours": torch.zeros_like(obs["neighbours"]),
            "neighbour_mask": torch.zeros_like(obs["neighbour_mask"])}  # fmt: skip


def test_the_demo_policy_barely_reads_its_goal_and_turns_clockwise():
    """Alone at (4, 0) m facing +y (counter-clockwise), still: whichever way its goal 3 m away
    lies, the demo walks within a 45 degree fan pointing clockwise (-y), where a policy that reads
    its goal would point all round; and on circle6, its training scenario, its crowd circles
    clockwise (negative angular momentum about the centre)."""
    ring = Ring(0.5)
    env, policy = make_driver(_demo(), ring, 10, 0)
    obs = env.reset(0)
    n = ring.n_agents
    pos = torch.tensor([4.0, 0.0]).expand(1, n, 2)
    heading = torch.full((1, n), math.pi / 2)
    way = torch.linspace(0, 2 * math.pi, n + 1)[:-1].unsqueeze(0)  # goal directions [1, N]
    goal = pos + 3.0 * torch.stack([way.cos(), way.sin()], -1)
    with torch.no_grad():
        v = env.dynamics.command(policy(_alone(env, obs, pos, heading, goal)))[0]  # [N, 2] m/s
    direction = torch.atan2(v[:, 1], v[:, 0])
    assert (v[:, 1] < -1.0).all()  # clockwise at more than 1 m/s, even with the goal ahead (+y)
    assert float(direction.max() - direction.min()) < math.radians(45)

    circle6 = make_scenario("circle", n_agents=6, radius=3.0, noise=0.5)
    env6, policy6 = make_driver(_demo(), circle6, 60, 0)
    turning = []
    with torch.no_grad():
        for seed in range(3):
            obs, s = env6.reset(seed), env6.state
            for _ in range(40):
                obs, _, done, _ = env6.step(policy6(obs))
                live = ~done[0]
                spin = s.pos[0, :, 0] * s.vel[0, :, 1] - s.pos[0, :, 1] * s.vel[0, :, 0]
                if live.any():
                    turning.append(float(spin[live].mean()))
    assert sum(x < 0 for x in turning) > 0.9 * len(turning)  # measured: all 120


def _mirrored(policy):
    """``policy`` in the mirror image of the world (y -> -y): it sees the mirrored egocentric
    agent observation (own position, heading, goal offset, velocity and the neighbours' features,
    each a 2-vector with its y negated) and its cart_vel action is mirrored back. The ring's walls
    (48-gons with a corner on +x) are their own mirror image, so this is the policy walking a ring
    whose goals lie clockwise."""
    flip = torch.tensor([1.0, -1.0])

    def mirror(x):  # [..., 2k]: every (x, y) pair mirrored
        return (x.unflatten(-1, (-1, 2)) * flip).flatten(-2)

    def mirrored(obs):
        seen = {"self": mirror(obs["self"]), "neighbours": mirror(obs["neighbours"]),
                "neighbour_mask": obs["neighbour_mask"]}  # fmt: skip
        return policy(seen) * flip

    return mirrored


def test_the_demo_policy_walks_the_mirrored_ring_forwards():
    """The demo in the ring as measured (goals counter-clockwise) and through the mirror (it sees
    its goals clockwise): backwards in the first, forwards at more than 1 m/s in the second, so
    the direction it walks is its own, learnt on circle6, not the ring's."""
    spec = _demo()
    ring = Ring(0.5)
    env, policy = make_driver(spec, ring, 10, 0)
    assert env.observer.frame == "egocentric" and env.dynamics.name == "cart_vel"
    assert set(env.reset(0)) == {"self", "neighbours", "neighbour_mask"}
    backwards = _ring_speed(env, policy, ring)
    forwards = _ring_speed(env, _mirrored(policy), ring)  # in its mirror image, goals clockwise
    assert backwards < -0.3 and forwards > 1.0, (backwards, forwards)


def test_the_ring_walk_counts_contacts_per_substep():
    """Contacts along a ring walk (``fd_run``'s ``contacts_per_agent_s``): none for a crowd that
    stands still where the starts put it (bodies at least 1 cm apart), and at least one per
    substep (10 per decision) for every agent once a crowd pushing outwards at full speed has
    pressed against the outer wall."""
    ring, env = _ring_env("absolute")
    still = ring_walk(env, lambda obs: torch.zeros(1, ring.n_agents, 2), ring, 24, 0)
    assert still["contacts"].shape == (25,) and (still["contacts"] == 0).all()

    def outwards(obs):  # absolute frame: own position / W in obs["self"][..., 0:2]
        p = obs["self"][..., 0:2]
        return 5.0 * p / p.norm(dim=-1, keepdim=True)  # radial tanh(5) ~ full speed

    pushed = ring_walk(env, outwards, ring, 60, 0)["contacts"]
    assert (pushed[1:] >= pushed[:-1]).all()  # a running count
    assert pushed[60] - pushed[36] >= 10 * 24  # the last 2 s: every agent touches every substep


def test_the_ring_walk_scores_a_crowd_with_the_environment_reward_by_hand():
    """The reward along a ring walk (``fd_run``'s ``reward_per_agent_s``): a crowd that stands
    still earns no progress and touches nothing, so each agent pays the comfort term for its
    whole comfort speed, c_v * v_0 = 0.75 * 1.33 per decision, and the urgency term, c_t = 0.005:
    -1.0025 per decision, -12.03 per second; the paid terms sum to the total at every step."""
    ring, env = _ring_env("absolute")
    still = ring_walk(env, lambda obs: torch.zeros(1, ring.n_agents, 2), ring, 24, 0)["reward"]
    assert set(still) == {"total", "goal", "progress", "comfort", "collision", "urgency"}
    assert still["total"][0] == 0 and still["total"].shape == (25,)
    assert still["total"][24] / 24 == pytest.approx(-(0.75 * 1.33 + 0.005), rel=1e-6)
    assert still["comfort"][24] / 24 == pytest.approx(-0.75 * 1.33, rel=1e-6)
    assert still["progress"][24] == pytest.approx(0, abs=1e-6) and still["collision"][24] == 0
    parts = sum(v for name, v in still.items() if name != "total")
    assert np.allclose(parts, still["total"], atol=1e-5)


def test_the_main_policy_turns_towards_its_goal():
    """The main job's shipped policy (circle12, polar_vel) reads its goal, unlike the demo: alone
    and still, at four places and headings, it turns (tanh of its first action) towards the side
    its goal 3 m away lies on, for every goal more than 20 degrees off its heading and off its
    back; and it walks the ring forwards."""
    ring = Ring(0.5)
    env, policy = make_driver(check_policy("circle12_main"), ring, 10, 0)
    assert env.dynamics.name == "polar_vel" and env.observer.frame == "egocentric"
    obs = env.reset(0)
    n = ring.n_agents
    bearing = torch.linspace(-math.pi, math.pi, n + 2)[1:-1]  # goal direction off the heading
    aside = (bearing.abs() > math.radians(20)) & (bearing.abs() < math.radians(160))
    for x, y, facing in [(4, 0, math.pi / 2), (0, 4, math.pi), (-3, -3, 0.3), (1, 2, -2.0)]:
        pos = torch.tensor([float(x), float(y)]).expand(1, n, 2)
        heading = torch.full((1, n), facing)
        way = heading + bearing
        goal = pos + 3.0 * torch.stack([way.cos(), way.sin()], -1)
        with torch.no_grad():
            turn = torch.tanh(
                policy(_alone(env, obs, pos, heading, goal))[0, :, 0]
            )  # + turns left (counter-clockwise)
        assert (torch.sign(turn[aside]) == torch.sign(bearing[aside])).all(), (x, y)
    assert _ring_speed(env, policy, ring) > 1.0  # measured: 1.33 m/s at 0.5 /m^2
