"""Batched 2D ray casting against wall segments and discs (agents, pillars).

All functions are pure, broadcast over batch dims (no Python loops over agents, envs, rays or
obstacles) and create new tensors on the device/dtype of their inputs. Shapes: ``B`` envs, ``N``
agents, ``R`` rays per agent, ``S`` segments ``(x1, y1, x2, y2)``, ``M`` discs per env.
Elementwise (and complex) products are used instead of matmuls, so TF32 settings do not matter.

Speed: the brute-force tests (:func:`ray_segment_distance`, :func:`ray_disc_distance`) touch every
``[B, N, R, S]`` / ``[B, N, R, M]`` triple, tens of millions of elements for 50 agents.
:func:`cast_rays` culls instead, with the same arithmetic on what is left: an obstacle is kept
for an agent only if it is valid, within range and not behind it, and only the rays whose angle
falls within the obstacle's angular extent (plus a margin) are tested against it; the hits are
reduced per ray with ``scatter_reduce(amin)``. For fans wider than +-90 degrees, or one ray, it
falls back to the brute force. For large crowds the candidate discs come as (agent, disc) pairs
from cell lists (:func:`ray_disc_distance_pairs`), so no ``[B, N, M]`` tensor is built.
"""

from __future__ import annotations

import math

import torch
from torch import Tensor

_PARALLEL_EPS = 1e-6  # |sin(angle)| below which a ray counts as parallel to a segment
_BIG = 1e30  # penalty scale that turns a missed disc into an (effectively) infinite distance
_MARGIN = 0.01  # [ray spacings] widening of the angular window of each obstacle (float safety)


def ray_directions(heading: Tensor, n_rays: int, half_angle: float) -> Tensor:
    """Unit ray directions fanned symmetrically around each heading.

    Args:
        heading: ``[B, N]`` heading angles [rad].
        n_rays: ``R``, number of rays; ``R == 1`` gives just the heading.
        half_angle: the outermost rays are at ``heading -/+ half_angle`` [rad].
    Returns:
        ``[B, N, R, 2]`` unit vectors (cos, sin).
    """
    unit = torch.linspace(-1.0, 1.0, n_rays, device=heading.device, dtype=heading.dtype)
    angles = heading[..., None] + unit * (half_angle if n_rays > 1 else 0.0)  # R=1: [-1] * 0
    return torch.stack([torch.cos(angles), torch.sin(angles)], -1)


def ray_segment_distance(
    origins: Tensor, dirs: Tensor, segments: Tensor, max_dist: float
) -> Tensor:
    """Distance along each ray to the first segment hit.

    Solves ``o + t d = p + u s`` with 2D cross products; rays parallel to a segment never hit it.

    Args:
        origins: ``[B, N, 2]`` ray origins.
        dirs: ``[B, N, R, 2]`` unit ray directions.
        segments: ``[S, 4]`` segments (x1, y1, x2, y2), shared by all envs.
        max_dist: range of the rays.
    Returns:
        ``[B, N, R]`` distances, ``max_dist`` where nothing is hit within range (or ``S == 0``).
    """
    if segments.shape[0] == 0:
        return dirs.new_full(dirs.shape[:-1], max_dist)
    segments = segments.to(device=dirs.device, dtype=dirs.dtype)
    px, py, ex, ey = segments.unbind(-1)  # [S]
    sx, sy = ex - px, ey - py
    dx, dy = dirs[..., 0, None], dirs[..., 1, None]  # [B, N, R, 1]
    qx = px - origins[..., 0, None, None]  # [B, N, 1, S]: segment start relative to origin
    qy = py - origins[..., 1, None, None]
    denom = dx * sy - dy * sx  # cross(d, s)  [B, N, R, S]
    t = (qx * sy - qy * sx) / denom  # cross(q, s) / cross(d, s)
    u = (qx * dy - qy * dx) / denom  # cross(q, d) / cross(d, s)
    hit = (denom.abs() > _PARALLEL_EPS * torch.hypot(sx, sy)) & (t >= 0) & (u >= 0) & (u <= 1)
    t = torch.where(hit, t, torch.inf)
    return t.amin(-1).clamp_max(max_dist)


