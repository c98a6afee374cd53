"""Cell lists give the same K nearest neighbours and contact pairs as the dense searches."""

import math

import pytest
import torch

from crowdexp.sim import spatial
from crowdexp.sim.env import CrowdEnv
from crowdexp.sim.observations import nearest_neighbours, ray_pairs
from crowdexp.sim.physics import _dense_pairs, find_candidates
from crowdexp.sim.rays import cast_rays
from crowdexp.sim.scenarios import _too_close, make_scenario
from crowdexp.sim.world import RADIUS

OVERLAP_TOL = 2e-3  # [m] as tests/test_physics.py


def _crowd(b, n, half, seed=0, pillars=5):
    g = torch.Generator().manual_seed(seed)
    pos = (torch.rand(b, n, 2, generator=g) * 2 - 1) * half
    live = torch.rand(b, n, generator=g) > 0.15
    vel = torch.randn(b, n, 2, generator=g)
    heading = torch.rand(b, n, generator=g) * 6.3 - 3.15
    pil = (torch.rand(b, pillars, 2, generator=g) * 2 - 1) * half
    return pos, heading, vel, live, pil


@pytest.fixture
def dense(monkeypatch):
    """Force the dense paths (thresholds out of reach)."""

    def use(flag: bool):
        big = 10**9 if flag else 1
        monkeypatch.setattr(spatial, "KNN_GRID_MIN", big)
        monkeypatch.setattr(spatial, "PAIRS_GRID_MIN", big)

    return use


@pytest.mark.parametrize("frame", ["absolute", "relative", "egocentric"])
@pytest.mark.parametrize(
    "b, n, half", [(2, 600, 15.0), (1, 300, 40.0), (3, 50, 5.0)]
)  # dense crowd, sparse crowd (many queries fall back to wider blocks), tiny crowds
def test_knn_matches_dense(dense, frame, b, n, half):
    pos, heading, vel, live, pil = _crowd(b, n, half)
    out = {}
    for flag in (True, False):
        dense(flag)
        out[flag] = nearest_neighbours(frame, pos, heading, vel, live, pil, 10, 10.0, 20.0)
    (f1, m1), (f2, m2) = out[True], out[False]
    assert torch.equal(m1, m2)
    assert torch.allclose(f1, f2, atol=1e-6)


def test_knn_with_few_points_and_short_sight(dense):
    # 3 live agents, K = 10: the empty slots stay masked; sight 1 m is shorter than a cell
    pos, heading, vel, live, pil = _crowd(1, 400, 8.0, pillars=0)
    live[:] = False
    live[0, :3] = True
    for sight in (1.0, 10.0):
        res = []
        for flag in (True, False):
            dense(flag)
            res.append(nearest_neighbours("relative", pos, heading, vel, live, pil, 10, sight))
        assert torch.equal(res[0][1], res[1][1])
        assert torch.allclose(res[0][0], res[1][0], atol=1e-6)


