"""Observation models (SPEC section 5): frame invariance, agent perception, ray stacks, shapes."""

from __future__ import annotations

import math

import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st

from crowdexp.sim.env import CrowdEnv
from crowdexp.sim.observations import (
    FRAMES,
    HybridConfig,
    RaysConfig,
    nearest_neighbours,
    perception_names,
    proprioception,
)
from crowdexp.sim.rays import cast_rays
from crowdexp.sim.scenarios import FixedLayout, make_scenario, preset_names
from crowdexp.sim.world import RADIUS, arena_segments

B, N, P, K = 2, 9, 3, 5
SIGHT = 4.0  # small enough that some neighbours are out of sight


# ---------------------------------------------------------------- random worlds (pure functions)
def _world(seed: int) -> dict[str, torch.Tensor]:
    """A random world in float64: agents, pillars, walls (arena plus random segments), some
    agents done."""
    g = torch.Generator().manual_seed(seed)

    def u(*shape, lo=-1.0, hi=1.0):
        return lo + (hi - lo) * torch.rand(*shape, generator=g, dtype=torch.float64)

    live = torch.rand(B, N, generator=g) > 0.25
    live[:, 0] = True
    extra = torch.cat([u(4, 2, lo=-8, hi=8), u(4, 2, lo=-8, hi=8)], 1)
    return {
        "pos": u(B, N, 2, lo=-5, hi=5),
        "heading": u(B, N, lo=-math.pi, hi=math.pi),
        "vel": u(B, N, 2, lo=-2, hi=2),
        "goal": u(B, N, 2, lo=-9, hi=9),
        "pillars": u(B, P, 2, lo=-5, hi=5),
        "live": live,
        "segments": torch.cat([arena_segments().double(), extra], 0),
    }


# the 10,000-agent preset takes minutes on 2 cores: in `make test`, not `make test-fast`
PRESETS = [pytest.param(p, marks=pytest.mark.slow) if p == "crowd10000" else p
           for p in preset_names()]  # fmt: skip


def _moved(w: dict, angle: float, shift: tuple[float, float]) -> dict:
    """The same world rotated by ``angle`` about the origin, then translated by ``shift``."""
    c, s = math.cos(angle), math.sin(angle)
    rot = torch.tensor([[c, -s], [s, c]], dtype=torch.float64)
    t = torch.tensor(shift, dtype=torch.float64)

    def point(x):
        return x @ rot.T + t

    seg = w["segments"]
    return {
        "pos": point(w["pos"]),
        "heading": w["heading"] + angle,
        "vel": w["vel"] @ rot.T,
        "goal": point(w["goal"]),
        "pillars": point(w["pillars"]),
        "live": w["live"],
        "segments": torch.cat([point(seg[:, :2]), point(seg[:, 2:])], 1),
    }


def _neighbours(w: dict, frame: str):
    return nearest_neighbours(
        frame, w["pos"], w["heading"], w["vel"], w["live"], w["pillars"], K, SIGHT
    )


def _rays(w: dict) -> torch.Tensor:
    """Distances ``[B, N, 21]`` of the `rays` model: agents (not oneself, not done) + pillars."""
    centres = torch.cat([w["pos"], w["pillars"]], 1)
    seen = torch.cat([w["live"], torch.ones(B, P, dtype=torch.bool)], 1)
    valid = seen[:, None].expand(B, N, N + P).clone()
    valid[:, torch.arange(N), torch.arange(N)] = False
    return cast_rays(
        w["pos"], w["heading"], 21, math.pi / 2, 4.0, w["segments"], centres, RADIUS, valid
    )


angles = st.floats(-math.pi, math.pi)
shifts = st.tuples(st.floats(-3.0, 3.0), st.floats(-3.0, 3.0))


@settings(max_examples=25, deadline=None)
@given(seed=st.integers(0, 10_000), angle=angles, shift=shifts)
def test_egocentric_features_ignore_rotation_and_translation(seed, angle, shift):
    w = _world(seed)
    m = _moved(w, angle, shift)
    ego, ego_m = (proprioception("egocentric", *(x[k] for k in KEYS)) for x in (w, m))
    torch.testing.assert_close(ego_m[..., 4:8], ego[..., 4:8])  # goal offset, velocity
    (feat, mask), (feat_m, mask_m) = _neighbours(w, "egocentric"), _neighbours(m, "egocentric")
    assert torch.equal(mask, mask_m)
    torch.testing.assert_close(feat_m, feat)
    torch.testing.assert_close(_rays(m), _rays(w))


KEYS = ("pos", "heading", "vel", "goal")


