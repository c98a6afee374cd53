"""ORCA and social-force baselines, driven by a tiny integrator defined here (no simulator); the
three baselines as registered policies: their parameters (defaults, contracts, the command
line's ``policy.<param>=``) and their velocities in the simulator against explicit calls."""

from __future__ import annotations

import math

import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st

from crowdexp.baselines import (
    cfsm_velocity,
    orca_velocity,
    preferred_velocity,
    social_force_velocity,
    velocity_to_cart_vel_action,
)

R = 0.2  # agent radius [m]
DT = 1.0 / 12.0
SUBSTEPS = 10
V_MAX = 2.0
GOAL_TOL = 0.5  # done within this distance of the goal [m]
ARENA = torch.tensor(
    [[-10.0, -10.0, 10.0, -10.0], [10.0, -10.0, 10.0, 10.0], [10.0, 10.0, -10.0, 10.0]]
    + [[-10.0, 10.0, -10.0, -10.0]]
)


def _orca(pos, vel, goal, live, segments, pillars):
    pref = preferred_velocity(pos, goal, 1.33)
    return orca_velocity(pos, vel, pref, live, segments, pillars, R, V_MAX)


def _social_force(pos, vel, goal, live, segments, pillars):
    return social_force_velocity(pos, vel, goal, live, segments, pillars, R)


def _segment_distance(pos: torch.Tensor, segments: torch.Tensor) -> torch.Tensor:
    """``[B, N, 2]``, ``[S, 4]`` -> ``[B, N, S]`` distance to each segment."""
    a, ab = segments[:, :2], segments[:, 2:] - segments[:, :2]
    t = (((pos[:, :, None] - a) * ab).sum(-1) / (ab * ab).sum(-1)).clamp(0, 1)
    return (a + t[..., None] * ab - pos[:, :, None]).norm(dim=-1)


def _run(policy, pos, goal, segments=None, pillars=None, decisions=200):
    """Test integrator: hold the velocity for 10 substeps, push overlapping live discs apart
    (equal shares, walls untouched), done within GOAL_TOL of the goal, then frozen and not live.

    Returns ``(done_step [B, N], min pair distance, min wall distance, trajectory [T+1, B, N, 2])``,
    distances measured after each substep *before* the push.
    """
    b, n, _ = pos.shape
    vel = torch.zeros_like(pos)
    live = torch.ones(b, n, dtype=torch.bool)
    done_step = torch.full((b, n), -1)
    eye = torch.eye(n, dtype=torch.bool)
    min_pair, min_wall = math.inf, math.inf
    traj = [pos]
    for step in range(decisions):
        vel = torch.where(live[..., None], policy(pos, vel, goal, live, segments, pillars), 0.0)
        for _ in range(SUBSTEPS):
            pos = pos + vel * (DT / SUBSTEPS)
            diff = pos[:, :, None] - pos[:, None]  # [B, N, N, 2]
            dist = diff.norm(dim=-1)
            pair = live[:, :, None] & live[:, None] & ~eye
            if pair.any():
                min_pair = min(min_pair, dist[pair].min().item())
            if segments is not None:
                min_wall = min(min_wall, _segment_distance(pos, segments)[live].min().item())
            overlap = torch.where(pair, (2 * R - dist).clamp_min(0), 0.0)
            push = 0.5 * overlap[..., None] * diff / dist.clamp_min(1e-9)[..., None]
            pos = pos + push.sum(2)
        traj.append(pos)
        arrived = live & ((pos - goal).norm(dim=-1) < GOAL_TOL)
        done_step = torch.where(arrived, step, done_step)
        live = live & ~arrived
        if not live.any():
            break
    return done_step, min_pair, min_wall, torch.stack(traj)


def _circle(b: int, n: int = 12, radius: float = 4.0, noise: float = 0.3, seed: int = 0):
    g = torch.Generator().manual_seed(seed)
    ang = 2 * math.pi * torch.arange(n) / n
    ring = radius * torch.stack([ang.cos(), ang.sin()], -1).expand(b, n, 2)
    start = ring + noise * (2 * torch.rand(b, n, 2, generator=g) - 1)
    goal = -ring + noise * (2 * torch.rand(b, n, 2, generator=g) - 1)
    return start, goal


def test_preferred_velocity():
    # goal (3, 4) at 5 m: full speed 1.33 along (0.6, 0.8); at 0.25 m: half speed; at the goal: 0
    pos = torch.zeros(1, 3, 2)
    goal = torch.tensor([[[3.0, 4.0], [0.15, 0.2], [0.0, 0.0]]])
    expected = torch.tensor([[[0.798, 1.064], [0.399, 0.532], [0.0, 0.0]]])
    torch.testing.assert_close(preferred_velocity(pos, goal, 1.33), expected)