def ray_disc_distance(
    origins: Tensor,
    dirs: Tensor,
    centres: Tensor,
    radius: float,
    valid: Tensor,
    max_dist: float,
) -> Tensor:
    """Distance along each ray to the first valid disc surface hit.

    With ``q = c - o``, ``b + i e = conj(d) q`` gives the centre's distance ``b`` along the ray and
    its lateral offset ``e``; the ray enters the disc at ``t = b - sqrt(r^2 - e^2)``. Misses are
    pushed to a huge distance arithmetically: on CPU ``torch.where`` and ``sqrt(0)`` run ~10x slower
    than plain arithmetic on these [B, N, R, M] tensors. Not differentiable (in-place ops).

    Args:
        origins: ``[B, N, 2]`` ray origins.
        dirs: ``[B, N, R, 2]`` unit ray directions.
        centres: ``[B, M, 2]`` disc centres.
        radius: disc radius.
        valid: ``[B, N, M]`` bool; discs marked False are ignored for that agent's rays.
        max_dist: range of the rays.
    Returns:
        ``[B, N, R]`` distances; 0 if the origin is inside a valid disc, ``max_dist`` where
        nothing is hit within range (or ``M == 0``).
    """
    if centres.shape[-2] == 0:
        return dirs.new_full(dirs.shape[:-1], max_dist)
    rel = centres[:, None] - origins[:, :, None]  # [B, N, M, 2]
    r2 = radius * radius
    inside = ((rel.square().sum(-1) < r2) & valid).any(-1, keepdim=True)  # [B, N, 1]
    r2 = (r2 - _BIG * (~valid).to(rel.dtype))[:, :, None]  # [B, N, 1, M]; invalid: never hit
    z = _complex(dirs).conj()[..., None] * _complex(rel)[:, :, None]  # [B, N, R, M]
    b, e = z.real, z.imag
    h2 = r2 - e.square()  # squared half chord, < 0 where the ray's line misses the disc
    miss = torch.minimum(h2, b).mul_(-_BIG)  # huge if h2 < 0 or b < 0 (behind), else <= 0
    t = h2.clamp_min_(1e-30).sqrt_().neg_().add_(b)  # b - half chord, >= 0 when outside
    t = torch.maximum(t, miss, out=miss)
    return t.amin(-1).clamp_max(max_dist).masked_fill(inside, 0.0)


def _complex(x: Tensor) -> Tensor:
    """``[..., 2]`` real -> ``[...]`` complex view (copy if not contiguous)."""
    return torch.view_as_complex(x.contiguous())


def cast_rays(
    origins: Tensor,
    heading: Tensor,
    n_rays: int,
    half_angle: float,
    max_dist: float,
    segments: Tensor,
    centres: Tensor | None,
    radius: float,
    valid: Tensor | None,
    pairs: tuple[Tensor, Tensor] | None = None,
) -> Tensor:
    """Cast a fan of rays from every agent against walls and (optionally) discs.

    Args:
        origins: ``[B, N, 2]``; heading: ``[B, N]`` [rad].
        n_rays, half_angle: see :func:`ray_directions`.
        max_dist: range of the rays.
        segments: ``[S, 4]`` wall segments.
        centres: ``[B, M, 2]`` disc centres, or None for walls only.
        radius: disc radius.
        valid: ``[B, N, M]`` bool disc mask; None means every disc counts (including an agent's
            own disc, which would then read 0 -- pass a mask when centres include the agents).
        pairs: for large crowds, instead of ``valid``: the candidate (agent, disc) pairs as flat
            indices ``([P] b * N + n, [P] b * M + m)``, holding at least every valid pair closer
            than ``max_dist + radius`` (see :func:`ray_disc_distance_pairs`).
    Returns:
        ``[B, N, R]`` distance to the nearest hit, at most ``max_dist``.
    """
    dirs = ray_directions(heading, n_rays, half_angle)
    culled = n_rays > 1 and half_angle <= math.pi / 2
    if culled:
        dist = ray_segment_distance_culled(origins, heading, dirs, half_angle, segments, max_dist)
    else:
        dist = ray_segment_distance(origins, dirs, segments, max_dist)
    if centres is None:
        return dist
    m = centres.shape[-2]
    if pairs is not None and not culled:  # a fan wider than +-90 degrees: brute force, pair mask
        valid = origins.new_zeros((*origins.shape[:2], m), dtype=torch.bool)
        valid.view(-1)[pairs[0] * m + pairs[1] % m] = True
        pairs = None
    elif valid is None and pairs is None:
        valid = origins.new_ones((*origins.shape[:2], m), dtype=torch.bool)
    if pairs is not None:
        disc = ray_disc_distance_pairs(
            origins, heading, dirs, half_angle, centres, radius, *pairs, max_dist
        )
    elif culled:
        disc = ray_disc_distance_culled(
            origins, heading, dirs, half_angle, centres, radius, valid, max_dist
        )
    else:
        disc = ray_disc_distance(origins, dirs, centres, radius, valid, max_dist)
    return torch.minimum(dist, disc)