@settings(max_examples=25, deadline=None)
@given(seed=st.integers(0, 10_000), angle=angles, shift=shifts)
def test_relative_features_ignore_translation_and_turn_with_rotation(seed, angle, shift):
    w = _world(seed)
    moved = _moved(w, 0.0, shift)
    rel, rel_m = (proprioception("relative", *(x[k] for k in KEYS)) for x in (w, moved))
    torch.testing.assert_close(rel_m[..., 2:], rel[..., 2:])  # heading, goal offset, velocity
    (feat, mask), (feat_m, mask_m) = _neighbours(w, "relative"), _neighbours(moved, "relative")
    assert torch.equal(mask, mask_m)
    torch.testing.assert_close(feat_m, feat)
    # rotated: the same neighbours, with offsets and velocities rotated (R_angle x)
    feat_r, mask_r = _neighbours(_moved(w, angle, shift), "relative")
    assert torch.equal(mask, mask_r)
    c, s = math.cos(angle), math.sin(angle)
    rot = torch.tensor([[c, -s], [s, c]], dtype=torch.float64)
    expected = torch.cat([feat[..., :2] @ rot.T, feat[..., 2:] @ rot.T], -1)
    torch.testing.assert_close(feat_r, expected)


@settings(max_examples=10, deadline=None)
@given(seed=st.integers(0, 10_000), shift=shifts)
def test_absolute_neighbours_move_with_the_world(seed, shift):
    w = _world(seed)
    feat, mask = _neighbours(w, "absolute")
    feat_m, mask_m = _neighbours(_moved(w, 0.0, shift), "absolute")
    assert torch.equal(mask, mask_m)
    t = torch.tensor(shift, dtype=torch.float64) / 10.0  # POS_SCALE
    torch.testing.assert_close(feat_m[..., :2], (feat[..., :2] + t) * mask[..., None])
    torch.testing.assert_close(feat_m[..., 2:], feat[..., 2:])


def _rot90(xy):
    """(x, y) -> (-y, x): exact in floating point."""
    xy = torch.as_tensor(xy, dtype=torch.float32)
    return torch.stack([-xy[..., 1], xy[..., 0]], -1)


def test_env_observations_ignore_a_quarter_turn_of_the_world():
    # A hand-placed world with blocks and pillars, and the same world turned by 90 degrees
    # (boxes stay axis-aligned). polar_vel actions are egocentric, so both worlds evolve alike.
    start = [[-6.0, -1.0], [-5.0, 0.8], [-3.5, -0.2], [1.0, -6.0], [0.3, -4.5], [-0.8, -3.0]]
    goal = [[8.0, 0.0], [8.0, 1.0], [8.0, -1.0], [0.0, 8.0], [1.0, 8.0], [-1.0, 8.0]]
    heading = [0.1, -0.2, 0.3, 1.4, 1.7, 1.5]
    pillars = [[-1.0, 0.5], [0.5, -1.2]]
    boxes = torch.tensor(
        [[2.0, 2.0, 10.0, 10.0], [-10.0, -10.0, -2.0, -2.0], [3.0, -6.0, 5.0, -3.0]]
    )
    turned_boxes = torch.stack([-boxes[:, 3], boxes[:, 0], -boxes[:, 1], boxes[:, 2]], -1)
    worlds = [
        FixedLayout(start, goal, heading, pillars, boxes),
        FixedLayout(
            _rot90(start), _rot90(goal), torch.tensor(heading) + math.pi / 2, _rot90(pillars),
            turned_boxes,
        ),
    ]  # fmt: skip
    g = torch.Generator().manual_seed(0)
    actions = [torch.randn(1, 6, 2, generator=g) + torch.tensor([0.0, 1.0]) for _ in range(4)]
    for perception in perception_names():
        envs = [CrowdEnv(w, "polar_vel", perception=perception) for w in worlds]
        obs = [e.reset(0) for e in envs]
        for a in [None, *actions]:
            if a is not None:
                obs = [e.step(a)[0] for e in envs]
            # float32: velocity = displacement / (1/120 s) amplifies rounding to ~1e-4
            close = {"atol": 3e-4, "rtol": 0}
            torch.testing.assert_close(obs[1]["self"][..., 4:8], obs[0]["self"][..., 4:8], **close)
            for key in ("neighbours", "neighbour_mask", "rays"):
                if key in obs[0]:
                    torch.testing.assert_close(obs[1][key], obs[0][key], **close)
        assert envs[0].state.t == 4


# ------------------------------------------------------------------------- agent perception
def _line_world(dx, live=None, pillars=()):
    """Agent 0 at the origin, others on the x axis at ``dx``; B = 1. Returns (pos, heading,
    vel, live, pillars) as batched tensors."""
    pos = torch.tensor([[0.0, 0.0]] + [[x, 0.0] for x in dx])[None]
    n = pos.shape[1]
    live = torch.ones(1, n, dtype=torch.bool) if live is None else torch.tensor([live])
    return (
        pos,
        torch.zeros(1, n),
        torch.arange(2 * n, dtype=torch.float32).reshape(1, n, 2) / 10,
        live,
        torch.tensor(pillars, dtype=torch.float32).reshape(1, -1, 2),
    )