def test_orca_head_on_pass():
    pos = torch.tensor([[[-3.0, 0.0], [3.0, 0.0]]])
    goal = pos.flip(1)
    done, min_pair, _, _ = _run(_orca, pos, goal)
    assert (done >= 0).all()
    assert min_pair >= 2 * R - 0.01


@pytest.mark.parametrize("policy", [_orca, _social_force], ids=["orca", "social_force"])
def test_circle_swap_arrives(policy):
    pos, goal = _circle(b=3)
    done, min_pair, min_wall, _ = _run(policy, pos, goal, segments=ARENA)
    assert (done >= 0).all(), done
    assert min_wall > R
    if policy is _orca:
        assert min_pair >= 2 * R - 0.02


@pytest.mark.parametrize("policy", [_orca, _social_force], ids=["orca", "social_force"])
@pytest.mark.parametrize("start_x, goal_x", [(0.0, 0.0), (-1.0, 1.5), (2.0, 6.0)])
def test_never_crosses_wall(policy, start_x, goal_x):
    """Goal behind a wall y = 2, |x| <= 3: the agent stops short of it or slides past its end."""
    wall = torch.tensor([[-3.0, 2.0, 3.0, 2.0]])
    pos = torch.tensor([[[start_x, 0.0]]])
    goal = torch.tensor([[[goal_x, 5.0]]])
    done, _, min_wall, traj = _run(policy, pos, goal, segments=wall, decisions=150)
    y, x = traj[..., 1], traj[..., 0]
    crossed = (y > 2.0) & (x.abs() < 3.0)
    assert not crossed.any()
    assert min_wall >= R - 1e-3
    if goal_x > 3.5:  # goal beyond the segment's end: the agent slides around it
        assert (done >= 0).all()


def _lines(*lines):
    """``(px, py, dx, dy), ...`` -> point, direction ``[1, K, 2]`` and valid ``[1, K]`` (float64);
    the feasible side of a line is left of its direction."""
    t = torch.tensor(lines, dtype=torch.float64)[None]
    return t[..., :2], t[..., 2:], torch.ones(t.shape[:2], dtype=torch.bool)


def test_orca_linear_programs_by_hand():
    from crowdexp.baselines.orca import _linear_program2, _linear_program3

    # x <= 0.5 (point (0.5, 0), direction (0, 1)) and y <= 0.2 (point (0, 0.2), direction
    # (-1, 0)), speed disc of radius 2, preferred (1, 0.6): the first line moves the result to
    # (0.5, 0.6), the second to its point nearest the preference with x <= 0.5: (0.5, 0.2)
    point, direction, valid = _lines((0.5, 0.0, 0.0, 1.0), (0.0, 0.2, -1.0, 0.0))
    opt = torch.tensor([[1.0, 0.6]], dtype=torch.float64)
    result, fail = _linear_program2(point, direction, valid, 2.0, opt, False)
    assert result.tolist() == [[0.5, 0.2]] and fail.tolist() == [2]
    # x <= -3 lies outside the disc: LP2 fails at line 0 and keeps (0.1, 0); LP3 minimises the
    # violation: the disc's point farthest into the half-plane, (-2, 0)
    point, direction, valid = _lines((-3.0, 0.0, 0.0, 1.0))
    opt = torch.tensor([[0.1, 0.0]], dtype=torch.float64)
    result, fail = _linear_program2(point, direction, valid, 2.0, opt, False)
    assert result.tolist() == [[0.1, 0.0]] and fail.tolist() == [0]
    three = _linear_program3(point, direction, valid, torch.tensor([0]), fail, 2.0, result)
    assert three.tolist() == [[-2.0, 0.0]]
    # x <= -1 and x >= 1 (point (1, 0), direction (0, -1)) contradict: LP2 moves to (-1, 0) and
    # fails at line 1 (parallel, opposite); LP3 projects line 0 onto line 1 (the mid-line x = 0,
    # direction (0, 1)) and walks along it as far as the disc allows against line 1's inward
    # normal (1, 0), which is perpendicular, so towards t_left: (0, -2), violating both by 1
    point, direction, valid = _lines((-1.0, 0.0, 0.0, 1.0), (1.0, 0.0, 0.0, -1.0))
    opt = torch.zeros(1, 2, dtype=torch.float64)
    result, fail = _linear_program2(point, direction, valid, 2.0, opt, False)
    assert result.tolist() == [[-1.0, 0.0]] and fail.tolist() == [1]
    three = _linear_program3(point, direction, valid, torch.tensor([0]), fail, 2.0, result)
    assert three.tolist() == [[0.0, -2.0]]
    # the same two lines with line 0 hard (a wall): the projected LP keeps x <= -1 as it is and
    # goes along line 1's inward normal (1, 0) from (2, 0) back onto x = -1, perpendicular to
    # it, so towards t_left = -sqrt(2^2 - 1^2): (-1, -sqrt 3)
    three = _linear_program3(point, direction, valid, torch.tensor([1]), fail, 2.0, result)
    assert three[0].tolist() == pytest.approx([-1.0, -math.sqrt(3.0)], abs=1e-12)


