"""Rigid contacts (SPEC section 4): project overlapping discs apart after each substep.

Agents are discs of radius r. Pairs of live agents that overlap share the correction equally;
walls (segments) and pillars (static discs) take none. Each Jacobi round projects the pairs,
then the statics, so nothing ends inside a wall; rounds repeat until the pairs have settled.
A contact is an overlap found right after integration (before correction): an agent
touching k bodies registers k.
Moving at most 2 m/s * 1/120 s = 1.7 cm per substep, far less than r, no disc can tunnel.

Speed: once per decision, :func:`find_candidates` lists the (agent, agent) and (agent, static)
pairs close enough to touch within the decision; the 10 substeps then only visit those lists
(flat indices into ``[B * N]``), so a substep costs O(contacts), not O(N^2).
"""

from __future__ import annotations

from dataclasses import dataclass

import torch

EPS = 1e-12  # sqrt(0) takes a slow path on CPU: distances are computed from clamp_min(d2, EPS)


@dataclass
class Candidates:
    """Pairs that may touch during one decision (flat agent index = b * N + i).

    pair_i, pair_j ``[E]`` (i < j, same environment); static_i ``[W]`` with the static body's
    start point a ``[W, 2]``, direction u = b - a ``[W, 2]`` (zero for pillars), 1 / |u|^2
    ``[W]`` (0 for pillars), end-vertex exclusion flag ``[W]`` and contact distance ``[W]``.
    """

    pair_i: torch.Tensor
    pair_j: torch.Tensor
    static_i: torch.Tensor
    static_a: torch.Tensor
    static_u: torch.Tensor
    static_inv_len2: torch.Tensor
    static_open: torch.Tensor
    static_dist: torch.Tensor


def static_offsets(p, a, u, inv_len2, half_open):
    """Offset from the closest point of segments (or points, u = 0) to positions ``p``.

    Segments are half-open: a segment owns its start vertex but not its end vertex, so the shared
    corner of two consecutive edges of a closed outline pushes once, not twice; an offset whose
    closest point is the end vertex is reported as far away. Shapes broadcast: ``[..., 2]``.
    """
    d = p - a
    t = (d * u).sum(-1) * inv_len2
    off = d - t.clamp(0, 1)[..., None] * u
    return off.masked_fill((half_open & (t >= 1))[..., None], 1e6)


def find_candidates(
    pos: torch.Tensor,
    live: torch.Tensor,
    segments: torch.Tensor,
    pillars: torch.Tensor,
    radius: float,
    reach: float,
) -> Candidates:
    """List pairs within contact distance + ``reach`` (how far two bodies can close in on each
    other during one decision). pos ``[B, N, 2]``, live ``[B, N]``, segments ``[S, 4]``,
    pillars ``[B, P, 2]``."""
    b, n, _ = pos.shape
    dev = pos.device
    flat = torch.arange(b * n, device=dev).view(b, n)
    # agent pairs, upper triangle
    d2 = torch.cdist(pos, pos).square_()  # [B, N, N]
    upper = torch.ones(n, n, dtype=torch.bool, device=dev).triu_(1)
    close = (d2 < (2 * radius + reach) ** 2) & upper & live[:, :, None] & live[:, None, :]
    bi, i, j = close.nonzero(as_tuple=True)
    # static bodies: wall segments (contact at r) and pillars (points, contact at 2r)
    s = segments.shape[0]
    a = torch.cat([segments[:, :2].expand(b, s, 2), pillars], 1)  # [B, S + P, 2]
    u = torch.cat(
        [(segments[:, 2:] - segments[:, :2]).expand(b, s, 2), torch.zeros_like(pillars)], 1
    )
    inv = torch.where((u * u).sum(-1) > 0, 1 / (u * u).sum(-1).clamp_min(EPS), 0.0)  # [B, S + P]
    half_open = torch.arange(a.shape[1], device=dev) < s
    dist = torch.where(half_open, radius, 2 * radius).to(pos.dtype)  # [S + P]
    off = static_offsets(pos[:, :, None], a[:, None], u[:, None], inv[:, None], half_open)
    near = ((off * off).sum(-1) < (dist + reach) ** 2) & live[..., None]  # [B, N, S + P]
    sb, si, sk = near.nonzero(as_tuple=True)
    return Candidates(
        pair_i=flat[bi, i],
        pair_j=flat[bi, j],
        static_i=flat[sb, si],
        static_a=a[sb, sk],
        static_u=u[sb, sk],
        static_inv_len2=inv[sb, sk],
        static_open=half_open[sk],
        static_dist=dist[sk],
    )


def _push(off: torch.Tensor, min_dist, valid: torch.Tensor, tol: float):
    """Displacement ``[E, 2]`` moving points at offset ``off [E, 2]`` out to ``min_dist``, and
    the contact flags ``[E]`` (float: overlap deeper than ``tol``, times ``valid`` in {0, 1})."""
    d2 = (off * off).sum(-1)
    hit = (d2 < (min_dist - tol) ** 2) * valid
    dist = (d2 + EPS).sqrt()
    return off * ((min_dist - dist) / dist * hit)[:, None], hit


def resolve_contacts(
    pos: torch.Tensor,
    live: torch.Tensor,
    cand: Candidates,
    radius: float,
    min_rounds: int = 2,
    max_rounds: int = 20,
    settle: float = 0.002,
    tol: float = 1e-5,
) -> tuple[torch.Tensor, torch.Tensor]:
    """Project live agents out of each other, walls and pillars.

    Args:
        pos: ``[B, N, 2]`` positions after integration.
        live: ``[B, N]`` agents that take part (> 0); done agents are removed from the world.
        cand: the pairs that may touch (:func:`find_candidates`).
        min_rounds, max_rounds: Jacobi rounds (pairs, then statics); after ``min_rounds`` the
            rounds stop once no pair overlaps by more than ``settle`` [m]. Free-flowing
            crowds settle in 2 rounds; a crush (a crowd driven into a wall) takes more.
        tol: overlaps shallower than this are neither corrected nor counted.
    Returns:
        corrected positions ``[B, N, 2]`` and contacts per agent ``[B, N]`` (float counts).
    """
    shape = pos.shape
    x = pos.reshape(-1, 2)  # [B * N, 2]
    alive = (live.reshape(-1) > 0).to(x.dtype)
    e = cand.pair_i.shape[0]
    both = torch.cat([cand.pair_i, cand.pair_j])  # [2E]
    pair_ok = alive[cand.pair_i] * alive[cand.pair_j]
    contacts = torch.zeros_like(alive)
    si = cand.static_i
    static_ok = alive[si]
    for it in range(max_rounds):
        # agent pairs share the correction
        xs = x.index_select(0, both)
        push, hit = _push(xs[:e] - xs[e:], 2 * radius, pair_ok, tol)  # [E, 2], j -> i
        if it == 0:
            contacts = contacts.index_add(0, both, torch.cat([hit, hit]))
        elif it >= min_rounds and (e == 0 or float((push * push).sum(-1).max()) < settle**2):
            break  # settled: no pair overlaps by more than `settle`
        x = x.index_add(0, both, torch.cat([push, -push]), alpha=0.5)
        # static bodies take none, and come last so that nothing ends inside a wall
        off = static_offsets(
            x.index_select(0, si), cand.static_a, cand.static_u, cand.static_inv_len2,
            cand.static_open,
        )  # fmt: skip
        push, hit = _push(off, cand.static_dist, static_ok, tol)
        if it == 0:
            contacts = contacts.index_add(0, si, hit)
        x = x.index_add(0, si, push)
    return x.view(shape), contacts.view(shape[:-1])
