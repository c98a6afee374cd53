"""Collision-free speed model (Tordeux, Chraibi and Seyfried 2016), batched over environments
and agents.

A first-order model: each agent i walks with velocity ``v_i = V(s_i) e_i``.

- Direction ``e_i``: the desired direction ``e0_i`` (unit vector to the goal) plus the repulsions,
  normalised::

      e_i = normalise(e0_i + sum_j -a exp((l_ij - d_ij) / D) n_ij
                           + sum_w -a_w exp((r - d_iw) / D_w) n_iw)

  ``d_ij`` the centre distance to neighbour j (within ``cutoff``), ``n_ij`` the unit vector from i
  to j, ``l_ij`` the agent length ``l`` (JuPedSim: ``r_i + r_j``); ``d_iw`` the distance to the
  nearest point of wall segment w and ``n_iw`` the unit vector from i to it. If the sum is zero
  the agent keeps its heading.
- Speed: ``V(s) = min(v0, max(0, (s - l) / T))`` with ``s_i`` the distance to the nearest
  neighbour ahead in the direction ``e_i`` and within the corridor of width ``2 l`` around it
  (``e_i . (x_j - x_i) >= 0`` and ``|e_i^perp . (x_j - x_i)| <= l_ij``); ``s - l`` is the gap
  between the two bodies, ``T`` the time gap.

Parameters. Agent length ``l = 0.3 m`` (the paper's "agent length, i.e. particle diameter";
its time-step bound for a collision-free explicit Euler step, ``dt <= min(T / 2,
l (sqrt 2 - 1) / (v0 sqrt 2))``, is quoted as 0.072 s for ``T = 1 s`` and ``v0 = 1.2 m/s``,
which is ``l = 0.3 m``) and time gap ``T = 1 s``, from Tordeux, Chraibi and Seyfried 2016;
repulsion strength ``a = 8.0`` and range ``D = 0.1 m``, geometry repulsion ``a_w = 5.0`` over
``D_w = 0.02 m`` and the neighbour cut-off radius 3 m from JuPedSim's ``CollisionFreeSpeedModel``
(jupedsim 1.x; the paper gives no wall term). JuPedSim's agents are discs of radius 0.2 m by
default, so its ``l_ij = r_i + r_j`` is 0.4 m; :func:`cfsm_velocity` does that unless
``length`` is given, and the policy (:mod:`crowdexp.baselines.evaluate`) gives the paper's
``AGENT_LENGTH`` = 0.3 m. That is what separates the two in the closed ring of ``crowdexp
validate fd``: with ``l = 0.4 m`` agents keep 0.1 m more of every gap free (V is 0.1 m/s lower
at every headway) and walk at 1.10 / 0.81 / 0.34 / 0.17 / 0.10 m/s at 0.5 / 1 / 2 / 3 / 4 /m^2,
about half of Weidmann's speed from 2 /m^2 on (JuPedSim 1.4.2's own model with its defaults
gives the same in that ring: 0.36 m/s at 2 /m^2, 0.17 at 3). The desired speed is an argument;
it defaults to the comfort speed (``crowdexp.sim.world.COMFORT_SPEED``, 1.33 m/s) like ORCA's and
social force's (the paper and JuPedSim use 1.2 m/s; Weidmann's free speed is 1.34 m/s).

The simulator's bodies have radius 0.2 m (0.4 m wide), wider than the model's 0.3 m: two agents
closer than 0.4 m touch, and the simulator resolves the contact, before the model would stop
one of them at 0.3 m. In the ring no two agents come that close (the closest centre distance
at 4 /m^2 is about 0.5 m); in a jam they do. Walls and pillars keep the body radius (``r``
above; ``l = r + r_pillar`` for a pillar), so an agent stays clear of the geometry.

Differences from JuPedSim: pillars (the simulator's static discs) count as neighbours (repulsion
and headway); neighbours hidden behind a wall are not removed (JuPedSim drops a neighbour when
the line between the two crosses a wall; at the cut-off distances where that happens here the
repulsion is below 1e-8 and the headway above the free-speed gap); the position update is the
simulator's (the velocity held for one decision of 1/12 s, contacts projected), not JuPedSim's
explicit step of 0.01 s.

Two searches: all pairs (``[B, N, N]``) for small crowds, the simulator's cell lists
(:mod:`crowdexp.sim.spatial`) from ``spatial.KNN_GRID_MIN`` agents on; both give the same
velocities (up to the order of float sums).
"""