def test_orca_no_neighbours_returns_clipped_preference():
    pos = torch.tensor([[[0.0, 0.0], [20.0, 0.0], [0.3, 0.0]], [[1.0, 1.0], [-8.0, 3.0], [1, 1.3]]])
    pref = torch.tensor([[[3.0, 4.0], [0.5, -0.2], [1.0, 0.0]], [[0.0, 0.0], [-1.9, 0.1], [1, 0]]])
    live = torch.tensor([[True, True, False], [True, True, False]])  # dead agents are no neighbours
    out = orca_velocity(pos, torch.zeros_like(pos), pref, live, None, None, R, V_MAX)
    expected = pref * (V_MAX / pref.norm(dim=-1, keepdim=True).clamp_min(1e-9)).clamp(max=1)
    torch.testing.assert_close(out[:, :2], expected[:, :2])
    assert (out[:, 2] == 0).all()  # not live -> zero velocity


def test_batch_envs_are_independent():
    pos, goal = _circle(b=4, seed=3)
    vel = 0.5 * torch.randn(pos.shape, generator=torch.Generator().manual_seed(1))
    live = torch.rand(4, 12, generator=torch.Generator().manual_seed(2)) > 0.2
    pillars = torch.tensor([[[0.0, 0.0], [1.0, 0.5]]]).expand(4, 2, 2)
    for policy in (_orca, _social_force):
        full = policy(pos, vel, goal, live, ARENA, pillars)
        for i in range(4):
            one = policy(
                pos[i : i + 1],
                vel[i : i + 1],
                goal[i : i + 1],
                live[i : i + 1],
                ARENA,
                pillars[i : i + 1],
            )
            torch.testing.assert_close(full[i : i + 1], one, atol=1e-5, rtol=1e-5)


def test_deterministic():
    pos, goal = _circle(b=2, seed=5)
    pos = pos * 0.3  # a dense crowd: LP3 runs for some agents
    vel = torch.randn(pos.shape, generator=torch.Generator().manual_seed(4))
    live = torch.ones(2, 12, dtype=torch.bool)
    pillars = torch.tensor([[[0.0, 0.0]], [[0.5, 0.5]]])
    for policy in (_orca, _social_force):
        a = policy(pos, vel, goal, live, ARENA, pillars)
        b = policy(pos.clone(), vel.clone(), goal.clone(), live.clone(), ARENA.clone(), pillars)
        assert torch.equal(a, b)


@settings(max_examples=25, deadline=None)
@given(seed=st.integers(0, 10_000), n=st.integers(1, 20), scale=st.floats(0.2, 3.0))
def test_outputs_finite_and_bounded(seed, n, scale):
    g = torch.Generator().manual_seed(seed)
    pos = scale * torch.randn(2, n, 2, generator=g)
    vel = 2 * torch.randn(2, n, 2, generator=g)
    goal = 3 * torch.randn(2, n, 2, generator=g)
    live = torch.rand(2, n, generator=g) > 0.1
    pillars = scale * torch.randn(2, 3, 2, generator=g)
    for policy in (_orca, _social_force):
        out = policy(pos, vel, goal, live, ARENA, pillars)
        assert torch.isfinite(out).all()
        assert (out.norm(dim=-1) <= V_MAX + 1e-4).all()
        assert (out[~live] == 0).all()


def test_cart_vel_action_round_trip():
    g = torch.Generator().manual_seed(0)
    v = torch.randn(3, 7, 2, generator=g)
    v = v / v.norm(dim=-1, keepdim=True) * torch.rand(3, 7, 1, generator=g) * V_MAX * 0.999
    v[0, 0] = 0.0
    a = velocity_to_cart_vel_action(v, V_MAX)
    norm = a.norm(dim=-1, keepdim=True)
    back = V_MAX * torch.where(norm > 0, a / norm.clamp_min(1e-12) * torch.tanh(norm), 0.0)
    torch.testing.assert_close(back, v, atol=1e-5, rtol=1e-4)
    assert (a[0, 0] == 0).all()
    # at or above v_max: finite, direction kept
    big = velocity_to_cart_vel_action(torch.tensor([[[3.0, 0.0]]]), V_MAX)
    assert torch.isfinite(big).all() and big[0, 0, 0] > 5


