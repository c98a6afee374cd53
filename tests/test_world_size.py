"""The world size is a scenario parameter: physics, observations, pictures, baselines honour it."""

import math

import numpy as np
import pytest
import torch

from crowdexp.baselines.evaluate import baseline_policy, policy_config
from crowdexp.compose import compose_run
from crowdexp.config import build_env
from crowdexp.errors import ConfigError
from crowdexp.sim.env import CrowdEnv
from crowdexp.sim.record import record_episode
from crowdexp.sim.scenarios import FixedLayout, make_scenario
from crowdexp.sim.world import RADIUS
from crowdexp.viz.scene import save_trajectory_png, show_state


def test_default_world_is_the_20m_arena():
    sc = make_scenario("circle12")
    assert sc.world_half == 10.0
    env = CrowdEnv(sc)
    assert env.segments[:4].abs().max() == 10.0


def test_agent_stops_at_the_wall_of_a_larger_world():
    # one cart_vel agent pushed along +x at 2 m/s for 12 s from x = 0: it reaches the wall at
    # x = 25 - r = 24.8 (24 m of walking), and never beyond
    sc = FixedLayout([[0.0, 0.0]], [[-20.0, 0.0]], world_half=25.0)
    env = CrowdEnv(sc, "cart_vel", max_steps=150)
    env.reset(0)
    for _ in range(150):
        env.step(torch.tensor([[[20.0, 0.0]]]))
    assert env.state.pos[0, 0, 0].item() == pytest.approx(25.0 - RADIUS, abs=1e-3)


def test_corridor_and_crossway_span_the_world():
    cor = make_scenario("corridor", n_agents=20, world_half=30.0)
    assert {tuple(b) for b in cor.boxes().tolist()} == {(-30, 2, 30, 30), (-30, -30, 30, -2)}
    lay = cor.sample(2, torch.Generator().manual_seed(0))
    assert (lay.start[:, :10, 0] <= -26).all() and (lay.goal[:, :10, 0] == 30).all()
    cross = make_scenario("crossway", n_agents=20, world_half=30.0)
    assert (cross.boxes().abs() <= 30).all() and cross.boxes().abs().max() == 30
    # a circle of radius 15 m fits a 60 m world, not the 20 m arena
    make_scenario("circle", n_agents=100, radius=15.0, world_half=30.0)
    with pytest.raises(ConfigError, match="does not fit"):
        make_scenario("circle", n_agents=100, radius=15.0)


def test_world_half_from_the_command_line():
    cfg = compose_run(["scenario=random20", "scenario.world_half=30", "scenario.half_size=25"])
    env = build_env(cfg, num_envs=1)
    assert env.world_half == 30.0
    env.reset(0)
    assert env.state.pos.abs().max() > 10  # starts spread over [-25, 25]^2
    with pytest.raises(ConfigError, match="world_half"):
        compose_run(["scenario.world_half=0.5"])


@pytest.mark.parametrize("frame", ["absolute", "relative", "egocentric"])
def test_positions_scale_with_the_world_offsets_do_not(frame):
    # one agent at (20, 0) heading +x, goal at (25, 0), in a world of half size 40:
    # position / 40 = 0.5; the goal offset (5, 0) / 10 = 0.5 in both relative frames
    sc = FixedLayout([[20.0, 0.0], [22.0, 0.0]], [[25.0, 0.0], [0.0, 0.0]], world_half=40.0)
    env = CrowdEnv(sc, frame=frame)
    obs = env.reset(0)
    me = obs["self"][0, 0]
    assert me[0].item() == pytest.approx(0.5)
    if frame == "absolute":
        assert me[2].item() == pytest.approx(25 / 40)  # goal / world_half
        assert obs["neighbours"][0, 0, 0, 0].item() == pytest.approx(22 / 40)
    else:
        assert me[4].item() == pytest.approx(0.5)  # goal offset / 10
        assert obs["neighbours"][0, 0, 0, 0].item() == pytest.approx(0.2)  # 2 m / 10


def test_rays_see_free_walls_and_baselines_avoid_them(tmp_path):
    # a wall segment across x = 3 between the agent and its goal at (6, 0)
    wall = [[3.0, -1.0, 3.0, 1.0]]
    sc = FixedLayout([[0.0, 0.0]], [[6.0, 0.0]], walls=wall, world_half=12.0)
    env = CrowdEnv(sc, "cart_vel", perception="rays")
    obs = env.reset(0)
    rays = obs["rays"][0, 0].view(4, 21, 2)[0]
    # the middle ray (along +x) hits the wall at 3 m of 4: feature 1 - 3/4 = 0.25
    assert rays[10, 0].item() == 1.0 and rays[10, 1].item() == pytest.approx(0.25, abs=1e-5)
    policy = baseline_policy(policy_config("orca"), env)
    traj = record_episode(env, policy, seed=0)
    assert float(traj["world_half"]) == 12.0 and traj["walls"].shape == (1, 4)
    # nobody crosses the wall: the path stays left of x = 3 - r while |y| < 1
    inside = np.abs(traj["pos"][:, 0, 1]) < 1.0
    assert (traj["pos"][inside, 0, 0] <= 3.0 - RADIUS + 1e-3).all()
    assert save_trajectory_png(traj, tmp_path / "t.png").stat().st_size > 0
    assert show_state(env, tmp_path / "s.png").stat().st_size > 0


def test_heading_is_not_affected_by_world_size():
    sc = FixedLayout([[0.0, 0.0]], [[5.0, 5.0]], heading=[math.pi / 4], world_half=50.0)
    env = CrowdEnv(sc)
    obs = env.reset(0)
    assert obs["self"][0, 0, 2].item() == pytest.approx(math.cos(math.pi / 4))
