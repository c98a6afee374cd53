"""Scenario presets (SPEC section 2): geometry, seeding, and clear errors for impossible layouts."""

import math
from pathlib import Path

import pytest
import torch

from crowdexp.errors import ConfigError
from crowdexp.sim.env import CrowdEnv
from crowdexp.sim.scenarios import make_scenario, preset_names, scenarios
from crowdexp.sim.world import RADIUS

CONF = Path(__file__).resolve().parents[1] / "conf"


def sample(name, batch=4, seed=0, **params):
    return make_scenario(name, **params).sample(batch, torch.Generator().manual_seed(seed))


@pytest.mark.parametrize("name", preset_names())
def test_presets_build_without_overlap(name):
    lay = sample(name)
    point_goals = bool((lay.goal_half < 1).all())  # corridor/crossway groups share a goal box
    for pts in (lay.start, lay.goal) if point_goals else (lay.start,):
        d = torch.cdist(pts, pts) + torch.eye(pts.shape[1]) * 1e3
        assert d.min() >= 2 * RADIUS  # no two agents (or goals) overlap
    assert (lay.start.abs() <= make_scenario(name).world_half - RADIUS).all()
    if lay.pillars.shape[1]:
        assert torch.cdist(lay.start, lay.pillars).min() >= 2 * RADIUS
    assert lay.start.shape == (4, make_scenario(name).n_agents, 2)


def test_circle_geometry():
    lay = sample("circle12")
    angle = 2 * math.pi * torch.arange(12) / 12
    ring = 6.0 * torch.stack([angle.cos(), angle.sin()], -1)
    assert ((lay.start - ring).abs() <= 0.5 + 1e-6).all()  # +- 0.5 m noise per axis
    assert ((lay.goal + ring).abs() <= 0.5 + 1e-6).all()  # the antipodal point
    # the initial heading points at the goal
    d = lay.goal - lay.start
    assert torch.allclose(lay.heading, torch.atan2(d[..., 1], d[..., 0]))
    assert torch.allclose(lay.goal_half, torch.tensor(0.375))  # 0.75 m x 0.75 m squares


@pytest.mark.parametrize("formation", ["grid", "random"])
def test_corridor_geometry(formation):
    lay = sample("corridor", n_agents=40, formation=formation)
    a, b = lay.start[:, :20], lay.start[:, 20:]
    assert (a[..., 0] >= -9).all() and (a[..., 0] <= -6).all() and (a[..., 1].abs() <= 1.5).all()
    assert (b[..., 0] >= 6).all() and (b[..., 0] <= 9).all() and (b[..., 1].abs() <= 1.5).all()
    assert (lay.goal[:, :20] == torch.tensor([10.0, 0.0])).all()
    assert (lay.goal[:, 20:] == torch.tensor([-10.0, 0.0])).all()
    assert torch.allclose(lay.goal_half, torch.tensor(2.0))  # 4 m x 4 m goal boxes
    assert torch.allclose(lay.heading[:, :20], torch.tensor(0.0))
    assert torch.allclose(lay.heading[:, 20:], torch.tensor(math.pi))
    boxes = make_scenario("corridor", n_agents=40).boxes()
    assert {tuple(b) for b in boxes.tolist()} == {(-10, 2, 10, 10), (-10, -10, 10, -2)}


def test_corridor_grid_is_regular():
    lay = sample("corridor50")  # 25 per group: 5 x 5 over the 3 m square, 0.75 m apart
    xs = lay.start[0, :25, 0].unique()
    assert torch.allclose(xs, torch.linspace(-9, -6, 5))


def test_crossway_geometry():
    lay = sample("crossway50")
    a, b = lay.start[:, :25], lay.start[:, 25:]
    assert (a[..., 0] <= -6).all() and (a[..., 0] >= -9).all() and (a[..., 1].abs() <= 1.5).all()
    assert (b[..., 1] <= -6).all() and (b[..., 1] >= -9).all() and (b[..., 0].abs() <= 1.5).all()
    assert (lay.goal[:, :25] == torch.tensor([10.0, 0.0])).all()
    assert (lay.goal[:, 25:] == torch.tensor([0.0, 10.0])).all()
    centres = make_scenario("crossway50").boxes().view(-1, 2, 2).mean(1)
    assert {tuple(c) for c in centres.tolist()} == {(6, 6), (-6, 6), (-6, -6), (6, -6)}


def test_random_geometry():
    lay = sample("random20")
    assert lay.pillars.shape == (4, 18, 2)
    assert (lay.start.abs() <= 4).all() and (lay.goal.abs() <= 4).all()
    assert torch.cdist(lay.start, lay.pillars).min() >= 0.5
    assert torch.cdist(lay.goal, lay.pillars).min() >= 0.5