# --- scalar reference: a line-by-line port of RVO2's Agent::computeNewVelocity (floats) ---------

EPS = 1e-5


def _ref_lp1(lines, no, radius, opt, dir_opt):
    (px, py), (dx, dy) = lines[no]
    dot = px * dx + py * dy
    disc = dot * dot + radius * radius - (px * px + py * py)
    if disc < 0:
        return None
    t_left, t_right = -dot - math.sqrt(disc), -dot + math.sqrt(disc)
    for (qx, qy), (ex, ey) in lines[:no]:
        denom = dx * ey - dy * ex
        numer = ex * (py - qy) - ey * (px - qx)
        if abs(denom) <= EPS:
            if numer < 0:
                return None
            continue
        if denom >= 0:
            t_right = min(t_right, numer / denom)
        else:
            t_left = max(t_left, numer / denom)
        if t_left > t_right:
            return None
    if dir_opt:
        t = t_right if opt[0] * dx + opt[1] * dy > 0 else t_left
    else:
        t = min(max(dx * (opt[0] - px) + dy * (opt[1] - py), t_left), t_right)
    return (px + t * dx, py + t * dy)


def _ref_lp2(lines, radius, opt, dir_opt):
    norm = math.hypot(*opt)
    if dir_opt:
        res = (opt[0] * radius, opt[1] * radius)
    elif norm > radius:
        res = (opt[0] / norm * radius, opt[1] / norm * radius)
    else:
        res = opt
    for i, ((px, py), (dx, dy)) in enumerate(lines):
        if dx * (py - res[1]) - dy * (px - res[0]) > 0:
            new = _ref_lp1(lines, i, radius, opt, dir_opt)
            if new is None:
                return i, res
            res = new
    return len(lines), res


def _ref_lp3(lines, n_obst, begin, radius, res):
    distance = 0.0
    for i in range(begin, len(lines)):
        (px, py), (dx, dy) = lines[i]
        if dx * (py - res[1]) - dy * (px - res[0]) <= distance:
            continue
        proj = list(lines[:n_obst])
        for (qx, qy), (ex, ey) in lines[n_obst:i]:
            det = dx * ey - dy * ex
            if abs(det) <= EPS:
                if dx * ex + dy * ey > 0:
                    continue
                point = (0.5 * (px + qx), 0.5 * (py + qy))
            else:
                s = (ex * (py - qy) - ey * (px - qx)) / det
                point = (px + s * dx, py + s * dy)
            nx, ny = ex - dx, ey - dy
            norm = math.hypot(nx, ny)
            proj.append((point, (nx / norm, ny / norm)))
        fail, new = _ref_lp2(proj, radius, (-dy, dx), True)
        if fail == len(proj):
            res = new
        distance = dx * (py - res[1]) - dy * (px - res[0])
    return res


def _ref_disc_line(rel_pos, rel_vel, vel, r, tau, dt, resp):
    (x, y), (vx, vy) = rel_pos, rel_vel
    dist_sq = x * x + y * y
    if dist_sq > r * r:
        wx, wy = vx - x / tau, vy - y / tau
        w_sq, dot1 = wx * wx + wy * wy, wx * x + wy * y
        if dot1 < 0 and dot1 * dot1 > r * r * w_sq:
            wl = math.sqrt(w_sq)
            d = (wy / wl, -wx / wl)
            u = ((r / tau - wl) * wx / wl, (r / tau - wl) * wy / wl)
        else:
            leg = math.sqrt(dist_sq - r * r)
            if x * wy - y * wx > 0:
                d = ((x * leg - y * r) / dist_sq, (x * r + y * leg) / dist_sq)
            else:
                d = (-(x * leg + y * r) / dist_sq, -(-x * r + y * leg) / dist_sq)
            dot2 = vx * d[0] + vy * d[1]
            u = (dot2 * d[0] - vx, dot2 * d[1] - vy)
    else:
        wx, wy = vx - x / dt, vy - y / dt
        wl = math.hypot(wx, wy)
        d = (wy / wl, -wx / wl)
        u = ((r / dt - wl) * wx / wl, (r / dt - wl) * wy / wl)
    return (vel[0] + resp * u[0], vel[1] + resp * u[1]), d


