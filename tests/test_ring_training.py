"""scenario=ring (issue 43): the closed ring of ``crowdexp validate fd`` as a training scenario,
its density drawn per reset over the check's range, its goals ahead of every agent."""

from __future__ import annotations

import math

import pytest
import torch

from crowdexp.analysis.pedestrian.validation import (
    FD_RING_INNER,
    FD_RING_SIDES,
    FD_RING_WIDTH,
    FD_RULE_RANGE,
)
from crowdexp.cli import main
from crowdexp.errors import ConfigError
from crowdexp.sim.env import CrowdEnv
from crowdexp.sim.scenarios import make_scenario
from crowdexp.sim.validation_scenarios import RING_DENSITIES, Ring, RingTraining
from crowdexp.sim.world import RADIUS


def _ring() -> RingTraining:
    return make_scenario("ring")


def test_the_ring_scenario_is_the_checks_ring_over_its_density_range():
    ring = _ring()
    assert RING_DENSITIES == FD_RULE_RANGE
    check = Ring(1.0, FD_RING_INNER, FD_RING_WIDTH, FD_RING_SIDES)
    assert torch.equal(ring.walls(), check.walls())
    assert ring.area == pytest.approx(check.area) and ring.n_agents == 301
    with pytest.raises(ConfigError, match="scenario.n_agents=150"):
        make_scenario("ring", density_max=2.0)  # n_agents must follow density_max
    assert make_scenario("ring", density_max=2.0, n_agents=150).n_agents == 150
    with pytest.raises(ConfigError, match="density_min"):
        make_scenario("ring", density_min=3.0, density_max=2.0, n_agents=150)


def test_densities_over_many_resets_cover_the_range():
    ring, g = _ring(), torch.Generator().manual_seed(0)
    drawn = []
    for _ in range(300):
        lay = ring.sample(1, g)
        drawn.append(ring.density)
        assert lay.start.shape[1] == round(ring.density * ring.area)
    lo, hi = RING_DENSITIES
    assert lo <= min(drawn) < lo + 0.1 * (hi - lo) and hi - 0.1 * (hi - lo) < max(drawn) <= hi
    counts = torch.histc(torch.tensor(drawn), bins=5, min=lo, max=hi)
    assert counts.min() >= 30  # about uniform: 60 expected per fifth


@pytest.mark.parametrize("seed", range(6))
def test_the_layout_has_no_overlap_and_the_goals_lie_ahead_at_every_drawn_density(seed):
    ring, g = _ring(), torch.Generator().manual_seed(seed)
    for _ in range(15):
        lay = ring.sample(2, g)
        pos, goal = lay.start, lay.goal
        n = pos.shape[1]
        d = torch.cdist(pos, pos) + torch.eye(n) * 1e9
        assert float(d.min()) >= Ring.CLEAR - 1e-4, ring.density  # bodies 1 cm apart
        r = pos.norm(dim=-1)
        assert bool(((r >= ring.densest.inner + RADIUS) & (r <= ring.densest.outer - RADIUS)).all())
        _goals_ahead(pos, goal)


def _goals_ahead(pos: torch.Tensor, goal: torch.Tensor) -> None:
    """Every goal about 3 m ahead counter-clockwise, about as far from the centre."""
    radial = pos / pos.norm(dim=-1, keepdim=True)
    tangent = torch.stack([-radial[..., 1], radial[..., 0]], -1)
    off = goal - pos
    assert bool(((off * tangent).sum(-1) > 2.9).all())  # ahead along the ring
    assert bool(((off * radial).sum(-1).abs() < 0.2).all())  # turned in by a decision's step
    assert torch.allclose(off.norm(dim=-1), torch.full_like(off[..., 0], Ring.GOAL_LEAD))


def test_the_environment_keeps_the_goals_ahead_and_nobody_arrives():
    env = CrowdEnv(_ring(), "cart_vel", 2, perception="agents", max_steps=30, seed=4)
    sizes = set()
    for seed in range(3):
        obs = env.reset(seed)
        n = env.num_agents
        sizes.add(n)
        assert obs["self"].shape[:2] == (2, n)
        for _ in range(30):  # walk straight at the goal, 1 m/s
            off = env.state.goal - env.state.pos
            obs, _, done, _ = env.step(off / off.norm(dim=-1, keepdim=True))
            _goals_ahead(env.state.pos, env.state.goal)
            assert not bool(done.any())
        r = env.state.pos.norm(dim=-1)
        assert bool(((r > 2.5) & (r < 5.5)).all())
        angle = torch.atan2(env.state.pos[..., 1], env.state.pos[..., 0])
        assert angle.shape == (2, n)
    assert len(sizes) == 3  # N is drawn per reset


def test_crowdexp_train_scenario_ring_runs_end_to_end(tmp_path):
    run = tmp_path / "ring"
    budget = ["ppo.iterations=2", "ppo.epochs=1", "ppo.minibatch_size=1024", "max_steps=10",
              "eval_episodes=1", "progress=false"]  # fmt: skip
    argv = ["train", "scenario=ring", f"run_dir={run}", *budget]
    assert main(argv) == 0
    assert (run / "summary.json").is_file() and (run / "checkpoint.pt").is_file()
    import csv

    rows = list(csv.DictReader((run / "metrics.csv").open()))
    assert len(rows) == 2 and all(math.isfinite(float(r["reward"])) for r in rows)
    assert main(["evaluate", str(run), "episodes=1", "max_steps=10"]) == 0
