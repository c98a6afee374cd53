"""Tests for crowdexp.sim.rays (ray casting against segments and discs)."""

from __future__ import annotations

import math

import pytest
import torch

from crowdexp.sim.rays import (
    cast_rays,
    ray_directions,
    ray_disc_distance,
    ray_features,
    ray_segment_distance,
)

R = 0.2  # agent / pillar radius
MAX = 4.0


def _one_ray(x: float = 0.0, y: float = 0.0, heading: float = 0.0):
    """A single agent at (x, y) with a single ray along ``heading``: origins [1,1,2], dirs."""
    origins = torch.tensor([[[x, y]]])
    dirs = ray_directions(torch.tensor([[heading]]), 1, 0.0)  # [1, 1, 1, 2]
    return origins, dirs


def _wall_at_x(x: float) -> torch.Tensor:
    """A vertical wall x = const, y in [-5, 5]: [1, 4]."""
    return torch.tensor([[x, -5.0, x, 5.0]])


def test_wall_three_metres_ahead():
    # Agent at origin facing +x, wall at x = 3: d = 3, d / max = 3 / 4 = 0.75,
    # so the feature is 1 - 0.75 = 0.25.
    origins, dirs = _one_ray()
    d = ray_segment_distance(origins, dirs, _wall_at_x(3.0), MAX)
    assert d.shape == (1, 1, 1)
    assert d.item() == pytest.approx(3.0, abs=1e-6)
    f = ray_features(d, MAX)
    assert f.shape == (1, 1, 1, 2)
    assert f[0, 0, 0, 0].item() == 1.0
    assert f[0, 0, 0, 1].item() == pytest.approx(0.25, abs=1e-6)


def test_wall_oblique_ray():
    # Ray at 60 deg towards the wall x = 1: cos(60) = 0.5, so the hit is at 1 / 0.5 = 2 m.
    origins, dirs = _one_ray(heading=math.radians(60.0))
    d = ray_segment_distance(origins, dirs, _wall_at_x(1.0), MAX)
    assert d.item() == pytest.approx(2.0, abs=1e-5)


def test_disc_two_metres_ahead():
    # Disc of radius 0.2 centred at (2, 0): surface at 2 - 0.2 = 1.8 m.
    origins, dirs = _one_ray()
    centres = torch.tensor([[[2.0, 0.0]]])
    valid = torch.ones(1, 1, 1, dtype=torch.bool)
    d = ray_disc_distance(origins, dirs, centres, R, valid, MAX)
    assert d.item() == pytest.approx(1.8, abs=1e-6)


@pytest.mark.parametrize(
    ("lateral", "expected"),
    [
        # Disc radius 0.2 at (2, lateral): half chord sqrt(0.2^2 - lateral^2), hit at 2 - that.
        (0.12, 1.84),  # sqrt(0.04 - 0.0144) = 0.16 -> 1.84
        (0.1999, 1.9936762),  # nearly tangent: sqrt(0.04 - 0.03996001) = 0.0063238 -> 1.9936762
        (0.2001, MAX),  # just misses
    ],
)
def test_disc_offset_chord(lateral, expected):
    origins, dirs = _one_ray()
    centres = torch.tensor([[[2.0, lateral]]])
    d = ray_disc_distance(origins, dirs, centres, R, torch.ones(1, 1, 1, dtype=torch.bool), MAX)
    assert d.item() == pytest.approx(expected, abs=1e-5)


@pytest.mark.parametrize(
    "centre",
    [
        (-2.0, 0.0),  # behind the agent
        (2.0, 0.5),  # off to the side: lateral offset 0.5 > radius 0.2
        (0.0, 2.0),  # abeam
    ],
)
def test_disc_behind_or_aside_not_hit(centre):
    origins, dirs = _one_ray()
    centres = torch.tensor([[centre]])
    d = ray_disc_distance(origins, dirs, centres, R, torch.ones(1, 1, 1, dtype=torch.bool), MAX)
    assert d.item() == MAX


def test_segment_behind_or_beyond_range():
    origins, dirs = _one_ray()
    # Wall at x = 5 is past max 4 m; wall at x = -1 is behind; short segments at x = 1 with
    # y in [1, 2] (u = -1) and y in [-2, -1] (u = 2) miss the ray y = 0 on either side.
    aside = torch.tensor([[1.0, 1.0, 1.0, 2.0], [1.0, -2.0, 1.0, -1.0]])
    segs = torch.cat([_wall_at_x(5.0), _wall_at_x(-1.0), aside])
    d = ray_segment_distance(origins, dirs, segs, MAX)
    assert d.item() == MAX
    f = ray_features(d, MAX)
    assert f[0, 0, 0, 0].item() == 0.0
    assert f[0, 0, 0, 1].item() == 0.0