def _ref_orca(pos, vel, pref, pillars, i, tau=2.0, tau_obst=1.0, dt=DT, n_max=10, dist_max=5.0):
    """RVO2 for agent i of one environment (all live), pillars as static discs, no walls."""
    p, v = pos[i], vel[i]
    lines = []
    near = sorted((math.dist(p, c), c) for c in pillars)
    for d, c in near[:6]:
        if d < tau_obst * V_MAX + 2 * R:
            rel = (c[0] - p[0], c[1] - p[1])
            lines.append(_ref_disc_line(rel, v, v, 2 * R, tau_obst, dt, 1.0))
    n_obst = len(lines)
    others = sorted((math.dist(p, q), j) for j, q in enumerate(pos) if j != i)
    for d, j in others[:n_max]:
        if d < dist_max:
            rel = (pos[j][0] - p[0], pos[j][1] - p[1])
            rel_vel = (v[0] - vel[j][0], v[1] - vel[j][1])
            lines.append(_ref_disc_line(rel, rel_vel, v, 2 * R, tau, dt, 0.5))
    fail, res = _ref_lp2(lines, V_MAX, pref[i], False)
    if fail < len(lines):
        res = _ref_lp3(lines, n_obst, fail, V_MAX, res)
    return res


@pytest.mark.parametrize("seed", range(6))
def test_orca_matches_scalar_rvo2_port(seed):
    """Dense random scenes (LP3 runs often) in float64 against the scalar port above."""
    g = torch.Generator().manual_seed(seed)
    n = 14
    pos = 1.2 * torch.randn(1, n, 2, generator=g, dtype=torch.float64)
    vel = 1.5 * torch.randn(1, n, 2, generator=g, dtype=torch.float64)
    pref = 1.5 * torch.randn(1, n, 2, generator=g, dtype=torch.float64)
    pillars = torch.randn(1, 3, 2, generator=g, dtype=torch.float64)
    live = torch.ones(1, n, dtype=torch.bool)
    out = orca_velocity(pos, vel, pref, live, None, pillars, R, V_MAX)
    pl, vl, fl, cl = pos[0].tolist(), vel[0].tolist(), pref[0].tolist(), pillars[0].tolist()
    ref = torch.tensor([_ref_orca(pl, vl, fl, cl, i) for i in range(n)], dtype=torch.float64)
    torch.testing.assert_close(out[0], ref, atol=1e-9, rtol=1e-9)


@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs a CUDA GPU")
def test_cuda_matches_cpu():
    """Same answers on the GPU: float64 (the LP branches are then the same), float32 smoke."""
    pos, goal = _circle(b=4, n=30, radius=3.0, noise=0.1, seed=7)
    vel = preferred_velocity(pos, goal)
    live = torch.rand(4, 30, generator=torch.Generator().manual_seed(8)) > 0.1
    pillars = torch.tensor([[[0.0, 0.0], [1.0, 1.0]]]).expand(4, 2, 2)
    dev = torch.device("cuda")
    for policy in (_orca, _social_force):
        args = (pos, vel, goal, live, ARENA, pillars)
        cpu = policy(*(a.double() if a.is_floating_point() else a for a in args))
        gpu = policy(
            *(a.to(dev, torch.float64) if a.is_floating_point() else a.to(dev) for a in args)
        )
        assert gpu.device.type == "cuda"
        torch.testing.assert_close(gpu.cpu(), cpu, atol=1e-6, rtol=1e-6)
        gpu32 = policy(*(a.to(dev) for a in args))
        assert torch.isfinite(gpu32).all() and (gpu32.norm(dim=-1) <= V_MAX + 1e-4).all()


@pytest.mark.parametrize("model", ["orca", "social_force"])
def test_large_crowds_use_cell_lists_with_the_dense_result(model, monkeypatch):
    from crowdexp.baselines import orca as orca_module
    from crowdexp.baselines import social_force as sf_module
    from crowdexp.sim import spatial

    g = torch.Generator().manual_seed(0)
    n = spatial.PAIRS_GRID_MIN + 100
    pos = torch.rand(2, n, 2, generator=g) * 30 - 15
    vel = torch.randn(2, n, 2, generator=g) * 0.5
    goal = torch.rand(2, n, 2, generator=g) * 30 - 15
    live = torch.rand(2, n, generator=g) > 0.1
    seg = torch.tensor([[-16.0, -16.0, 16.0, -16.0]])

    def run():
        if model == "orca":
            pref = orca_module.preferred_velocity(pos, goal)
            return orca_module.orca_velocity(pos, vel, pref, live, seg, None, 0.21, 2.0)
        return sf_module.social_force_velocity(pos, vel, goal, live, seg, None, 0.2)

    cells = run()
    monkeypatch.setattr(spatial, "PAIRS_GRID_MIN", 10**9)  # every pair
    assert torch.allclose(cells, run(), atol=1e-4)