def _candidate_rays(
    centre: Tensor, half_width: Tensor, half_angle: float, n_rays: int
) -> tuple[Tensor, Tensor]:
    """The rays of a fan that may point into angular windows, as (window, ray) index pairs.

    Args:
        centre: ``[I]`` window centre angles relative to the agent's heading, in (-pi, pi].
        half_width: ``[I]`` window half widths [rad], at most about pi / 2, or pi (a window
            covering every ray, then centred on the heading).
        half_angle, n_rays: the fan (``n_rays > 1``, ``half_angle <= pi / 2``).
    Returns:
        window index ``[T]`` and ray index ``[T]`` (int64) of every candidate pair.

    A window is not wrapped around +-pi: with half_angle <= pi / 2 and half widths <= pi / 2
    the wrapped part of a window never reaches into the fan (up to the margin).
    """
    per_ray = (n_rays - 1) / (2 * half_angle)  # rays per radian
    mid = (centre + half_angle) * per_ray  # window centre in ray units (ray 0 at -half_angle)
    hw = half_width * per_ray + _MARGIN
    lo = (mid - hw).ceil_().clamp_(0, n_rays).long()
    hi = (mid + hw).floor_().clamp_(-1, n_rays - 1).long()
    count = (hi - lo + 1).clamp_min_(0)
    total = int(count.sum())
    window = torch.repeat_interleave(
        torch.arange(count.shape[0], device=count.device), count, output_size=total
    )
    first = (count.cumsum(0) - count - lo).index_select(0, window)
    ray = torch.arange(total, device=count.device) - first
    return window, ray


def _rotate_into(z: Tensor, heading_c: Tensor) -> Tensor:
    """World offsets ``[I]`` (complex) -> agent frame, given exp(i heading) ``[I]``."""
    return z * heading_c.conj()


def ray_disc_distance_culled(
    origins: Tensor,
    heading: Tensor,
    dirs: Tensor,
    half_angle: float,
    centres: Tensor,
    radius: float,
    valid: Tensor,
    max_dist: float,
) -> Tensor:
    """:func:`ray_disc_distance` for a fan of ``R > 1`` rays over +-``half_angle`` <= pi / 2
    (``dirs`` from :func:`ray_directions`), evaluating only the rays that can touch each valid,
    outside, in-range disc ahead of the agent; the same arithmetic per (ray, disc).

    Shapes as :func:`ray_disc_distance`; heading ``[B, N]``. Returns ``[B, N, R]``.
    """
    m = centres.shape[-2]
    if m == 0:
        return dirs.new_full(dirs.shape[:-1], max_dist)
    rel = _complex(centres)[:, None] - _complex(origins)[:, :, None]  # [B, N, M]
    d2 = (rel * rel.conj()).real
    inside = ((d2 < radius * radius) & valid).any(-1)  # [B, N]
    head = torch.polar(torch.ones_like(heading), heading)  # [B, N]
    ahead = (rel * head.conj()[..., None]).real  # centre's distance along the heading
    keep = valid & _in_reach(d2, ahead, radius, max_dist)
    pick = keep.view(-1).nonzero().squeeze(1)  # [I] flat (b, n, m)
    agent = pick // m  # b * N + n
    q, q2 = rel.view(-1).index_select(0, pick), d2.view(-1).index_select(0, pick)
    return _disc_hits(dirs, head, half_angle, radius, max_dist, agent, q, q2, inside)