from __future__ import annotations

import torch

from crowdexp.sim import spatial
from crowdexp.sim.world import COMFORT_SPEED

TIME_GAP = 1.0  # T [s]
AGENT_LENGTH = 0.3  # l [m], Tordeux, Chraibi and Seyfried 2016
NEIGHBOUR_STRENGTH = 8.0  # a
NEIGHBOUR_RANGE = 0.1  # D [m]
WALL_STRENGTH = 5.0  # a_w
WALL_RANGE = 0.02  # D_w [m]
CUTOFF = 3.0  # neighbours farther than this are ignored [m]
EXP_FLOOR = -80.0  # exponents below this are clamped: no float32 denormals far away


def headway_speed(gap: torch.Tensor, desired_speed, time_gap: float = TIME_GAP) -> torch.Tensor:
    """``V = min(v0, max(0, gap / T))``: the speed for a body-to-body ``gap`` [m] ahead."""
    v0 = torch.as_tensor(desired_speed, dtype=gap.dtype, device=gap.device)
    return torch.minimum(v0, (gap / time_gap).clamp_min(0))


def _neighbour_terms(pos, others, other_radius, valid, radius, a, d_range):
    """Repulsion sum ``[B, N, 2]`` and the candidates for the headway of each agent.

    pos ``[B, N, 2]``; others ``[B, N, K, 2]`` candidate neighbour positions, ``other_radius``
    their radii (broadcastable), ``valid [B, N, K]``. Returns (repulsion, rel ``[B, N, K, 2]``,
    l ``[B, N, K]``, valid).
    """
    rel = others - pos[:, :, None, :]  # x_j - x_i
    dist = rel.norm(dim=-1)
    l_ij = radius + other_radius
    mag = a * torch.exp(((l_ij - dist) / d_range).clamp_min(EXP_FLOOR))
    mag = torch.where(valid, mag, 0.0)
    unit = rel / dist.clamp_min(1e-9)[..., None]
    repulsion = -(mag[..., None] * unit).sum(2)
    return repulsion, rel, l_ij, valid


def _spacing(rel, l_ij, valid, direction) -> torch.Tensor:
    """Gap ``s - l`` [m] to the nearest candidate ahead of each agent in its corridor, ``[B, N]``
    (inf when there is none)."""
    d = direction[:, :, None, :]
    ahead = (d * rel).sum(-1)
    side = d[..., 0] * rel[..., 1] - d[..., 1] * rel[..., 0]
    l_ij = torch.as_tensor(l_ij, dtype=rel.dtype, device=rel.device).expand_as(ahead)
    seen = valid & (ahead >= 0) & (side.abs() <= l_ij)
    gap = rel.norm(dim=-1) - l_ij
    return torch.where(seen, gap, torch.full_like(gap, float("inf"))).amin(-1)