# ----------------------------------------------------------- the registered policies' parameters
# the documented defaults (docs/baselines.md, the models' docstrings); a changed default fails
DOCUMENTED = {
    "orca": dict(desired_speed=1.33, slow_radius=0.5, safety_margin=0.01, max_speed=2.0,
                 time_horizon=2.0, time_horizon_obst=0.5, neighbour_dist=5.0, max_neighbours=10,
                 max_segments=6, max_pillars=6),
    "social_force": dict(desired_speed=1.33, relaxation_time=0.3, agent_strength=10.0,
                         agent_range=0.2, wall_strength=10.0, wall_range=0.15, anisotropy=1.0,
                         slow_radius=0.5, max_speed=2.0),
    "cfsm": dict(desired_speed=1.33, time_gap=1.0, agent_length=0.3, neighbour_strength=8.0,
                 neighbour_range=0.1, wall_strength=5.0, wall_range=0.02, cutoff=3.0),
}  # fmt: skip
PARAMS = [(name, key) for name in DOCUMENTED for key in DOCUMENTED[name]]


def _explicit_velocity(name: str, env, speed=1.33) -> torch.Tensor:
    """The velocity functions called with every documented value written out, ``[B, N, 2]``."""
    s, seg, live = env.state, env.segments, ~env.state.done
    if name == "orca":
        pref = preferred_velocity(s.pos, s.goal, speed, 0.5)
        return orca_velocity(s.pos, s.vel, pref, live, seg, s.pillars, 0.2 + 0.01, 2.0, 2.0, 0.5,
                             1.0 / 12.0, 5.0, 10, max_segments=6, max_pillars=6,
                             pillar_radius=0.2)  # fmt: skip
    if name == "social_force":
        return social_force_velocity(s.pos, s.vel, s.goal, live, seg, s.pillars, 0.2, speed, 0.3,
                                     10.0, 0.2, 10.0, 0.15, 1.0 / 12.0, 2.0, anisotropy=1.0,
                                     slow_radius=0.5)  # fmt: skip
    return cfsm_velocity(s.pos, s.goal, s.heading, live, seg, s.pillars, 0.2, speed, 1.0, 8.0,
                         0.1, 5.0, 0.02, 3.0, length=0.3)  # fmt: skip


def test_the_policy_defaults_are_the_documented_values():
    from crowdexp.baselines.evaluate import policy_config, policy_names
    from crowdexp.registry import parameters
    from crowdexp.sim.reward import RewardConfig
    from crowdexp.sim.world import COMFORT_SPEED

    assert policy_names() == ("orca", "social_force", "cfsm")
    for name, values in DOCUMENTED.items():
        assert parameters(policy_config(name)) == values, name
    assert COMFORT_SPEED == RewardConfig().v_0 == 1.33  # one comfort speed


@pytest.mark.parametrize("scenario, b", [("crossway50", 1), ("circle12", 2), ("random20", 2)])
@pytest.mark.parametrize("name", list(DOCUMENTED))
def test_policy_velocities_are_the_explicit_calls(name, scenario, b):
    """Bit for bit on recorded states (walls: crossway50; pillars: random20), and the policy's
    action is that velocity as a cart_vel action; the velocity functions' own defaults too."""
    from crowdexp.baselines.evaluate import baseline_policy, policy_config
    from crowdexp.sim.env import CrowdEnv
    from crowdexp.sim.scenarios import make_scenario

    env = CrowdEnv(make_scenario(scenario), "cart_vel", b)
    policy = baseline_policy(policy_config(name), env)
    obs = env.reset(0)
    for t in range(21):
        action = policy(obs)
        if t % 10 == 0:
            v = _explicit_velocity(name, env)
            assert torch.equal(policy.velocity(env.state), v)
            assert torch.equal(action, velocity_to_cart_vel_action(v, 2.0))
            s, live = env.state, ~env.state.done
            if name == "social_force":  # its function's defaults are the documented values
                own = social_force_velocity(s.pos, s.vel, s.goal, live, env.segments, s.pillars,
                                            0.2)  # fmt: skip
                assert torch.equal(own, v)
            if name == "cfsm":
                own = cfsm_velocity(s.pos, s.goal, s.heading, live, env.segments, s.pillars, 0.2,
                                    length=0.3)  # fmt: skip
                assert torch.equal(own, v)
        obs = env.step(action)[0]


