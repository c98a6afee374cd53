"""Optimal Reciprocal Collision Avoidance (ORCA), batched over environments and agents.

A tensor transcription of the RVO2 library (van den Berg, Guy, Lin, Manocha, "Reciprocal n-body
collision avoidance", 2011; ``Agent::computeNewVelocity``, ``linearProgram1/2/3``). Every one of the
``M = B * N`` agents solves its own small linear program at once; Python loops run only over the
constraint index (at most ``K = max_segments + max_pillars + max_neighbours`` lines per agent) and
never over agents or environments.

Constraints ("ORCA lines") of one agent, in the order the LP sees them:

1. walls (hard): for each of the ``max_segments`` nearest segments within reach
   (``time_horizon_obst * max_speed + radius``), the closest point ``q`` of the segment at distance
   ``d`` along the unit normal ``n`` (agent -> q) gives the half-plane
   ``v . n <= (d - radius) / time_horizon_obst``. This replaces RVO2's polygon-obstacle lines
   (legs, foreign legs, cut-off of the segment's velocity obstacle): for a long wall it is exactly
   the cut-off line of the wall's velocity obstacle, near a segment end it is more conservative
   (the agent may slide along and around the end, but never approach faster than that). Because the
   distance to a segment is convex, one decision of length ``dt <= time_horizon_obst`` at a feasible
   velocity can shrink the gap ``d - radius`` at most by the factor ``1 - dt / time_horizon_obst``:
   an agent never reaches, let alone crosses, a wall (unless the hard lines contradict each other,
   e.g. a pillar wedged against a wall closer than an agent's width). An agent already overlapping
   a wall is asked to move out at ``(radius - d) / time_horizon_obst``.
2. pillars (hard): each of the ``max_pillars`` nearest pillars within reach is a static disc, the
   RVO2 agent-agent formulas with the pillar's velocity 0, ``time_horizon_obst`` and full
   responsibility (no reciprocity); the collision case (overlap) uses ``dt`` as RVO2 does.
3. agents (soft): the ``max_neighbours`` nearest other live agents within ``neighbour_dist``, RVO2's
   formulas with ``time_horizon``, responsibility 0.5, and the collision case projected on the
   cut-off circle of time ``dt``.

The LP (``linearProgram2``) minimises ``|v - pref_vel|`` over the half-planes and the disc
``|v| <= max_speed``, adding lines one at a time; when it is infeasible, ``linearProgram3``
keeps walls and pillars hard and minimises the largest violation of the agent lines, as RVO2 does.
Both are vectorised: the candidate solution of every ``linearProgram1`` call depends only on the
lines, not on the running result, so they are computed for all lines at once (over the
``K (K - 1) / 2`` pairs of a line and an earlier one) and the sequential part of
``linearProgram2`` is a cheap loop that picks the candidates (same results as RVO2's loops);
agents whose preferred velocity violates no line skip it. ``linearProgram3`` runs only for the
agents whose LP failed; its projected LPs, too, depend only on the lines, so those of all lines
are solved at once and only the walk that decides which apply is sequential. Line slots that are
empty for every agent (out-of-reach walls and pillars, missing neighbours) are dropped first.
Coordinates are split into x and y planes where that saves strided work; the arithmetic (and so
every result) is the same as on the interleaved pairs.

Like RVO2, ORCA deadlocks in perfectly symmetric scenes (a noise-free circle swap: every agent's
neighbourhood is mirror-symmetric, so nobody turns aside). Scenario noise breaks the symmetry; so
does rotating every preferred velocity by a tiny common angle (0.01 rad suffices).
"""

from __future__ import annotations

import math

import torch

from crowdexp.sim import spatial
from crowdexp.sim.world import COMFORT_SPEED

RVO_EPSILON = 1e-5  # RVO2's threshold for (almost) parallel lines
SLOW_RADIUS = 0.5  # the preferred speed falls linearly to 0 within this distance of the goal [m]
TIME_HORIZON = 2.0  # agent-agent time horizon tau [s]
NEIGHBOUR_DIST = 5.0  # agents farther than this are ignored [m]
MAX_NEIGHBOURS = 10  # nearest agents that give constraints
MAX_SEGMENTS = 6  # nearest wall segments within reach that give constraints
MAX_PILLARS = 6  # nearest pillars within reach that give constraints


