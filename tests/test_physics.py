"""Contacts and invariants of the physics (SPEC section 4), hand-worked and property-based."""

import math

import pytest
import torch
from hypothesis import HealthCheck, example, given, settings
from hypothesis import strategies as st

from crowdexp.sim.env import CrowdEnv
from crowdexp.sim.scenarios import FixedLayout, make_scenario, preset_names
from crowdexp.sim.world import ARENA_HALF, RADIUS

# [m] largest overlap allowed after a decision. Random walks stay within ~2 mm; a crush (the
# whole crowd driven at full speed into a corner, `bias` below) compresses by up to ~1 cm even
# with 20 Jacobi rounds (docs/physics.md).
OVERLAP_TOL = 0.005
CRUSH_TOL = 0.015
# into a pillar, pressed by the agents behind without a common drift: the default 20 Jacobi
# rounds of the contact projection leave up to 5.7 mm (random20, cart_vel, seed 15; 1.9 mm with
# max_contact_rounds=40), found by a random search in CI; more rounds would move every number
PILLAR_TOL = 0.008


def min_pair_gap(pos, live):
    """Smallest centre distance minus 2r over live pairs, per batch -> float."""
    d = torch.cdist(pos, pos)
    ok = live[:, :, None] & live[:, None, :]
    ok &= ~torch.eye(pos.shape[1], dtype=torch.bool)
    return (d[ok] - 2 * RADIUS).min().item() if ok.any() else math.inf


def inside_box(pos, boxes, margin):
    """Agents whose centre is closer than ``margin`` to the inside of a block ``[B, N]``."""
    if boxes.shape[0] == 0:
        return torch.zeros(pos.shape[:2], dtype=torch.bool)
    x, y = pos[..., 0, None], pos[..., 1, None]
    x0, y0, x1, y1 = boxes.unbind(-1)
    return ((x > x0 - margin) & (x < x1 + margin) & (y > y0 - margin) & (y < y1 + margin)).any(-1)


def test_head_on_pair_never_overlaps_and_counts_contacts():
    # two agents 1 m apart walk into each other at 2 m/s
    env = CrowdEnv(FixedLayout([(-0.5, 0.0), (0.5, 0.0)], [(5.0, 0.0), (-5.0, 0.0)]), "cart_vel")
    env.reset(0)
    act = torch.tensor([[[10.0, 0.0], [-10.0, 0.0]]])
    total = 0.0
    for _ in range(6):
        _, _, _, info = env.step(act)
        total += info["terms"]["collision"].sum().item()
        assert min_pair_gap(env.state.pos, ~env.state.done) > -OVERLAP_TOL
    # they meet after (1 - 0.4) / 4 m/s = 0.15 s = 18 substeps and then push every substep
    assert total > 0
    # a pair contact counts once for each of the two agents
    assert total % 2 == 0


def test_agent_pushing_a_wall_registers_one_contact_per_substep():
    env = CrowdEnv(FixedLayout([(9.5, 0.0)], [(-9.0, 5.0)]), "cart_vel")
    env.reset(0)
    act = torch.tensor([[[10.0, 0.0]]])  # 2 m/s into the wall at x = 10
    env.step(act)  # 0.3 m to go at 2 m/s -> touches after 0.15 s, i.e. during decision 2
    env.step(act)
    _, _, _, info = env.step(act)  # fully pressed against the wall: 10 substeps, 10 contacts
    assert info["terms"]["collision"].item() == 10
    assert env.state.pos[0, 0, 0].item() == pytest.approx(ARENA_HALF - RADIUS, abs=1e-4)
    assert env.state.vel[0, 0, 0].abs().item() < 1e-3  # the wall stopped it


def test_corner_pushes_once():
    # pressed diagonally into the arena's corner, the agent rests at (9.8, 9.8): no double push
    env = CrowdEnv(FixedLayout([(9.0, 9.0)], [(-9.0, -9.0)]), "cart_vel")
    env.reset(0)
    for _ in range(12):
        env.step(torch.tensor([[[10.0, 10.0]]]))
    assert torch.allclose(env.state.pos[0, 0], torch.tensor([9.8, 9.8]), atol=1e-4)