def ray_disc_distance_pairs(
    origins: Tensor,
    heading: Tensor,
    dirs: Tensor,
    half_angle: float,
    centres: Tensor,
    radius: float,
    agent: Tensor,
    disc: Tensor,
    max_dist: float,
) -> Tensor:
    """:func:`ray_disc_distance_culled` for the candidate (agent, disc) pairs of a large crowd,
    without the ``[B, N, M]`` tensors: only the pairs listed are tested, with the same arithmetic
    and the same culling, so any list that holds every valid pair closer than ``max_dist + radius``
    gives the dense answer.

    agent ``[P]`` flat agent indices ``b * N + n``, disc ``[P]`` flat disc indices ``b * M + m``
    (from :func:`crowdexp.sim.spatial.close_pairs`); other shapes as :func:`ray_disc_distance`.
    Returns ``[B, N, R]``.
    """
    b, n = heading.shape
    centre = _complex(centres).view(-1).index_select(0, disc)  # [P]
    rel = centre - _complex(origins).view(-1).index_select(0, agent)  # [P]
    d2 = (rel * rel.conj()).real
    inside = torch.zeros(b * n, dtype=torch.bool, device=dirs.device)
    inside = inside.index_fill_(0, agent[d2 < radius * radius], True).view(b, n)
    head = torch.polar(torch.ones_like(heading), heading)  # [B, N]
    ahead = (rel * head.view(-1).index_select(0, agent).conj()).real
    keep = _in_reach(d2, ahead, radius, max_dist).nonzero().squeeze(1)
    q, q2 = rel.index_select(0, keep), d2.index_select(0, keep)
    return _disc_hits(
        dirs, head, half_angle, radius, max_dist, agent.index_select(0, keep), q, q2, inside
    )


def _in_reach(d2: Tensor, ahead: Tensor, radius: float, max_dist: float) -> Tensor:
    """Discs a fan within +-pi / 2 may hit: in range, not around the origin, not behind it."""
    return (d2 < (max_dist + radius) ** 2) & (d2 >= radius * radius) & (ahead > -radius)


def _disc_hits(
    dirs: Tensor, head: Tensor, half_angle: float, radius: float, max_dist: float,
    agent: Tensor, q: Tensor, d2: Tensor, inside: Tensor,
) -> Tensor:  # fmt: skip
    """The nearest hit of every ray of ``dirs [B, N, R, 2]`` on the kept discs: agent ``[I]``
    flat agent index, q ``[I]`` complex disc centre relative to the origin, d2 ``[I]`` its squared
    distance; head ``[B, N]`` exp(i heading), inside ``[B, N]`` origins within a disc (read 0).
    Returns ``[B, N, R]``."""
    b, n, n_rays = dirs.shape[:3]
    r2 = radius * radius
    centre = torch.angle(_rotate_into(q, head.view(-1).index_select(0, agent)))
    # the disc spans asin(r / |q|) either side of its centre as seen from the origin
    half_width = (d2.rsqrt() * radius).clamp_max_(1).asin_()
    win, ray = _candidate_rays(centre, half_width, half_angle, n_rays)
    slot = agent.index_select(0, win) * n_rays + ray  # flat (b, n, ray)
    # as in ray_disc_distance: b + i e = conj(d) q, t = b - sqrt(r^2 - e^2)
    z = _complex(dirs).view(-1).index_select(0, slot).conj() * q.index_select(0, win)
    bb, e = z.real, z.imag
    h2 = r2 - e.square()
    miss = torch.minimum(h2, bb).mul_(-_BIG)
    t = h2.clamp_min_(1e-30).sqrt_().neg_().add_(bb)
    t = torch.maximum(t, miss, out=miss)
    out = dirs.new_full((b * n * n_rays,), max_dist).scatter_reduce_(0, slot, t, "amin")
    return out.view(b, n, n_rays).masked_fill(inside[..., None], 0.0)


