"""Batched 2D ray casting against wall segments and discs (agents, pillars).

All functions are pure, broadcast over batch dims (no Python loops over agents, envs, rays or
obstacles) and create new tensors on the device/dtype of their inputs. Shapes: ``B`` envs, ``N``
agents, ``R`` rays per agent, ``S`` segments ``(x1, y1, x2, y2)``, ``M`` discs per env.
Elementwise (and complex) products are used instead of matmuls, so TF32 settings do not matter.
"""

from __future__ import annotations

import torch
from torch import Tensor

_PARALLEL_EPS = 1e-6  # |sin(angle)| below which a ray counts as parallel to a segment
_BIG = 1e30  # penalty scale that turns a missed disc into an (effectively) infinite distance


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
    Returns:
        ``[B, N, R]`` distance to the nearest hit, at most ``max_dist``.
    """
    dirs = ray_directions(heading, n_rays, half_angle)
    dist = ray_segment_distance(origins, dirs, segments, max_dist)
    if centres is not None:
        if valid is None:
            valid = origins.new_ones((*origins.shape[:2], centres.shape[-2]), dtype=torch.bool)
        dist = torch.minimum(
            dist, ray_disc_distance(origins, dirs, centres, radius, valid, max_dist)
        )
    return dist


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