def test_pillar_blocks_an_agent():
    env = CrowdEnv(FixedLayout([(-1.0, 0.0)], [(5.0, 0.0)], pillars=[(0.0, 0.0)]), "cart_vel")
    env.reset(0)
    for _ in range(12):
        env.step(torch.tensor([[[10.0, 0.0]]]))
    assert env.state.pos[0, 0, 0].item() == pytest.approx(-2 * RADIUS, abs=1e-4)


def test_done_agents_leave_the_world():
    # agent 0 starts in its goal; agent 1 walks through the place where agent 0 stands
    env = CrowdEnv(FixedLayout([(0.0, 0.0), (-2.0, 0.0)], [(0.0, 0.0), (5.0, 0.0)]), "cart_vel")
    env.reset(0)
    env.step(torch.tensor([[[0.0, 0.0], [10.0, 0.0]]]))
    assert env.state.done[0, 0] and not env.state.done[0, 1]
    frozen = env.state.pos[0, 0].clone()
    contacts = 0.0
    for _ in range(40):  # 2 m/s: 6.4 m to the goal's edge in 3.2 s = 39 decisions
        _, r, _, info = env.step(torch.tensor([[[5.0, 5.0], [10.0, 0.0]]]))
        contacts += info["terms"]["collision"].sum().item()
        assert r[0, 0].item() == 0.0
    assert torch.equal(env.state.pos[0, 0], frozen)
    assert contacts == 0 and env.state.done[0, 1]


SCENARIO_CASES = [
    ("circle6", {}),
    ("circle12", {}),
    ("circle12_r4", {}),
    ("circle30", {}),
    ("corridor50", {}),
    ("crossway50", {}),
    ("random20", {}),
    ("corridor", {"n_agents": 24, "formation": "random"}),
    ("crossway", {"n_agents": 30, "formation": "random"}),
]


@pytest.mark.parametrize("name,params", SCENARIO_CASES)
@pytest.mark.parametrize("dynamics", ["cart_vel", "polar_acc"])
@settings(max_examples=3, deadline=None, derandomize=True,
          suppress_health_check=[HealthCheck.too_slow])  # fmt: skip
@given(seed=st.integers(0, 2**20), bias=st.sampled_from([0.0, -2.0, 2.0]))
@example(seed=36, bias=2.0)  # random20 cart_vel: 5.4 mm into a pillar under the crush
@example(seed=15, bias=0.0)  # random20 cart_vel: 5.7 mm into a pillar without a drift
def test_invariants_under_random_actions(name, params, dynamics, seed, bias):
    env = CrowdEnv(make_scenario(name, **params), dynamics, num_envs=3)
    env.reset(seed)
    boxes = env.boxes
    g = torch.Generator().manual_seed(seed)
    assert min_pair_gap(env.state.pos, ~env.state.done) >= 0.0
    for _ in range(25):
        done_before = env.state.done.clone()
        pos_before = env.state.pos.clone()
        # a common drift makes crowds press into each other and into walls
        act = 2 * torch.randn(3, env.num_agents, 2, generator=g) + bias
        env.step(act)
        pos, live = env.state.pos, ~env.state.done
        tol = OVERLAP_TOL if abs(bias) < 0.5 else CRUSH_TOL  # a crowd pressed together
        assert min_pair_gap(pos, live) > -tol
        assert (pos.abs() <= ARENA_HALF - RADIUS + OVERLAP_TOL).all()
        assert not inside_box(pos, boxes, RADIUS - OVERLAP_TOL)[live].any()
        if env.state.pillars.shape[1]:
            gap = torch.cdist(pos, env.state.pillars) - 2 * RADIUS
            assert gap[live].min() > -max(tol, PILLAR_TOL)  # pressed by the crowd behind
        assert torch.equal(pos[done_before], pos_before[done_before])  # done agents never move


LARGE_CROWDS = {"crowd1000", "crowd10000"}  # stepped and checked in tests/test_spatial.py


def test_every_preset_is_covered():
    assert {c[0] for c in SCENARIO_CASES} >= set(preset_names()) - LARGE_CROWDS