@pytest.mark.parametrize("name", list(DOCUMENTED))
def test_a_per_agent_speed_replaces_the_desired_speed(name):
    from crowdexp.baselines.evaluate import baseline_policy, policy_config
    from crowdexp.sim.env import CrowdEnv
    from crowdexp.sim.scenarios import make_scenario

    env = CrowdEnv(make_scenario("circle12"), "cart_vel", 2)
    speed = torch.linspace(0.6, 1.8, 24).view(2, 12, 1)
    policy = baseline_policy(policy_config(name), env, speed)
    obs = env.reset(0)
    for _ in range(5):
        obs = env.step(policy(obs))[0]
    assert torch.equal(policy.velocity(env.state), _explicit_velocity(name, env, speed))


def test_every_policy_parameter_has_a_doc_and_a_rule():
    from crowdexp.baselines.evaluate import policy_config, policy_names
    from crowdexp.params import check_fields, contracts

    for name in policy_names():
        cfg = policy_config(name)
        check_fields(cfg)  # the defaults keep the contracts
        for key, c in contracts(type(cfg)).items():
            assert c.doc, (name, key)
            assert key == "kind" or c.rule is not None, (name, key)


def _one_line_error(capsys, args: list[str]) -> str:
    from crowdexp.cli import main

    assert main(args) == 2, args
    err = capsys.readouterr().err.strip()
    assert err.startswith("error:") and len(err.splitlines()) == 1, err
    return err


def _bad_values(name: str, key: str) -> list[str]:
    """Values the contract of ``policy.<key>`` of ``name`` refuses: below and above its range,
    text, a fraction for an integer."""
    from crowdexp.baselines.evaluate import policy_config
    from crowdexp.params import contracts

    c = contracts(type(policy_config(name)))[key]
    low = c.rule.ge - 1 if c.rule.ge is not None else c.rule.gt
    bad = [low, c.rule.le + 1, "abc"]
    return bad + (["2.5"] if c.kind == "int" else [])


@pytest.mark.parametrize("name, key", PARAMS)
def test_bad_policy_values_are_one_line_naming_the_key_and_the_range(name, key, capsys):
    from crowdexp.baselines.evaluate import policy_config
    from crowdexp.params import contracts

    allowed = contracts(type(policy_config(name)))[key].allowed()
    for value in _bad_values(name, key):
        err = _one_line_error(capsys, ["evaluate", f"policy={name}", f"policy.{key}={value}"])
        assert f"policy.{key}=" in err and allowed in err, err


@pytest.mark.parametrize("name", list(DOCUMENTED))
def test_unknown_policy_keys_are_one_line_naming_the_allowed_keys(name, capsys):
    other = {"orca": "time_gap", "social_force": "max_neighbours", "cfsm": "anisotropy"}[name]
    for key in ("nope", "kind", other):
        err = _one_line_error(capsys, ["evaluate", f"policy={name}", f"policy.{key}=1"])
        assert f"'policy.{key}'" in err and "policy.desired_speed" in err, err
        assert all(f"policy.{k}" in err for k in DOCUMENTED[name]), err


def test_several_policies_take_only_the_parameters_they_share(capsys):
    from crowdexp.command_options import baseline_configs

    err = _one_line_error(capsys, ["validate", "fd", "policy=orca,social_force,cfsm",
                                   "policy.time_gap=0.8"])  # fmt: skip
    assert "'policy.time_gap'" in err and "orca, social_force" in err
    assert err.endswith("allowed keys (the parameters of every policy of "
                        "policy=[orca,social_force,cfsm]): policy.desired_speed")  # fmt: skip
    cfgs = baseline_configs(["orca", "social_force"], ["policy.slow_radius=0.4"], "validate")
    assert [c.slow_radius for c in cfgs.values()] == [0.4, 0.4]
    # RiMEA 1 and Juelich prescribe the walker's speed
    err = _one_line_error(capsys, ["validate", "rimea1", "policy=cfsm",
                                   "policy.desired_speed=1.0"])  # fmt: skip
    assert "policy.desired_speed" in err and "fd and bottleneck" in err
    err = _one_line_error(capsys, ["evaluate", "policy=cfsm", "policy.time_gap=0.8,0.9"])
    assert "policy.time_gap" in err and "one value" in err