def test_parallel_segment_not_hit():
    # A horizontal segment lying on the ray (collinear) and one parallel at y = 0.1: no hit.
    origins, dirs = _one_ray()
    segs = torch.tensor([[1.0, 0.0, 2.0, 0.0], [1.0, 0.1, 2.0, 0.1]])
    assert ray_segment_distance(origins, dirs, segs, MAX).item() == MAX


@pytest.mark.parametrize("deg", [30.0, 61.0, 123.0])
def test_collinear_oblique_segment_not_hit(deg):
    # Segment on the ray's own line from 1.3 m to 2.7 m, endpoints rounded to float32: cross(d, s)
    # is ~1e-8 rather than 0, and without the parallel threshold this read as hits at 1-3 m.
    a = math.radians(deg)
    origins, dirs = _one_ray(heading=a)
    c, s = math.cos(a), math.sin(a)
    segs = torch.tensor([[1.3 * c, 1.3 * s, 2.7 * c, 2.7 * s]])
    assert ray_segment_distance(origins, dirs, segs, MAX).item() == MAX


def test_nearest_of_several():
    # Walls at x = 3 and x = 1.5, disc surface at 2.5 - 0.2 = 2.3 -> nearest is the wall at 1.5.
    origins = torch.zeros(1, 1, 2)
    heading = torch.zeros(1, 1)
    segs = torch.cat([_wall_at_x(3.0), _wall_at_x(1.5)])
    centres = torch.tensor([[[2.5, 0.0]]])
    valid = torch.ones(1, 1, 1, dtype=torch.bool)
    d = cast_rays(origins, heading, 1, 0.0, MAX, segs, centres, R, valid)
    assert d.item() == pytest.approx(1.5, abs=1e-6)
    # Without the near wall the disc (2.3) beats the far wall (3).
    d = cast_rays(origins, heading, 1, 0.0, MAX, _wall_at_x(3.0), centres, R, valid)
    assert d.item() == pytest.approx(2.3, abs=1e-6)


def test_walls_only_ignores_discs():
    # Agent disc at (1, 0) in front (surface 0.8), wall behind it at x = 3.
    origins = torch.zeros(1, 1, 2)
    heading = torch.zeros(1, 1)
    centres = torch.tensor([[[1.0, 0.0]]])
    segs = _wall_at_x(3.0)
    none_valid = torch.zeros(1, 1, 1, dtype=torch.bool)
    d = cast_rays(origins, heading, 1, 0.0, MAX, segs, centres, R, none_valid)
    assert d.item() == pytest.approx(3.0, abs=1e-6)
    # Sanity: with the disc valid it is the disc that is seen.
    d = cast_rays(origins, heading, 1, 0.0, MAX, segs, centres, R, ~none_valid)
    assert d.item() == pytest.approx(0.8, abs=1e-6)


def test_origin_inside_disc():
    # Origin at distance 0.1 < 0.2 from the centre, whichever way the rays point -> 0.
    origins = torch.zeros(1, 1, 2)
    dirs = ray_directions(torch.zeros(1, 1), 8, math.pi)  # all around
    centres = torch.tensor([[[0.1, 0.0]]])
    d = ray_disc_distance(origins, dirs, centres, R, torch.ones(1, 1, 1, dtype=torch.bool), MAX)
    assert torch.equal(d, torch.zeros(1, 1, 8))


def test_self_disc_excluded_by_valid():
    # Two agents 2 m apart facing each other; each excludes itself: each sees the other at 1.8.
    origins = torch.tensor([[[0.0, 0.0], [2.0, 0.0]]])
    heading = torch.tensor([[0.0, math.pi]])
    valid = ~torch.eye(2, dtype=torch.bool)[None]
    empty = torch.zeros(0, 4)
    d = cast_rays(origins, heading, 3, 0.1, MAX, empty, origins, R, valid)
    assert torch.allclose(d[..., 1], torch.full((1, 2), 1.8), atol=1e-5)
    # With valid=None every disc counts, including the agent's own -> 0.
    d = cast_rays(origins, heading, 3, 0.1, MAX, empty, origins, R, None)
    assert torch.equal(d, torch.zeros(1, 2, 3))


def test_empty_obstacles_give_max():
    origins, dirs = _one_ray()
    assert ray_segment_distance(origins, dirs, torch.zeros(0, 4), MAX).item() == MAX
    d = ray_disc_distance(
        origins, dirs, torch.zeros(1, 0, 2), R, torch.zeros(1, 1, 0, dtype=torch.bool), MAX
    )
    assert d.item() == MAX