def test_neighbours_nearest_first_with_masks_and_sight_radius():
    # distances from agent 0: 3, 1, 11 (out of sight), 2, -0.5 (behind) -> 0.5, 1, 2, 3
    pos, heading, vel, live, pillars = _line_world([3.0, 1.0, 11.0, 2.0, -0.5])
    feat, mask = nearest_neighbours("relative", pos, heading, vel, live, pillars, 6, 10.0)
    assert feat.shape == (1, 6, 6, 4) and mask.shape == (1, 6, 6)
    assert mask[0, 0].tolist() == [True, True, True, True, False, False]
    assert (feat[0, 0, :4, 0] * 10).tolist() == pytest.approx([-0.5, 1.0, 2.0, 3.0])
    # velocities follow their agents: agent j has vel (2j, 2j + 1) / 10, scaled by 1 / 2 m/s
    assert (feat[0, 0, :4, 2] * 2 * 10).tolist() == pytest.approx([10.0, 4.0, 8.0, 2.0])
    assert torch.all(feat[0, 0, 4:] == 0)  # empty slots are zero
    # K smaller than the count keeps the K nearest
    feat2, mask2 = nearest_neighbours("relative", pos, heading, vel, live, pillars, 2, 10.0)
    assert mask2[0, 0].all() and (feat2[0, 0, :, 0] * 10).tolist() == pytest.approx([-0.5, 1.0])
    # the agent at x = 11 sees x = 3 (8 m), x = 2 (9 m) and x = 1 (10 m: the radius is
    # inclusive), not the origin (11 m) nor x = -0.5 (11.5 m)
    assert mask[0, 3].sum() == 3
    assert (-feat[0, 3, :3, 0] * 10).tolist() == pytest.approx([8.0, 9.0, 10.0])


def test_random_worlds_are_ordered_nearest_first():
    w = _world(7)
    feat, mask = nearest_neighbours(
        "relative", w["pos"], w["heading"], w["vel"], w["live"], w["pillars"], N + P, 100.0
    )
    d = (feat[..., :2] * 10).norm(dim=-1).masked_fill(~mask, math.inf)
    assert torch.all(d[..., 1:] >= d[..., :-1])
    # everyone live (but oneself) and every pillar is seen with an unlimited radius
    expected = w["live"].sum(-1, keepdim=True) - w["live"].long() + P
    assert torch.equal(mask.sum(-1), expected)


def test_done_agents_are_never_perceived():
    pos, heading, vel, _, pillars = _line_world([1.0, 2.0, 3.0])
    live = torch.tensor([[True, False, True, True]])
    feat, mask = nearest_neighbours("relative", pos, heading, vel, live, pillars, 10, 10.0)
    assert mask[0, 0].sum() == 2
    assert (feat[0, 0, :2, 0] * 10).tolist() == pytest.approx([2.0, 3.0])
    # ... nor by rays, nor by the env: agent 1 starts on its goal and is done after decision 1
    for perception in ("agents", "rays"):
        cfg = RaysConfig(n_rays=1, stack=1) if perception == "rays" else perception
        layout = FixedLayout([[0.0, 0.0], [1.0, 0.0]], [[9.0, 0.0], [1.0, 0.1]])
        env = CrowdEnv(layout, "polar_vel", perception=cfg)
        before = env.reset(0)
        after, _, done, _ = env.step(torch.zeros(1, 2, 2))
        assert done.tolist() == [[False, True]]
        if perception == "agents":
            assert before["neighbour_mask"][0, 0, 0] and not after["neighbour_mask"][0, 0].any()
        else:  # one ray straight ahead: the disc at 1 m is hit (1 - 0.8 / 4), then gone
            assert before["rays"][0, 0].tolist() == pytest.approx([1.0, 0.8])
            assert after["rays"][0, 0].tolist() == pytest.approx([0.0, 0.0])


def test_pillars_are_neighbours_in_agents_mode_only():
    layout = FixedLayout([[0.0, 0.0], [5.0, 0.0]], [[0.0, 5.0], [5.0, 5.0]], pillars=[[1.0, 1.0]])
    seen = {}
    for perception in ("agents", "hybrid"):
        env = CrowdEnv(layout, perception=perception, frame="relative")
        obs = env.reset(0)
        seen[perception] = obs["neighbours"][0, 0][obs["neighbour_mask"][0, 0]]
    # relative frame: pillar offset (1, 1) / 10, zero velocity; the other agent at (5, 0) / 10
    expected = torch.tensor([[0.1, 0.1, 0.0, 0.0], [0.5, 0.0, 0.0, 0.0]])
    torch.testing.assert_close(seen["agents"], expected)
    torch.testing.assert_close(seen["hybrid"], expected[1:])