def test_a_run_directory_takes_no_policy_parameters(tmp_path, capsys):
    err = _one_line_error(capsys, ["evaluate", str(tmp_path), "policy.time_gap=1"])
    assert "'policy.time_gap=1'" in err and "policy=orca|social_force|cfsm" in err


def test_the_help_lists_every_policy_parameter(capsys):
    from crowdexp.baselines.evaluate import policy_config
    from crowdexp.cli import main
    from crowdexp.params import contracts

    for command in ("evaluate", "validate"):
        assert main([command, "--help"]) == 0
        out = capsys.readouterr().out
        for name, key in PARAMS:
            c = contracts(type(policy_config(name)))[key]
            line = f"policy.{key}={DOCUMENTED[name][key]}"
            assert line in out and f"{c.doc} [{c.allowed()}]" in out, (command, line)


def test_evaluate_policy_param_from_the_command_line(capsys):
    """The command line's default is the library's default config (cfsm, circle12, 2 episodes),
    bit for bit, and close to the result measured before the parameters were options;
    ``policy.time_gap=0.8`` changes it; the JSON names the values."""
    import json

    from crowdexp.baselines.evaluate import CfsmConfig, evaluate_baseline
    from crowdexp.cli import main
    from crowdexp.config import RunConfig, with_values

    def evaluate(*extra):
        args = ["evaluate", "policy=cfsm", *extra, "scenario=circle12", "episodes=2"]
        assert main(args) == 0
        return json.loads(capsys.readouterr().out)

    default = evaluate()
    same, other = evaluate("policy.time_gap=1.0"), evaluate("policy.time_gap=0.8")
    m = default["sampled"]
    run = with_values(RunConfig(), {"scenario": "circle12", "dynamics": "cart_vel"})
    assert evaluate_baseline(CfsmConfig(), run, 2)["sampled"] == m
    # measured before the parameters were options: 45.614 J/kg, 11.526 s on one AMD EPYC; the
    # last digits depend on the CPU torch's kernels dispatch to (45.783 J/kg, 11.578 s on
    # another), so this anchor is loose and the bit-for-bit check is the one above
    assert m["energy"] == pytest.approx(45.61445426940918, rel=0.01)
    assert m["time_to_goal"] == pytest.approx(11.525867938995361, rel=0.01)
    assert m["efficiency"] == pytest.approx(1.2018597722053528, rel=0.01)
    assert same["sampled"] == m and other["sampled"] != m
    assert default["choices"]["policy.time_gap"] == 1.0
    assert other["choices"]["policy.time_gap"] == 0.8


@pytest.mark.parametrize("dynamics", ["polar_vel", "cart_acc", "polar_acc"])
def test_a_baseline_in_other_dynamics_is_refused(dynamics, capsys):
    """The baselines drive cart_vel: another dynamics= is one line naming it (it used to be
    replaced by cart_vel without a word)."""
    from crowdexp.cli import main

    args = ["evaluate", "policy=orca", f"dynamics={dynamics}", "scenario=circle6", "episodes=1"]
    assert main(args) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and f"dynamics={dynamics}" in err[0] and "cart_vel" in err[0], err


def test_one_list_of_baseline_names(capsys):
    """A policy registered in the group is known to evaluate, validate and the bench alike."""
    import json
    from dataclasses import dataclass

    from crowdexp.analysis.pedestrian.validation import check_policy, policy_label
    from crowdexp.baselines.evaluate import BaselinePolicy, policy_names
    from crowdexp.cli import main
    from crowdexp.commands.validate import ValidateOptions
    from crowdexp.params import param
    from crowdexp.registry import register, unregister

    @dataclass
    class StandConfig:
        kind: str = param("stand", "the registered baseline")
        desired_speed: float = param(0.0, "unused", ge=0, le=2)

    class Stand(BaselinePolicy):
        def velocity(self, s):
            return torch.zeros_like(s.pos)

    register("policy", "stand", StandConfig)(Stand)
    try:
        assert policy_names() == ("orca", "social_force", "cfsm", "stand")
        assert ValidateOptions().policy == list(policy_names())
        assert check_policy("stand") == "stand" and policy_label("stand") == "stand"
        args = ["evaluate", "policy=stand", "scenario=circle6", "episodes=1", "max_steps=5"]
        assert main(args) == 0
        assert json.loads(capsys.readouterr().out)["sampled"]["success_rate"] == 0.0
        err = _one_line_error(capsys, ["evaluate", "policy=boids"])
        assert "cfsm, orca, social_force, stand" in err
    finally:
        unregister("policy", "stand")
    assert policy_names() == ("orca", "social_force", "cfsm")