def test_goal_regions_enlarged_by_the_radius():
    env = CrowdEnv(make_scenario("corridor50"))
    env.reset(0)
    assert torch.allclose(env.state.goal_half, torch.tensor(2.0 + RADIUS))


@pytest.mark.parametrize("name", ["circle12", "random20", "corridor"])
def test_seeding(name):
    params = {"n_agents": 20, "formation": "random"} if name == "corridor" else {}
    a, b, c = (sample(name, seed=s, **params) for s in (3, 3, 4))
    assert torch.equal(a.start, b.start) and torch.equal(a.goal, b.goal)
    assert not torch.equal(a.start, c.start)


def test_same_seed_same_trajectories():
    def run(seed):
        env = CrowdEnv(make_scenario("random20"), "cart_acc", num_envs=2)
        env.reset(seed)
        g = torch.Generator().manual_seed(0)
        for _ in range(15):
            env.step(torch.randn(2, 20, 2, generator=g))
        return env.state.pos.clone()

    assert torch.equal(run(1), run(1))
    assert not torch.equal(run(1), run(2))


@pytest.mark.parametrize(
    "name, params, words",
    [
        ("nowhere", {}, ["scenario", "circle", "crossway50"]),
        ("circle", {"n_agents": 0}, ["n_agents"]),
        ("circle", {"n_agents": -3}, ["n_agents"]),
        ("circle", {"n_agents": 12, "radius": -1.0}, ["radius"]),
        ("circle", {"n_agents": 500}, ["does not fit", "at most"]),
        ("corridor", {"n_agents": 200}, ["does not fit"]),
        ("corridor", {"n_agents": 90, "formation": "random"}, ["does not fit", "grid"]),
        ("crossway", {"n_agents": 10, "formation": "hexagonal"}, ["formation", "grid"]),
        ("random", {"n_agents": 400}, ["does not fit"]),
        ("random", {"n_agents": 5, "pillars": -1}, ["pillars"]),
        ("circle", {"n_agents": 5, "colour": "red"}, ["colour"]),
    ],
)
def test_impossible_scenarios_are_rejected_at_construction(name, params, words):
    with pytest.raises(ConfigError) as e:
        make_scenario(name, **params)
    for w in words:
        assert w in str(e.value)


@pytest.mark.parametrize("name", preset_names())
def test_every_conf_preset_matches_the_command_line(name):
    from crowdexp.compose import compose_run
    from crowdexp.config import build_scenario

    assert (CONF / "scenario" / f"{name}.yaml").is_file()
    ours = make_scenario(name)
    cli = build_scenario(compose_run([f"scenario={name}"]).scenario)
    assert type(ours) is type(cli) and vars(ours) == vars(cli)
    a, b = (s.sample(2, torch.Generator().manual_seed(5)) for s in (ours, cli))
    assert all(torch.equal(x, y) for x, y in zip(vars(a).values(), vars(b).values(), strict=True))


def test_preset_list_is_the_conf_directory():
    assert preset_names() == sorted(p.stem for p in (CONF / "scenario").glob("*.yaml"))
    assert {"circle6", "circle12_r4", "circle12", "random20"} <= set(preset_names())
    assert make_scenario("circle12_r4").radius == 4.0
    assert make_scenario("random20", pillars=0).n_pillars == 0  # keyword overrides the preset


@pytest.mark.parametrize("seed", range(6))
def test_random_starts_are_never_inside_their_own_goal(seed):
    # Before the fix ~2 % of random20 agents started inside their goal region (done during the
    # first decision without moving) and ~1.2 % within 0.5 m of their goal.
    env = CrowdEnv(make_scenario("random20"), "cart_vel", num_envs=128, seed=seed)
    env.reset()
    s = env.state
    assert ((s.start - s.goal).norm(dim=-1) >= 0.5).all()
    # the env's own goal test: standing still for one decision must leave everyone not done
    _, _, done, _ = env.step(torch.zeros(128, 20, 2))
    assert not done.any()


def test_random_start_goal_rule_holds_in_a_crowded_square():
    # 30 agents in [-2.5, 2.5]^2: many first draws break the rule, the retries must fix it
    lay = sample("random", batch=64, n_agents=30, half_size=2.5, pillars=0)
    off = (lay.start - lay.goal).abs()
    assert (off.max(-1).values > 0.375 + RADIUS).all()
    assert (off.norm(dim=-1) >= 0.5).all()


def test_registry_names():
    assert set(scenarios()) == {"circle", "corridor", "crossway", "random", "ring"}
