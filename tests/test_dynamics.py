"""Hand-worked checks of the four action models (SPEC section 3) and the energy metric."""

import math

import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st

from crowdexp.sim.dynamics import dynamics_names, radial_tanh
from crowdexp.sim.env import CrowdEnv
from crowdexp.sim.scenarios import FixedLayout


def lone_env(dynamics, start=(0.0, 0.0), goal=(9.0, 9.0), heading=0.0, b=1):
    scen = FixedLayout([start], [goal], heading=[heading])
    env = CrowdEnv(scen, dynamics, num_envs=b)
    env.reset(0)
    return env


def test_radial_tanh_keeps_direction_and_bounds_norm():
    a = torch.tensor([[3.0, 4.0], [0.0, 0.0]])
    u = radial_tanh(a)
    # |a| = 5 -> |u| = tanh(5) = 0.99991, direction (0.6, 0.8)
    assert torch.allclose(u[0], torch.tensor([0.6, 0.8]) * math.tanh(5.0))
    assert torch.equal(u[1], torch.zeros(2))


def test_lone_walk_energy_matches_whittle():
    # 8 m at 1.33 m/s: t = 6.015 s, E = (2.23 + 1.26 * 1.33^2) * 6.015 = 4.4588 * 6.015 = 26.82
    # J/kg.
    # The goal square is entered 0.375 + 0.2 m before its centre, so the goal sits 8.575 m away.
    env = lone_env("cart_vel", start=(-4.0, 0.0), goal=(4.575, 0.0))
    action = torch.tensor([[[math.atanh(1.33 / 2), 0.0]]])  # v = 2 tanh(|a|) = 1.33 m/s
    for _ in range(200):
        _, _, done, _ = env.step(action)
        if done.all():
            break
    m = env.metrics()
    assert m["success_rate"].item() == 1.0
    assert m["energy"].item() == pytest.approx(26.82, abs=0.05)
    assert m["energy_lower_bound"].item() == pytest.approx(26.82, abs=0.01)
    assert m["path_length"].item() == pytest.approx(8.0, abs=0.01)
    assert m["time_to_goal"].item() == pytest.approx(8.0 / 1.33, abs=1 / 120)


@pytest.mark.parametrize("dynamics", dynamics_names())
def test_terminal_speed_is_reached_and_held(dynamics):
    env = lone_env(dynamics, start=(-9.0, 0.0), goal=(9.5, 9.5))
    action = torch.tensor([[[0.0, 20.0]]]) if "polar" in dynamics else torch.tensor([[[20.0, 0.0]]])
    speeds = []
    for _ in range(36):  # 3 s
        env.step(action)
        speeds.append(env.state.vel.norm(dim=-1).item())
    # acceleration models: v(t) = 2 (1 - exp(-2.5 t)) -> 99.9 % of 2 m/s after 3 s
    assert speeds[-1] == pytest.approx(2.0, abs=2e-3)
    assert max(speeds) <= 2.0 + 1e-4
    if dynamics.endswith("vel"):
        assert speeds[0] == pytest.approx(2.0, abs=1e-4)  # velocity models reach it at once
    else:
        # after one decision (10 substeps): v = 2 (1 - (1 - 2.5 h)^10) = 0.3797 m/s; velocity is
        # measured from float32 positions near x = -9, so allow ~1e-6 m / h = 1.2e-4 m/s roundoff
        assert speeds[0] == pytest.approx(2 * (1 - (1 - 2.5 / 120) ** 10), abs=5e-4)


@pytest.mark.parametrize("dynamics", ["polar_vel", "polar_acc"])
@settings(max_examples=20, deadline=None)
@given(seed=st.integers(0, 10_000))
def test_polar_turn_rate_and_no_reverse(dynamics, seed):
    g = torch.Generator().manual_seed(seed)
    env = lone_env(dynamics, b=4)
    for _ in range(12):
        before = env.state.heading.clone()
        pos0 = env.state.pos.clone()
        env.step(3 * torch.randn(4, 1, 2, generator=g))
        turn = torch.remainder(env.state.heading - before + math.pi, 2 * math.pi) - math.pi
        assert turn.abs().max().item() <= math.radians(10.0) + 1e-5
        # the displacement never points backwards relative to the (old or new) heading
        step = env.state.pos - pos0
        fwd = torch.stack([before.cos(), before.sin()], -1)
        assert ((step * fwd).sum(-1) >= -1e-6).all()


def test_polar_vel_turns_one_degree_per_substep():
    env = lone_env("polar_vel")
    env.step(torch.tensor([[[50.0, -5.0]]]))  # tanh(50) = 1: +10 degrees, tanh(-5) < 0: no motion
    assert env.state.heading.item() == pytest.approx(math.radians(10.0), abs=1e-6)
    assert torch.allclose(env.state.pos, torch.zeros(1, 1, 2))


def test_cart_models_face_their_velocity():
    env = lone_env("cart_vel")
    env.step(torch.tensor([[[0.0, 3.0]]]))
    assert env.state.heading.item() == pytest.approx(math.pi / 2, abs=1e-5)
