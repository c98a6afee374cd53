"""Collision-free speed model: hand-worked speed-headway and direction cases, the two
neighbour searches, and the model as a policy in the simulator."""

import math

import pytest
import torch

from crowdexp.baselines.cfsm import AGENT_LENGTH, cfsm_velocity, headway_speed
from crowdexp.baselines.evaluate import baseline_policy, policy_config
from crowdexp.runs.train import evaluate_policy
from crowdexp.sim.dynamics import radial_tanh
from crowdexp.sim.env import CrowdEnv
from crowdexp.sim.scenarios import FixedLayout
from crowdexp.sim.world import V_MAX

V0 = 1.33


def _v(pos, goal, segments=None, time_gap=1.0, length=None):
    pos = torch.tensor(pos, dtype=torch.float64)[None]
    goal = torch.tensor(goal, dtype=torch.float64)[None]
    n = pos.shape[1]
    seg = None if segments is None else torch.tensor(segments, dtype=torch.float64)
    heading = torch.zeros(1, n, dtype=torch.float64)
    live = torch.ones(1, n, dtype=torch.bool)
    return cfsm_velocity(pos, goal, heading, live, seg, None, 0.2, V0, time_gap, length=length)[0]


@pytest.mark.parametrize(
    "centre_distance, speed",
    [(0.3, 0.0), (0.4, 0.0), (0.9, 0.5), (1.5, 1.1), (1.73, 1.33), (2.5, 1.33)],
)
def test_speed_against_headway(centre_distance, speed):
    # V = min(v0, max(0, (s - l) / T)), l = 2 r = 0.4 m, T = 1 s, v0 = 1.33 m/s
    assert float(headway_speed(torch.tensor(centre_distance - 0.4), V0)) == pytest.approx(speed)


def test_follower_walks_at_gap_over_time_gap():
    # leader 1 m ahead on the follower's line: the repulsion -8 exp((0.4 - 1) / 0.1) (1, 0) only
    # shortens e0 = (1, 0), the direction stays +x; gap 1 - 0.4 = 0.6 m -> 0.6 m/s (T = 1 s),
    # 1.2 m/s (T = 0.5 s). The leader sees nobody ahead: v0.
    v = _v([(0.0, 0.0), (1.0, 0.0)], [(9.0, 0.0), (9.0, 0.0)])
    assert v[0].tolist() == pytest.approx([0.6, 0.0], abs=1e-12)
    assert v[1].tolist() == pytest.approx([V0, 0.0], abs=1e-12)
    v = _v([(0.0, 0.0), (1.0, 0.0)], [(9.0, 0.0), (9.0, 0.0)], time_gap=0.5)
    assert v[0].tolist() == pytest.approx([1.2, 0.0], abs=1e-12)


def test_direction_rule_beside_a_neighbour():
    # neighbour at (0, 0.5): R = -8 exp((0.4 - 0.5) / 0.1) (0, 1) = (0, -8 / e) = (0, -2.943036);
    # e = (1, -2.943036) / 3.108289 = (0.321720, -0.946835); the neighbour is not ahead along e
    # (e . (0, 0.5) < 0), so the speed is v0: v = 1.33 e = (0.427888, -1.259290)
    v = _v([(0.0, 0.0), (0.0, 0.5)], [(9.0, 0.0), (9.0, 0.5)])
    assert v[0].tolist() == pytest.approx([0.427888, -1.259290], abs=1e-6)
    assert v[1].tolist() == pytest.approx([0.427888, 1.259290], abs=1e-6)  # mirror image


def test_headway_counts_only_the_corridor_ahead():
    # a neighbour 1 m ahead and 0.35 m aside is in the corridor |e_perp . d| <= 0.4 m: gap
    # sqrt(1 + 0.35^2) - 0.4 = 0.659464 m -> that speed; 0.45 m aside it is not: v0
    v = _v([(0.0, 0.0), (1.0, 0.35)], [(9.0, 0.0), (9.0, 0.35)])
    assert float(v[0].norm()) == pytest.approx(math.hypot(1, 0.35) - 0.4, abs=1e-9)
    v = _v([(0.0, 0.0), (1.0, 0.45)], [(9.0, 0.0), (9.0, 0.45)])
    assert float(v[0].norm()) == pytest.approx(V0, abs=1e-9)
    # behind does not count either
    v = _v([(0.0, 0.0), (-0.6, 0.0)], [(9.0, 0.0), (9.0, 0.0)])
    assert float(v[0].norm()) == pytest.approx(V0, abs=1e-9)