@pytest.mark.parametrize("b, n, half", [(2, 700, 12.0), (1, 2000, 20.0)])
def test_close_pairs_match_dense(b, n, half):
    pos, _, _, live, _ = _crowd(b, n, half)
    pr = pos.masked_fill(~live[..., None], float("nan"))
    i1, j1 = _dense_pairs(pr.double(), 0.9)  # float64: no matmul round-off at the cut
    i2, j2 = spatial.close_pairs(pr.double(), 0.9)
    assert torch.equal(i1, i2) and torch.equal(j1, j2)
    assert (i2 < j2).all() and (i2 // n == j2 // n).all()  # i < j, same environment


def test_candidates_match_dense(dense):
    pos, _, _, live, pil = _crowd(2, 600, 14.0)
    seg = torch.tensor([[-14.0, -14.0, 14.0, -14.0], [0.0, -3.0, 0.0, 3.0]])
    got = {}
    for flag in (True, False):
        dense(flag)
        got[flag] = find_candidates(pos.double(), live, seg, pil, RADIUS, 0.5)
    for name in ("pair_i", "pair_j", "static_i", "static_a"):
        assert torch.equal(getattr(got[True], name), getattr(got[False], name)), name


def test_rejection_sampling_flags_the_same_points():
    g = torch.Generator().manual_seed(0)
    pts = torch.rand(2, 800, 2, generator=g) * 12
    cells = _too_close(pts, 0.5)
    d = torch.cdist(pts, pts)
    dense = ((d < 0.5) & torch.ones(800, 800, dtype=torch.bool).tril(-1)).any(-1)
    assert torch.equal(cells, dense)


def test_large_crowd_steps_like_the_dense_path(dense):
    # a dense random crowd of 600 (cells in both searches): 6 decisions of random actions give
    # the same state as the dense searches, with no overlaps
    sc = make_scenario("random", n_agents=600, half_size=11.0, world_half=12.0, pillars=0)
    states = {}
    for flag in (True, False):
        dense(flag)
        env = CrowdEnv(sc, "cart_vel", num_envs=1)
        obs = env.reset(3)
        g = torch.Generator().manual_seed(1)
        for _ in range(6):
            obs, *_ = env.step(torch.randn(1, 600, 2, generator=g) * 3)
        states[flag] = (env.state.pos.clone(), obs["neighbours"].clone())
    (p1, o1), (p2, o2) = states[True], states[False]
    assert torch.allclose(p1, p2, atol=1e-5)
    assert torch.allclose(o1, o2, atol=1e-5)
    d = torch.cdist(p2[0], p2[0]) + torch.eye(600) * 9
    assert d.min() >= 2 * RADIUS - OVERLAP_TOL
    assert (p2.abs() <= 12 - RADIUS + OVERLAP_TOL).all()


@pytest.mark.parametrize("half_angle", [90.0, 120.0])  # culled, and the brute force
def test_ray_pairs_give_the_dense_rays(half_angle):
    # rays that hit agents and pillars: the (agent, disc) pairs of the cell lists give the
    # distances of the dense [B, N, M] mask, done agents unseen and oneself never hit
    pos, heading, vel, live, pil = _crowd(2, 700, 14.0)
    n = pos.shape[1]
    centres = torch.cat([pos, pil], 1)
    seen = torch.cat([live, torch.ones(2, pil.shape[1], dtype=torch.bool)], 1)
    valid = seen[:, None].expand(-1, n, -1).clone()
    valid[:, torch.arange(n), torch.arange(n)] = False
    pairs = ray_pairs(centres, n, seen, 4.0 + RADIUS)
    args = (pos, heading, 21, math.radians(half_angle), 4.0, torch.zeros(0, 4), centres, RADIUS)
    dense = cast_rays(*args, valid)
    cells = cast_rays(*args, None, pairs)
    assert (dense < 4.0).float().mean() > 0.2  # many rays hit a disc
    assert torch.equal(dense < 4.0, cells < 4.0)  # the same rays hit
    # the same arithmetic per (ray, disc); only where a vectorised complex product and its
    # scalar remainder round apart (the last agents of a row) may the last bit differ
    assert torch.allclose(dense, cells, rtol=0, atol=1e-6)
    assert (dense != cells).float().mean() < 1e-3


def test_rays_of_a_large_crowd_step_like_the_dense_path(dense):
    sc = make_scenario("random", n_agents=600, half_size=11.0, world_half=12.0, pillars=4)
    rays = {}
    for flag in (True, False):
        dense(flag)
        env = CrowdEnv(sc, "cart_vel", num_envs=2, perception="rays")
        obs = env.reset(3)
        g = torch.Generator().manual_seed(1)
        for _ in range(4):
            obs, *_ = env.step(torch.randn(2, 600, 2, generator=g) * 3)
        rays[flag] = obs["rays"]
    assert torch.allclose(rays[True], rays[False], rtol=0, atol=1e-5)
    assert (rays[True] != rays[False]).float().mean() < 1e-3


@pytest.mark.parametrize("name", ["crowd1000", "crowd10000"])
def test_crowd_presets_build_and_step(name):
    from crowdexp.sim.scenarios import make_scenario

    sc = make_scenario(name)
    env = CrowdEnv(sc, "polar_vel", num_envs=1)
    env.reset(0)
    for _ in range(2):
        obs, *_ = env.step(torch.randn(1, sc.n_agents, 2))
    assert obs["neighbour_mask"].all()  # 10 neighbours within 10 m for everyone
    d, _ = spatial.knn(env.state.pos, env.state.pos, torch.arange(sc.n_agents), 1, 10.0, 2.0)
    assert d.min().sqrt() >= 2 * RADIUS - OVERLAP_TOL  # no overlaps anywhere


@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs a CUDA GPU")
def test_cell_lists_on_cuda(dense):
    pos, heading, vel, live, pil = (t.cuda() for t in _crowd(2, 800, 14.0))
    out = {}
    for flag in (True, False):
        dense(flag)
        out[flag] = nearest_neighbours("egocentric", pos, heading, vel, live, pil, 10, 10.0)
    assert torch.equal(out[True][1], out[False][1])
    assert torch.allclose(out[True][0], out[False][0], atol=1e-5)
    pr = pos.double().masked_fill(~live[..., None], float("nan"))
    i1, j1 = _dense_pairs(pr, 0.9)
    i2, j2 = spatial.close_pairs(pr, 0.9)
    assert torch.equal(i1, i2) and torch.equal(j1, j2)