def cfsm_velocity(
    pos: torch.Tensor,
    goal: torch.Tensor,
    heading: torch.Tensor,
    live: torch.Tensor,
    segments: torch.Tensor | None,
    pillars: torch.Tensor | None,
    radius: float,
    desired_speed: float | torch.Tensor = COMFORT_SPEED,
    time_gap: float = TIME_GAP,
    a: float = NEIGHBOUR_STRENGTH,
    d_range: float = NEIGHBOUR_RANGE,
    a_wall: float = WALL_STRENGTH,
    d_wall: float = WALL_RANGE,
    cutoff: float = CUTOFF,
    *,
    length: float | None = None,
    pillar_radius: float | None = None,
    grid: bool | None = None,
) -> torch.Tensor:
    """Collision-free speed model velocities of every agent of a batch of environments.

    Args:
        pos: ``[B, N, 2]`` positions [m].
        goal: ``[B, N, 2]`` goal points [m] (the desired direction points at them).
        heading: ``[B, N]`` current headings [rad] (kept when the direction sum is zero).
        live: ``[B, N]`` bool; agents that are not live get velocity 0 and are nobody's neighbour.
        segments: ``[S, 4]`` wall segments (x1, y1, x2, y2), or None.
        pillars: ``[B, P, 2]`` pillar centres, or None.
        radius: agent radius [m].
        desired_speed: v0 [m/s], a number or per agent ``[B, N, 1]``.
        time_gap: T [s].
        a, d_range: neighbour repulsion strength and range [m].
        a_wall, d_wall: geometry repulsion strength and range [m].
        cutoff: neighbour cut-off radius [m].
        length: the agent length l [m] between agents (speed, corridor and repulsion);
            defaults to ``2 radius``, JuPedSim's ``r_i + r_j``.
        pillar_radius: pillar radius [m]; defaults to ``radius``.
        grid: use cell lists (True), all pairs (False), or decide by N (None).
    Returns:
        ``[B, N, 2]`` velocities, ``|v| <= desired_speed``.
    """
    b, n, _ = pos.shape
    pillar_radius = radius if pillar_radius is None else pillar_radius
    e0 = goal - pos
    e0 = e0 / e0.norm(dim=-1, keepdim=True).clamp_min(1e-9)
    if grid is None:
        grid = n >= spatial.KNN_GRID_MIN
    # neighbours: [B, N, K] candidates, the other live agents within the cut-off
    if grid:
        others, valid = _grid_neighbours(pos, live, cutoff)
    else:
        eye = torch.eye(n, dtype=torch.bool, device=pos.device)
        others = pos[:, None, :, :].expand(b, n, n, 2)
        dist = (others - pos[:, :, None, :]).norm(dim=-1)
        valid = live[:, None, :] & ~eye & (dist <= cutoff)
    half = radius if length is None else length / 2  # l_ij = 2 half between two agents
    rep, rel, l_ij, valid = _neighbour_terms(pos, others, half, valid, half, a, d_range)
    parts = [(rel, l_ij, valid)]
    direction = e0 + rep
    if pillars is not None and pillars.shape[1] > 0:
        p = pillars.to(pos)[:, None, :, :].expand(b, n, -1, 2)
        near = (p - pos[:, :, None, :]).norm(dim=-1) <= cutoff
        rep_p, rel_p, l_p, valid_p = _neighbour_terms(pos, p, pillar_radius, near, radius, a,
                                                      d_range)  # fmt: skip
        direction = direction + rep_p
        parts.append((rel_p, l_p, valid_p))
    if segments is not None and segments.shape[0] > 0:
        seg = segments.to(pos)
        s0, ab = seg[:, :2], seg[:, 2:] - seg[:, :2]  # [S, 2]
        t = ((pos[:, :, None, :] - s0) * ab).sum(-1) / (ab * ab).sum(-1).clamp_min(1e-12)
        to_wall = s0 + t.clamp(0, 1)[..., None] * ab - pos[:, :, None, :]  # [B, N, S, 2]
        dist = to_wall.norm(dim=-1)
        mag = a_wall * torch.exp(((radius - dist) / d_wall).clamp_min(EXP_FLOOR))
        direction = direction - (mag[..., None] * to_wall / dist.clamp_min(1e-9)[..., None]).sum(2)
    norm = direction.norm(dim=-1, keepdim=True)
    facing = torch.stack([heading.cos(), heading.sin()], -1)
    direction = torch.where(norm > 1e-12, direction / norm.clamp_min(1e-12), facing)
    gap = torch.stack([_spacing(r, lij, v, direction) for r, lij, v in parts], 0).amin(0)
    speed = headway_speed(gap, _per_agent(desired_speed, pos), time_gap)
    return torch.where(live[..., None], speed[..., None] * direction, 0.0)


def _per_agent(desired_speed, pos: torch.Tensor) -> torch.Tensor:
    """v0 as ``[B, N]`` (or a 0-dim tensor)."""
    v0 = torch.as_tensor(desired_speed, dtype=pos.dtype, device=pos.device)
    return v0[..., 0] if v0.dim() == 3 else v0


def _grid_neighbours(pos, live, cutoff):
    """Neighbour candidates from the cell lists: positions ``[B, N, L, 2]`` (NaN-free) and
    validity ``[B, N, L]`` (another live agent within ``cutoff``)."""
    b, n, _ = pos.shape
    points = torch.where(live[..., None], pos, torch.nan)
    cells = spatial.build_grid(points, cutoff, pos)
    idx, ok = spatial.near_points(cells, pos, 1)  # [B * N, L] flat indices b * N + j
    flat = pos.reshape(-1, 2)
    others = flat[idx].view(b, n, -1, 2)
    own = torch.arange(b * n, device=pos.device)[:, None]
    dist = (others - pos[:, :, None, :]).norm(dim=-1)
    valid = ok.view(b, n, -1) & (idx != own).view(b, n, -1) & (dist <= cutoff)
    return others, valid