def test_paper_length_sets_the_gap_and_the_corridor():
    # l = 0.3 m (Tordeux et al. 2016), bodies of radius 0.2 m (walls, pillars). A leader d m
    # ahead: repulsion 8 exp((0.3 - d) / 0.1) < 1 only shortens e0 = (1, 0) for d > 0.51 m, the
    # gap is d - 0.3: 0.7 m -> 0.4 m/s, 1.0 m -> 0.7 m/s, 1.5 m -> 1.2 m/s, 2.0 m -> v0 (with
    # JuPedSim's l = 2 r = 0.4 m: 0.3, 0.6, 1.1, 1.33)
    assert AGENT_LENGTH == 0.3
    for d, speed in [(0.7, 0.4), (1.0, 0.7), (1.5, 1.2), (2.0, V0)]:
        v = _v([(0.0, 0.0), (d, 0.0)], [(9.0, 0.0), (9.0, 0.0)], length=AGENT_LENGTH)
        assert v[0].tolist() == pytest.approx([speed, 0.0], abs=1e-12)
    # the corridor is |e_perp . d| <= l = 0.3 m: 0.25 m aside counts (gap sqrt(1 + 0.25^2) - 0.3
    # = 0.730776 m), 0.35 m aside does not (it does with l = 0.4 m: test above)
    v = _v([(0.0, 0.0), (1.0, 0.25)], [(9.0, 0.0), (9.0, 0.25)], length=AGENT_LENGTH)
    assert float(v[0].norm()) == pytest.approx(math.hypot(1, 0.25) - 0.3, abs=1e-9)
    v = _v([(0.0, 0.0), (1.0, 0.35)], [(9.0, 0.0), (9.0, 0.35)], length=AGENT_LENGTH)
    assert float(v[0].norm()) == pytest.approx(V0, abs=1e-9)
    # direction: neighbour at (0, 0.5): R = -8 exp((0.3 - 0.5) / 0.1) (0, 1) = (0, -1.082682);
    # e = (1, -1.082682) / 1.473839 = (0.678500, -0.734600), not ahead: v = 1.33 e
    v = _v([(0.0, 0.0), (0.0, 0.5)], [(9.0, 0.0), (9.0, 0.5)], length=AGENT_LENGTH)
    assert v[0].tolist() == pytest.approx([0.902405, -0.977018], abs=1e-6)


def test_cfsm_policy_uses_the_paper_length():
    # in the simulator: a follower 1 m behind its leader, both walking +x, is commanded
    # (1 - 0.3) / 1 s = 0.7 m/s (0.6 m/s with l = 0.4 m); the leader v0 = 1.33 m/s
    env = CrowdEnv(FixedLayout([(-3.0, 0.0), (-2.0, 0.0)], [(6.0, 0.0), (6.0, 0.0)]), "cart_vel")
    obs = env.reset(0)
    v = V_MAX * radial_tanh(baseline_policy(policy_config("cfsm"), env)(obs))[0]
    assert v[0].tolist() == pytest.approx([0.7, 0.0], abs=1e-5)
    assert v[1].tolist() == pytest.approx([V0, 0.0], abs=1e-5)


def test_wall_repulsion_turns_away_from_the_wall():
    # wall y = 0, agent 0.22 m from it: R_w = -5 exp((0.2 - 0.22) / 0.02) (0, -1) = (0, 5 / e)
    # = (0, 1.839397); e = (1, 1.839397) / 2.093653 = (0.477634, 0.878559); v = 1.33 e
    v = _v([(0.0, 0.22)], [(9.0, 0.22)], segments=[(-5.0, 0.0, 5.0, 0.0)])
    assert v[0].tolist() == pytest.approx([0.635253, 1.168483], abs=1e-6)


def test_cell_lists_give_the_dense_velocities():
    g = torch.Generator().manual_seed(3)
    pos = torch.rand(2, 400, 2, generator=g) * 12 - 6  # some pairs overlap: speeds 0 too
    goal = torch.rand(2, 400, 2, generator=g) * 12 - 6
    heading = torch.zeros(2, 400)
    live = torch.rand(2, 400, generator=g) > 0.1
    seg = torch.tensor([[-7.0, -7.0, 7.0, -7.0]])
    dense = cfsm_velocity(pos, goal, heading, live, seg, None, 0.2, grid=False)
    cells = cfsm_velocity(pos, goal, heading, live, seg, None, 0.2, grid=True)
    assert torch.allclose(dense, cells, atol=1e-5)
    assert (dense[~live] == 0).all() and float(dense.norm(dim=-1).max()) <= V0 + 1e-6


def test_cfsm_policy_head_on_pair_and_determinism():
    env = CrowdEnv(FixedLayout([(-3.0, 0.05), (3.0, -0.05)], [(3.0, 0.0), (-3.0, 0.0)]),
                   "cart_vel", max_steps=120)  # fmt: skip
    a = evaluate_policy(env, baseline_policy(policy_config("cfsm"), env), episodes=1)
    b = evaluate_policy(env, baseline_policy(policy_config("cfsm"), env), episodes=1)
    assert a == b and a["success_rate"] == 1.0