def preferred_velocity(
    pos: torch.Tensor,
    goal: torch.Tensor,
    speed: float | torch.Tensor = COMFORT_SPEED,
    slow_radius: float = SLOW_RADIUS,
) -> torch.Tensor:
    """Velocity pointing at the goal with the given speed, slowed down linearly near the goal.

    Within ``slow_radius`` of the goal the speed is ``speed * dist / slow_radius`` so that one
    decision never overshoots the goal (``slow_radius=0`` keeps the full speed everywhere); at the
    goal itself the velocity is zero.

    Args:
        pos: ``[B, N, 2]`` positions.
        goal: ``[B, N, 2]`` goal points.
        speed: cruising speed [m/s], a number or per agent ``[B, N, 1]`` (default: the comfort
            speed, about the energy-optimal walking speed).
        slow_radius: distance [m] below which the speed decreases linearly to 0.
    Returns:
        ``[B, N, 2]`` preferred velocities.
    """
    offset = goal - pos
    dist = offset.norm(dim=-1, keepdim=True)  # [B, N, 1]
    scale = speed / dist.clamp_min(1e-9)
    if slow_radius > 0:
        scale = scale * (dist / slow_radius).clamp(max=1.0)
    return offset * scale


def _det(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    """2D cross product ``a.x * b.y - a.y * b.x`` over the last axis."""
    return a[..., 0] * b[..., 1] - a[..., 1] * b[..., 0]


def _dot(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    return (a * b).sum(-1)


def _orca_lines(
    rel_pos: torch.Tensor,
    rel_vel: torch.Tensor,
    vel: torch.Tensor,
    combined_radius: float,
    inv_tau: float,
    inv_dt: float,
    responsibility: float,
) -> tuple[torch.Tensor, torch.Tensor]:
    """RVO2's ORCA line of an agent against a disc (another agent or a pillar).

    Args:
        rel_pos: ``[..., 2]`` other position minus own position.
        rel_vel: ``[..., 2]`` own velocity minus other velocity.
        vel: ``[..., 2]`` own velocity (broadcastable).
        combined_radius: sum of both radii.
        inv_tau: 1 / time horizon; inv_dt: 1 / time step (collision case).
        responsibility: share of the avoidance taken by this agent (0.5 reciprocal, 1 static).
    Returns:
        ``(point, direction)`` ``[..., 2]`` each; the feasible side is left of ``direction``.
    """
    tiny = torch.finfo(rel_pos.dtype).tiny
    r = combined_radius
    # on coordinate planes [...] (x and y apart), the same arithmetic as on the pairs
    x, y = rel_pos[..., 0].contiguous(), rel_pos[..., 1].contiguous()
    vx, vy = rel_vel[..., 0].contiguous(), rel_vel[..., 1].contiguous()
    dist_sq = x * x + y * y
    # no collision: vector from the cut-off centre to the relative velocity
    wx, wy = vx - inv_tau * x, vy - inv_tau * y
    w_len_sq = wx * wx + wy * wy
    dot1 = wx * x + wy * y
    on_cutoff = (dot1 < 0) & (dot1 * dot1 > r * r * w_len_sq)
    w_len = w_len_sq.sqrt().clamp_min(tiny)
    uwx, uwy = wx / w_len, wy / w_len
    s_cut = r * inv_tau - w_len
    # project on the legs
    leg = (dist_sq - r * r).clamp_min(0).sqrt()
    ds = dist_sq.clamp_min(tiny)
    left = (x * wy - y * wx) > 0  # det(rel_pos, w)
    dlx = torch.where(left, (x * leg - y * r) / ds, -(x * leg + y * r) / ds)
    dly = torch.where(left, (x * r + y * leg) / ds, -(-x * r + y * leg) / ds)
    dot2 = vx * dlx + vy * dly
    # collision: project on the cut-off circle of time dt
    wcx, wcy = vx - inv_dt * x, vy - inv_dt * y
    w_c_len = torch.stack([wcx, wcy], -1).norm(dim=-1).clamp_min(tiny)
    ucx, ucy = wcx / w_c_len, wcy / w_c_len
    s_col = r * inv_dt - w_c_len

    collide = dist_sq <= r * r
    dir_x = torch.where(collide, ucy, torch.where(on_cutoff, uwy, dlx))
    dir_y = torch.where(collide, -ucx, torch.where(on_cutoff, -uwx, dly))
    u_x = torch.where(collide, s_col * ucx, torch.where(on_cutoff, s_cut * uwx, dot2 * dlx - vx))
    u_y = torch.where(collide, s_col * ucy, torch.where(on_cutoff, s_cut * uwy, dot2 * dly - vy))
    return vel + responsibility * torch.stack([u_x, u_y], -1), torch.stack([dir_x, dir_y], -1)


def _linear_program1_all(
    point: torch.Tensor,
    direction: torch.Tensor,
    valid: torch.Tensor,
    radius: float,
    opt: torch.Tensor,
    direction_opt: bool,
) -> tuple[torch.Tensor, torch.Tensor]:
    """RVO2's ``linearProgram1`` for every line k, against the valid lines before it.

    Args:
        point, direction: ``[..., K, 2]`` lines; valid: ``[..., K]``.
        radius: radius of the speed disc.
        opt: ``[..., 2]`` optimisation velocity (or direction when ``direction_opt``).
    Returns:
        ``feasible [..., K]`` (LP1 of line k succeeds) and ``candidate [..., K, 2]`` (its result).

    The pairwise terms are built for the pairs (line k, earlier line i), ``[..., P]`` with
    ``P = K (K - 1) / 2``, from contiguous coordinate planes (x and y apart; the same arithmetic
    as :func:`_det` on the interleaved pairs) and reduced per line k with ``scatter_reduce``.
    """
    k = point.shape[-2]
    px, py = point[..., 0].contiguous(), point[..., 1].contiguous()  # [..., K]
    dx, dy = direction[..., 0].contiguous(), direction[..., 1].contiguous()
    dot = px * dx + py * dy
    # RVO2: dot^2 + r^2 - |point|^2; the same for unit directions, without the cancellation
    disc = radius * radius - (dx * py - dy * px).square()
    sq = disc.clamp_min(0).sqrt()
    t_left, t_right = -dot - sq, -dot + sq  # [..., K]
    # the pairs (line k, earlier line i < k), k-major: [..., P], P = K (K - 1) / 2
    kk, ii = torch.tril_indices(k, k, -1, device=point.device)
    dxk, dyk, pxk, pyk = (a.index_select(-1, kk) for a in (dx, dy, px, py))
    dxi, dyi, pxi, pyi = (a.index_select(-1, ii) for a in (dx, dy, px, py))
    denom = dxk * dyi - dyk * dxi  # det(d_k, d_i)
    numer = dxi * (pyk - pyi) - dyi * (pxk - pxi)  # det(d_i, p_k - p_i)
    prev = valid.index_select(-1, ii)
    par = denom.abs() <= RVO_EPSILON
    t = numer / denom  # used only where not parallel
    right = prev & ~par & (denom >= 0)
    left = prev & ~par & (denom < 0)
    to_k = kk.expand_as(t)
    t_right = t_right.scatter_reduce(-1, to_k, torch.where(right, t, math.inf), "amin")
    t_left = t_left.scatter_reduce(-1, to_k, torch.where(left, t, -math.inf), "amax")
    # a parallel earlier line on the wrong side fails line k (a count: float scatters run on GPUs)
    blocked = (prev & par & (numer < 0)).to(t.dtype)
    par_fail = torch.zeros_like(t_left).scatter_add(-1, to_k, blocked) > 0
    feasible = (disc >= 0) & ~par_fail & (t_left <= t_right)
    ox, oy = opt[..., 0, None], opt[..., 1, None]
    if direction_opt:
        t_opt = torch.where(ox * dx + oy * dy > 0, t_right, t_left)
    else:
        t_opt = dx * (ox - px) + dy * (oy - py)
        t_opt = torch.maximum(torch.minimum(t_opt, t_right), t_left)
    return feasible, torch.stack([px + t_opt * dx, py + t_opt * dy], -1)


def _linear_program2(
    point: torch.Tensor,
    direction: torch.Tensor,
    valid: torch.Tensor,
    radius: float,
    opt: torch.Tensor,
    direction_opt: bool,
) -> tuple[torch.Tensor, torch.Tensor]:
    """RVO2's ``linearProgram2``: incremental 2D LP over lines ``[..., K, 2]`` and the speed disc.

    Returns:
        ``result [..., 2]`` and ``fail [...]`` (long): the index of the first line whose LP1
        failed, ``K`` when all lines are satisfied. On failure the result before that line is kept.
    """
    k_lines = point.shape[-2]
    if direction_opt:
        result = opt * radius
    else:
        speed = opt.norm(dim=-1, keepdim=True)
        result = torch.where(speed > radius, opt / speed.clamp_min(1e-30) * radius, opt)
    fail = torch.full(result.shape[:-1], k_lines, dtype=torch.long, device=point.device)
    if k_lines == 0:
        return result, fail
    feasible, candidate = _linear_program1_all(point, direction, valid, radius, opt, direction_opt)
    # per-line coordinate planes [K, ...], taken once: the loop below is the only sequential part
    lines = torch.cat([point, direction, candidate], -1)  # [..., K, 6]
    px, py, dx, dy, cx, cy = lines.movedim((-2, -1), (1, 0)).contiguous()
    cand = torch.stack([cx, cy], 1)  # [K, 2, ...]
    ok = (valid & feasible).movedim(-1, 0).contiguous()  # a violated line moves the result
    bad = (valid & ~feasible).movedim(-1, 0).contiguous()  # a violated line fails the LP
    res = result.movedim(-1, 0).contiguous()  # [2, ...]
    for k in range(k_lines):  # each violated line moves the result onto it, or fails
        violated = (fail == k_lines) & (dx[k] * (py[k] - res[1]) - dy[k] * (px[k] - res[0]) > 0)
        res = torch.where(violated & ok[k], cand[k], res)
        fail = fail.masked_fill(violated & bad[k], k)
    return res.movedim(0, -1), fail


def _linear_program3(
    point: torch.Tensor,
    direction: torch.Tensor,
    valid: torch.Tensor,
    n_obst: torch.Tensor,
    begin: torch.Tensor,
    radius: float,
    result: torch.Tensor,
) -> torch.Tensor:
    """RVO2's ``linearProgram3`` for ``F`` agents whose LP2 failed at line ``begin [F]``.

    Lines ``[F, K, 2]``; the first ``n_obst [F]`` lines of each agent (walls, pillars) stay hard
    constraints. RVO2 walks the lines i from ``begin`` on; where the current result violates
    line i by more than ``distance`` it solves a projected 2D LP (the hard lines and the soft
    lines before i, projected onto line i) and takes its result. That projected LP depends only
    on the lines, not on the running result, so the LPs of all lines i are solved at once as a
    batch ``[F, I]``; the sequential part is the cheap walk that decides which of them apply
    (the same results as RVO2's loop).
    """
    f, k_lines = point.shape[:2]
    i0 = int(begin.min())
    idx = torch.arange(k_lines, device=point.device)
    ii = idx[i0:]  # [I] the lines i that may need a projected LP
    p_i, d_i = point[:, i0:, None], direction[:, i0:, None]  # [F, I, 1, 2]
    p_j, d_j = point[:, None], direction[:, None]  # [F, 1, K, 2]
    determinant = _det(d_i, d_j)  # [F, I, K]
    par = determinant.abs() <= RVO_EPSILON
    safe = torch.where(par, 1.0, determinant)
    proj_p = torch.where(
        par[..., None], 0.5 * (p_i + p_j), p_i + (_det(d_j, p_i - p_j) / safe)[..., None] * d_i
    )
    diff = d_j - d_i
    proj_d = diff / diff.norm(dim=-1, keepdim=True).clamp_min(torch.finfo(diff.dtype).tiny)
    obst = (idx < n_obst[:, None])[:, None, :]  # [F, 1, K]: hard lines are copied as they are
    v_j = valid[:, None, :]
    derived = ~obst & (idx < ii[:, None]) & v_j & ~(par & (_dot(d_i, d_j) > 0))
    proj_p = torch.where(obst[..., None], p_j, proj_p)
    proj_d = torch.where(obst[..., None], d_j, proj_d)
    proj_v = torch.where(obst, v_j, derived)  # [F, I, K]
    opt = torch.stack([-d_i[..., 0, 1], d_i[..., 0, 0]], -1)  # [F, I, 2] inward normal of line i
    new, fail = _linear_program2(proj_p, proj_d, proj_v, radius, opt, True)  # [F, I(, 2)]
    solved = fail == k_lines  # on failure RVO2 keeps the result
    # the walk over the lines i, on coordinate planes [I, F]
    px, py = point[:, i0:].movedim((1, 2), (1, 0)).contiguous()  # [I, F] each
    ex, ey = direction[:, i0:].movedim((1, 2), (1, 0)).contiguous()
    nx, ny = new.movedim((1, 2), (1, 0)).contiguous()
    new_distance = ex * (py - ny) - ey * (px - nx)  # distance of line i after taking its LP
    new = torch.stack([nx, ny], 1)  # [I, 2, F]
    live = (valid[:, i0:] & (begin[:, None] <= ii)).movedim(1, 0).contiguous()  # [I, F]
    solved = solved.movedim(1, 0) & live
    res = result.movedim(-1, 0).contiguous()  # [2, F]
    distance = torch.zeros_like(res[0])
    for i in range(k_lines - i0):  # sequential: distance and result change
        violation = ex[i] * (py[i] - res[1]) - ey[i] * (px[i] - res[0])
        need = live[i] & (violation > distance)
        take = need & solved[i]
        res = torch.where(take, new[i], res)
        distance = torch.where(need, torch.where(take, new_distance[i], violation), distance)
    return res.movedim(0, -1)


def _gather(x: torch.Tensor, idx: torch.Tensor) -> torch.Tensor:
    """``x [B, N, S, 2]`` (possibly expanded), ``idx [B, N, k]`` -> ``[B, N, k, 2]``."""
    return torch.gather(x, 2, idx[..., None].expand(*idx.shape, x.shape[-1]))


def orca_velocity(
    pos: torch.Tensor,
    vel: torch.Tensor,
    pref_vel: torch.Tensor,
    live: torch.Tensor,
    segments: torch.Tensor | None,
    pillars: torch.Tensor | None,
    radius: float,
    max_speed: float,
    time_horizon: float = TIME_HORIZON,
    time_horizon_obst: float = 1.0,
    dt: float = 1.0 / 12.0,
    neighbour_dist: float = NEIGHBOUR_DIST,
    max_neighbours: int = MAX_NEIGHBOURS,
    *,
    max_segments: int = MAX_SEGMENTS,
    max_pillars: int = MAX_PILLARS,
    pillar_radius: float | None = None,
) -> torch.Tensor:
    """ORCA velocities of every agent of a batch of environments.

    Args:
        pos: ``[B, N, 2]`` positions [m].
        vel: ``[B, N, 2]`` current velocities [m/s].
        pref_vel: ``[B, N, 2]`` preferred velocities (e.g. :func:`preferred_velocity`).
        live: ``[B, N]`` bool; agents that are not live get velocity 0 and are not neighbours.
        segments: ``[S, 4]`` wall segments (x1, y1, x2, y2) shared by all environments, or None.
        pillars: ``[B, P, 2]`` pillar centres per environment, or None.
        radius: agent radius [m].
        max_speed: speed limit [m/s].
        time_horizon: agent-agent time horizon tau [s].
        time_horizon_obst: time horizon for walls and pillars [s].
        dt: decision time step [s] (collision case of the ORCA lines).
        neighbour_dist: agents farther than this [m] are ignored.
        max_neighbours: at most this many nearest agents give constraints.
        max_segments: at most this many nearest wall segments within reach give constraints.
        max_pillars: at most this many nearest pillars within reach give constraints.
        pillar_radius: pillar radius [m]; defaults to ``radius`` (pillars are agent-sized).
    Returns:
        ``[B, N, 2]`` new velocities, ``|v| <= max_speed``.
    """
    b, n, _ = pos.shape
    m = b * n
    dtype, device = pos.dtype, pos.device
    pillar_radius = radius if pillar_radius is None else pillar_radius
    reach = time_horizon_obst * max_speed + radius
    vel_ = vel[:, :, None, :]  # [B, N, 1, 2]
    points, directions, valids = [], [], []

    # walls: closest-point half-planes (see module docstring)
    if segments is not None and segments.shape[0] > 0 and max_segments > 0:
        seg = segments.to(device=device, dtype=dtype)
        a, ab = seg[:, :2], seg[:, 2:] - seg[:, :2]  # [S, 2]
        t = _dot(pos[:, :, None, :] - a, ab) / _dot(ab, ab).clamp_min(1e-12)
        off = a + t.clamp(0, 1)[..., None] * ab - pos[:, :, None, :]  # [B, N, S, 2] agent -> q
        dist = off.norm(dim=-1)
        k = min(seg.shape[0], max_segments)
        d_sel, idx = torch.topk(dist, k, dim=-1, largest=False)  # [B, N, k] ascending
        off_sel = _gather(off, idx)
        seg_len = ab.norm(dim=-1, keepdim=True).clamp_min(1e-12)
        normal_sel = (torch.stack([-ab[:, 1], ab[:, 0]], -1) / seg_len)[idx]  # centre on segment
        nrm = torch.where(
            (d_sel > 1e-9)[..., None], off_sel / d_sel.clamp_min(1e-9)[..., None], normal_sel
        )
        points.append(nrm * ((d_sel - radius) / time_horizon_obst)[..., None])
        directions.append(torch.stack([-nrm[..., 1], nrm[..., 0]], -1))
        valids.append(d_sel < reach)

    # pillars: static discs, full responsibility
    if pillars is not None and pillars.shape[1] > 0 and max_pillars > 0:
        rel = pillars.to(device=device, dtype=dtype)[:, None, :, :] - pos[:, :, None, :]
        dist = rel.norm(dim=-1)  # [B, N, P]
        k = min(pillars.shape[1], max_pillars)
        d_sel, idx = torch.topk(dist, k, dim=-1, largest=False)
        rel_sel = _gather(rel, idx)
        p, d = _orca_lines(
            rel_sel, vel_, vel_, radius + pillar_radius, 1.0 / time_horizon_obst, 1.0 / dt, 1.0
        )
        points.append(p)
        directions.append(d)
        valids.append(d_sel < reach + pillar_radius)
    n_obst = sum(p.shape[2] for p in points)

    # agents: nearest live neighbours, reciprocal
    k = min(max_neighbours, n - 1)
    if k > 0 and n >= spatial.PAIRS_GRID_MIN:  # large crowds: the simulator's cell lists
        d_sel, idx = _grid_neighbours(pos, live, k, neighbour_dist)  # [B, N, k]
        d_sel = torch.where(d_sel < neighbour_dist**2, d_sel, float("inf"))
        idx = idx.clamp(0, n - 1)  # empty slots: any index, masked by d_sel = inf
        rows = (torch.arange(b, device=device)[:, None, None] * n + idx).view(-1)
        other = torch.cat([pos, vel], -1).view(-1, 4).index_select(0, rows).view(b, n, k, 4)
        rel_sel = other[..., :2] - pos[:, :, None, :]
        vel_j = other[..., 2:]
    elif k > 0:
        rel = pos[:, None, :, :] - pos[:, :, None, :]  # [B, N(i), N(j), 2] p_j - p_i
        dist_sq = _dot(rel, rel)
        eye = torch.eye(n, dtype=torch.bool, device=device)
        ok = live[:, :, None] & live[:, None, :] & ~eye & (dist_sq < neighbour_dist**2)
        d_sel, idx = torch.topk(
            torch.where(ok, dist_sq, torch.full_like(dist_sq, float("inf"))),
            k,
            dim=-1,
            largest=False,
        )
        rel_sel = _gather(rel, idx)
        vel_j = _gather(vel[:, None, :, :].expand(b, n, n, 2), idx)
    if k > 0:
        p, d = _orca_lines(
            rel_sel, vel_ - vel_j, vel_, 2 * radius, 1.0 / time_horizon, 1.0 / dt, 0.5
        )
        points.append(p)
        directions.append(d)
        valids.append(torch.isfinite(d_sel))

    opt = pref_vel.reshape(m, 2)
    if points:
        valid = torch.cat(valids, 2).reshape(m, -1) & live.reshape(m, 1)  # [M, K]
        lines = torch.cat([torch.cat(points, 2), torch.cat(directions, 2)], -1).reshape(m, -1, 4)
    else:
        valid, lines = live.new_zeros(m, 0), opt.new_zeros(m, 0, 4)
    # compact: valid lines first, order kept (walls, pillars, agents), then drop the columns that
    # are invalid for every agent (most wall and pillar slots are out of reach)
    n_obst_valid = valid[:, :n_obst].sum(1)  # [M] hard lines per agent
    order = torch.argsort((~valid).to(torch.uint8), dim=1, stable=True)
    k_lines = int(valid.sum(1).max()) if m > 0 and valid.shape[1] > 0 else 0
    order = order[:, :k_lines]
    valid = torch.gather(valid, 1, order)
    lines = torch.gather(lines, 1, order[..., None].expand(-1, -1, 4))
    # invalid slots become harmless finite lines (they are masked everywhere anyway)
    harmless = torch.tensor([0.0, 0.0, 1.0, 0.0], dtype=dtype, device=device)
    lines = torch.where(valid[..., None], lines, harmless)
    point, direction = lines[..., :2], lines[..., 2:]

    # agents whose preferred velocity (clipped to the disc) violates no line keep it: LP2 starts
    # there and never moves; only the others run the LP (about half of them in crowd1000)
    speed = opt.norm(dim=-1, keepdim=True)
    result = torch.where(speed > max_speed, opt / speed.clamp_min(1e-30) * max_speed, opt)
    violation = direction[..., 0] * (point[..., 1] - result[:, None, 1]) - direction[..., 1] * (
        point[..., 0] - result[:, None, 0]
    )  # [M, K] det(d_k, p_k - result)
    rows = (valid & (violation > 0)).any(1).nonzero().squeeze(1)
    fail = torch.full((m,), k_lines, dtype=torch.long, device=device)
    if rows.numel():
        result[rows], fail[rows] = _linear_program2(
            point[rows], direction[rows], valid[rows], max_speed, opt[rows], False
        )
    failing = fail < k_lines
    if bool(failing.any()):
        rows = failing.nonzero().squeeze(1)
        result[rows] = _linear_program3(
            point[rows],
            direction[rows],
            valid[rows],
            n_obst_valid[rows],
            fail[rows],
            max_speed,
            result[rows],
        )
    # float32 round-off can leave a result a hair outside the speed disc
    speed = result.norm(dim=-1, keepdim=True)
    result = result * (max_speed / speed.clamp_min(1e-30)).clamp(max=1.0)
    return torch.where(live[..., None], result.reshape(b, n, 2), 0.0)


def _grid_neighbours(pos: torch.Tensor, live: torch.Tensor, k: int, reach: float):
    """The ``k`` nearest other live agents within ``reach`` from the cell lists
    (:func:`crowdexp.sim.spatial.knn`): squared distances (inf for empty slots) and indices
    ``[B, N, k]``, as the dense top-k gives them (up to the order of ties)."""
    b, n, _ = pos.shape
    points = pos.masked_fill(~live[..., None], math.nan)
    seen = points.reshape(-1, 2)
    seen = seen[seen[:, 0].isfinite()]
    density = 1e-3
    if seen.shape[0] > 1:
        span = (seen.amax(0) - seen.amin(0)).clamp_min(1.0).tolist()
        density = seen.shape[0] / (b * span[0] * span[1])
    cell = spatial.knn_cell(k, density, reach)
    return spatial.knn(points, pos, torch.arange(n, device=pos.device), k, reach, cell)