def test_hybrid_rays_see_walls_and_pillars_but_not_agents():
    # one ray straight ahead (+x) from the origin; an agent 1 m ahead is ignored
    cfg = HybridConfig(n_rays=1)
    agents = FixedLayout([[0.0, 0.0], [1.0, 0.0]], [[0.0, 5.0], [1.0, 5.0]])
    rays = CrowdEnv(agents, perception=cfg).reset(0)["rays"][0, 0]
    assert rays.tolist() == pytest.approx([1.0, 1 - 10.0 / 16.0])  # the wall at x = 10
    pillar = FixedLayout([[0.0, 0.0], [1.0, 0.0]], [[0.0, 5.0], [1.0, 5.0]], pillars=[[3.0, 0.0]])
    rays = CrowdEnv(pillar, perception=cfg).reset(0)["rays"][0, 0]
    assert rays.tolist() == pytest.approx([1.0, 1 - 2.8 / 16.0])  # pillar surface at 3 - 0.2


@pytest.mark.parametrize("frame", FRAMES)
def test_permuting_agents_keeps_what_each_perceives(frame):
    w = _world(3)
    perm = torch.randperm(N, generator=torch.Generator().manual_seed(1))
    p = {k: (v[:, perm] if k in ("pos", "heading", "vel", "live") else v) for k, v in w.items()}
    feat, mask = _neighbours(w, frame)
    feat_p, mask_p = _neighbours(p, frame)
    for b in range(B):
        for i in range(N):
            j = int((perm == i).nonzero())  # agent i sits at slot j after the permutation
            mine, theirs = feat[b, i][mask[b, i]], feat_p[b, j][mask_p[b, j]]
            assert _as_set(mine) == _as_set(theirs)


def _as_set(rows: torch.Tensor) -> set[tuple[float, ...]]:
    return {tuple(round(x, 9) for x in r) for r in rows.tolist()}


# ----------------------------------------------------------------------------- ray stacking
def test_rays_stack_the_last_four_decisions_newest_first():
    env = CrowdEnv(
        make_scenario("circle", n_agents=8, radius=2.0), "cart_vel", num_envs=2,
        perception="rays",
    )  # fmt: skip
    r = 21 * 2
    obs = env.reset(0)
    stack = obs["rays"].reshape(2, 8, 4, r)
    assert all(torch.equal(stack[:, :, k], stack[:, :, 0]) for k in range(4))  # reset: all equal
    newest = [stack[:, :, 0]]
    g = torch.Generator().manual_seed(0)
    for t in range(1, 7):
        obs, *_ = env.step(torch.randn(2, 8, 2, generator=g) * 2)
        stack = obs["rays"].reshape(2, 8, 4, r)
        newest.append(stack[:, :, 0])
        for k in range(4):  # slot k holds decision t - k (the reset one repeats at the start)
            assert torch.equal(stack[:, :, k], newest[max(t - k, 0)])
    assert not torch.equal(newest[-1], newest[0])  # the rays did change
    # after a reset the stack starts again from the new rays
    obs = env.reset(1)
    stack = obs["rays"].reshape(2, 8, 4, r)
    assert all(torch.equal(stack[:, :, k], stack[:, :, 0]) for k in range(4))


def test_hybrid_stack_setting():
    cfg = HybridConfig(stack=2, n_rays=5)
    env = CrowdEnv(make_scenario("circle12"), perception=cfg)
    assert env.observation_shapes["rays"] == (2 * 5 * 2,)
    assert env.reset(0)["rays"].shape == (1, 12, 20)


# -------------------------------------------------------------------- shapes on every preset
@pytest.mark.parametrize("preset", PRESETS)
@pytest.mark.parametrize("perception", perception_names())
def test_every_preset_and_model_gives_finite_observations(preset, perception):
    g = torch.Generator().manual_seed(0)
    for frame in FRAMES:
        env = CrowdEnv(
            make_scenario(preset), "cart_acc", num_envs=2, perception=perception, frame=frame
        )
        n = env.num_agents
        obs = env.reset(0)
        for t in range(3):
            assert set(obs) == set(env.observation_shapes)
            for key, shape in env.observation_shapes.items():
                assert obs[key].shape == (2, n, *shape), (key, t)
                assert torch.isfinite(obs[key].float()).all(), (key, t)
            obs, *_ = env.step(torch.randn(2, n, 2, generator=g) * 3)