def ray_segment_distance_culled(
    origins: Tensor, heading: Tensor, dirs: Tensor, half_angle: float, segments: Tensor,
    max_dist: float,
) -> Tensor:  # fmt: skip
    """:func:`ray_segment_distance` for a fan of ``R > 1`` rays over +-``half_angle`` <= pi / 2,
    evaluating only the rays that point between the two ends of each in-range segment that is
    not behind the agent; the same arithmetic per (ray, segment).

    Shapes as :func:`ray_segment_distance`; heading ``[B, N]``. Returns ``[B, N, R]``.
    """
    b, n, n_rays = dirs.shape[:3]
    s = segments.shape[0]
    if s == 0:
        return dirs.new_full(dirs.shape[:-1], max_dist)
    segments = segments.to(device=dirs.device, dtype=dirs.dtype)
    p1, p2 = _complex(segments[:, :2]), _complex(segments[:, 2:])  # [S]
    sv = p2 - p1
    o = _complex(origins)[..., None]  # [B, N, 1]
    a, e = p1 - o, p2 - o  # [B, N, S] segment ends relative to the origin
    # closest point of the segment to the origin
    u = ((-a * sv.conj()).real / (sv * sv.conj()).real.clamp_min(1e-30)).clamp_(0, 1)
    near = a + u * sv
    head = torch.polar(torch.ones_like(heading), heading)[..., None]  # [B, N, 1]
    hc = head.conj()
    ahead = torch.maximum((a * hc).real, (e * hc).real)  # a ray sees ahead (cos >= 0) only
    keep = ((near * near.conj()).real <= max_dist**2) & (ahead >= -1e-6 * max_dist)
    pick = keep.view(-1).nonzero().squeeze(1)  # [I] flat (b, n, s)
    agent, seg = pick // s, pick % s
    hp = head.view(-1).index_select(0, agent)
    qa = a.view(-1).index_select(0, pick)  # [I] segment start relative to the origin
    la = _rotate_into(qa, hp)
    le = _rotate_into(e.view(-1).index_select(0, pick), hp)
    start = torch.angle(la)
    sweep = torch.angle(le * la.conj())  # signed angle from the start to the end, (-pi, pi]
    mid = torch.remainder(start + sweep / 2 + math.pi, 2 * math.pi) - math.pi  # (-pi, pi]
    # an origin on the segment (sweep +-pi) is hit at t = 0 by every ray not along it: the
    # window is then the whole circle, centred on the heading
    part = sweep.abs() < math.pi - 1e-6
    mid, half_width = torch.where(part, mid, 0.0), torch.where(part, sweep.abs() / 2, math.pi)
    win, ray = _candidate_rays(mid, half_width, half_angle, n_rays)
    slot = agent.index_select(0, win) * n_rays + ray
    # as in ray_segment_distance: solve o + t d = p + u s with 2D cross products
    d = torch.view_as_real(_complex(dirs).view(-1).index_select(0, slot))
    dx, dy = d[:, 0], d[:, 1]
    q = torch.view_as_real(qa.index_select(0, win))
    qx, qy = q[:, 0], q[:, 1]
    sw = seg.index_select(0, win)
    sxy = segments[:, 2:] - segments[:, :2]
    sx, sy = sxy[:, 0].index_select(0, sw), sxy[:, 1].index_select(0, sw)
    denom = dx * sy - dy * sx
    t = (qx * sy - qy * sx) / denom
    uu = (qx * dy - qy * dx) / denom
    hit = (denom.abs() > _PARALLEL_EPS * torch.hypot(sx, sy)) & (t >= 0) & (uu >= 0) & (uu <= 1)
    t = torch.where(hit, t, torch.inf)
    out = dirs.new_full((b * n * n_rays,), max_dist).scatter_reduce_(0, slot, t, "amin")
    return out.view(b, n, n_rays)


def ray_features(dist: Tensor, max_dist: float) -> Tensor:
    """Per-ray observation features.

    Args:
        dist: ``[B, N, R]`` ray distances in ``[0, max_dist]``.
        max_dist: range of the rays.
    Returns:
        ``[B, N, R, 2]``: (hit flag 1.0 / 0.0 for ``dist < max_dist``, ``1 - dist / max_dist``).
    """
    hit = (dist < max_dist).to(dist.dtype)
    return torch.stack([hit, 1.0 - dist / max_dist], -1)