def test_ray_directions():
    heading = torch.tensor([[0.3, -2.0, 3.0]])
    half = math.radians(60.0)
    dirs = ray_directions(heading, 7, half)
    assert dirs.shape == (1, 3, 7, 2)
    assert dirs.dtype == torch.float32
    assert torch.allclose(dirs.norm(dim=-1), torch.ones(1, 3, 7), atol=1e-6)
    ang = torch.atan2(dirs[..., 1], dirs[..., 0])

    def wrap(a):
        return torch.remainder(a + math.pi, 2 * math.pi) - math.pi

    assert torch.allclose(wrap(ang[..., 0] - (heading - half)), torch.zeros(1, 3), atol=1e-5)
    assert torch.allclose(wrap(ang[..., -1] - (heading + half)), torch.zeros(1, 3), atol=1e-5)
    assert torch.allclose(wrap(ang[..., 3] - heading), torch.zeros(1, 3), atol=1e-5)  # centre ray
    one = ray_directions(heading, 1, half)
    assert one.shape == (1, 3, 1, 2)
    assert torch.allclose(one[..., 0, 0], torch.cos(heading))
    assert torch.allclose(one[..., 0, 1], torch.sin(heading))


def _random_scene(
    gen: torch.Generator,
    b: int = 3,
    n: int = 6,
    m: int = 8,
    s: int = 10,
    dtype: torch.dtype = torch.float32,
):
    origins = torch.rand(b, n, 2, generator=gen, dtype=dtype) * 8 - 4
    heading = torch.rand(b, n, generator=gen, dtype=dtype) * 2 * math.pi
    centres = torch.rand(b, m, 2, generator=gen, dtype=dtype) * 8 - 4
    segments = torch.rand(s, 4, generator=gen, dtype=dtype) * 10 - 5
    valid = torch.rand(b, n, m, generator=gen) < 0.8
    return origins, heading, segments, centres, valid


def _cast(origins, heading, segments, centres, valid, max_dist=5.0):
    return cast_rays(
        origins, heading, 21, math.radians(90.0), max_dist, segments, centres, R, valid
    )


# Float32 round-off (~5e-7 m in coordinates, ~1e-7 rad in directions) is amplified by 1/sin(angle)
# for rays grazing a segment and near-tangent to a disc: over 200 random float32 scenes the
# invariance error exceeded 1e-5 in ~40% of them (worst 1.8e-4). Distances are ill-conditioned
# there, not wrong, so the 1e-5 check is run in float64 and float32 gets a looser bound.
DTYPE_TOL = [(torch.float64, 1e-5), (torch.float32, 1e-3)]


@pytest.mark.parametrize(("dtype", "atol"), DTYPE_TOL)
def test_rotation_translation_invariance(dtype, atol):
    gen = torch.Generator().manual_seed(0)
    origins, heading, segments, centres, valid = _random_scene(gen, dtype=dtype)
    d0 = _cast(origins, heading, segments, centres, valid)
    assert d0.dtype == dtype
    assert (d0 < 5.0).float().mean() > 0.3  # a non-trivial scene: many rays hit something
    theta, shift = 0.7, torch.tensor([1.3, -2.1], dtype=dtype)
    c, s = math.cos(theta), math.sin(theta)
    rot = torch.tensor([[c, -s], [s, c]], dtype=dtype)

    def tf(p):
        return p @ rot.T + shift

    seg2 = torch.cat([tf(segments[:, :2]), tf(segments[:, 2:])], -1)
    d1 = _cast(tf(origins), heading + theta, seg2, tf(centres), valid)
    assert torch.allclose(d0, d1, atol=atol, rtol=0)


def test_batch_consistency():
    gen = torch.Generator().manual_seed(1)
    origins, heading, segments, centres, valid = _random_scene(gen, b=4)
    d = _cast(origins, heading, segments, centres, valid)
    for i in range(origins.shape[0]):
        sl = slice(i, i + 1)
        di = _cast(origins[sl], heading[sl], segments, centres[sl], valid[sl])
        assert torch.allclose(d[sl], di, atol=1e-6)
    # Permuting the discs (and their mask) does not matter either.
    perm = torch.randperm(centres.shape[1], generator=gen)
    dp = _cast(origins, heading, segments, centres[:, perm], valid[:, :, perm])
    assert torch.allclose(d, dp, atol=1e-6)


@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs CUDA")
@pytest.mark.parametrize(("dtype", "atol"), DTYPE_TOL)
def test_cuda_matches_cpu(dtype, atol):
    gen = torch.Generator().manual_seed(2)
    scene = _random_scene(gen, dtype=dtype)
    d_cpu = _cast(*scene)
    d_gpu = _cast(*(t.cuda() for t in scene))
    assert d_gpu.device.type == "cuda"
    assert d_gpu.dtype == dtype
    assert (d_cpu < 5.0).float().mean() > 0.3
    assert torch.allclose(d_cpu, d_gpu.cpu(), atol=atol, rtol=0)
    f = ray_features(d_gpu, 5.0)
    assert f.device.type == "cuda"
    assert torch.allclose(f.cpu(), ray_features(d_cpu, 5.0), atol=atol, rtol=0)
