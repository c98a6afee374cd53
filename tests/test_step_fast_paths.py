"""The shortcuts of ``CrowdEnv.step`` give bit-identical results to the plain paths.

- small pair-only crowds integrate a decision ahead of its contact tests
  (``env.SPECULATE_MAX_AGENTS``) and redo what a contact or an arrival changes;
- progress follows a state edited or replaced between steps, and a step under
  ``torch.inference_mode`` (the training rollout) gives the same results.
"""

from __future__ import annotations

import math

import pytest
import torch

from crowdexp.sim import env as env_module
from crowdexp.sim.dynamics import dynamics_names
from crowdexp.sim.env import CrowdEnv
from crowdexp.sim.scenarios import make_scenario


def _bits(t: torch.Tensor) -> torch.Tensor:
    """The tensor's bits (so that -0.0 differs from 0.0 and NaN equals itself)."""
    if t.is_complex():
        t = torch.view_as_real(t)
    if t.is_floating_point():
        return t.contiguous().view(torch.int32 if t.element_size() == 4 else torch.int64)
    return t


def _assert_same(a, b, where: str) -> None:
    if isinstance(a, dict):
        assert a.keys() == b.keys(), where
        for k in a:
            _assert_same(a[k], b[k], f"{where}.{k}")
    elif isinstance(a, torch.Tensor):
        assert torch.equal(_bits(a), _bits(b)), where
    else:
        assert a == b, where


def _seek(env: CrowdEnv, g: torch.Generator) -> torch.Tensor:
    """Walk towards the goal, with noise: contacts in the middle and arrivals."""
    s = env.state
    noise = torch.randn(s.pos.shape, generator=g) * 0.7
    off = s.goal - s.pos
    if env.dynamics.polar:
        turn = torch.atan2(off[..., 1], off[..., 0]) - s.heading
        turn = torch.remainder(turn + math.pi, 2 * math.pi) - math.pi
        return torch.stack([turn * 3, torch.full_like(turn, 1.5)], -1) + noise
    return off * 2 + noise


def _episode(scenario: str, dynamics: str, b: int, steps: int) -> list:
    env = CrowdEnv(make_scenario(scenario), dynamics, num_envs=b, perception="agents")
    g = torch.Generator().manual_seed(7)
    out = [env.reset(3)]
    for _ in range(steps):
        obs, reward, done, info = env.step(_seek(env, g))
        state = {k: v for k, v in vars(env.state).items() if isinstance(v, torch.Tensor)}
        out.append((obs, reward, done, info["terms"], env.metrics(), state))
    return out


@pytest.mark.parametrize("dynamics", dynamics_names())
@pytest.mark.parametrize(("scenario", "b", "steps"), [("circle12", 2, 160), ("circle6", 3, 120)])
def test_integrating_ahead_matches_the_substep_loop(monkeypatch, dynamics, scenario, b, steps):
    fast = _episode(scenario, dynamics, b, steps)
    monkeypatch.setattr(env_module, "SPECULATE_MAX_AGENTS", 0)
    plain = _episode(scenario, dynamics, b, steps)
    assert fast[-1][4]["contacts_per_agent"].sum() > 0  # the episode has contacts
    if scenario == "circle6":  # and arrivals (polar_acc agents jam in circle12)
        assert fast[-1][5]["done"].any()
    for t, (a, p) in enumerate(zip(fast, plain, strict=True)):
        _assert_same(
            dict(enumerate(a)) if isinstance(a, tuple) else a,
            dict(enumerate(p)) if isinstance(p, tuple) else p,
            f"step {t}",
        )


def test_goal_distance_follows_edited_states():
    def run(edit: str):
        env = CrowdEnv(make_scenario("circle12"), "polar_vel", num_envs=2)
        env.reset(1)
        g = torch.Generator().manual_seed(0)
        for _ in range(3):
            env.step(torch.randn(2, 12, 2, generator=g))
        if edit == "in_place":
            env.state.pos += 0.25
        elif edit == "replaced":
            env.state.pos = env.state.pos + 0.25
        _, reward, _, info = env.step(torch.randn(2, 12, 2, generator=g))
        return info["terms"]["progress"], reward

    unedited, in_place, replaced = run("none"), run("in_place"), run("replaced")
    _assert_same(dict(enumerate(in_place)), dict(enumerate(replaced)), "edited")
    assert not torch.equal(in_place[0], unedited[0])  # the edit moved the starting distance


def test_steps_under_inference_mode():
    # the training rollout steps the env under torch.inference_mode (no version counters)
    env = CrowdEnv(make_scenario("circle12"), "polar_vel", num_envs=2)
    env.reset(1)
    g = torch.Generator().manual_seed(0)
    actions = [torch.randn(2, 12, 2, generator=g) for _ in range(4)]
    with torch.inference_mode():
        inside = [env.step(a)[1] for a in actions]
    env.reset(1)
    outside = [env.step(a)[1] for a in actions]
    for a, b in zip(inside, outside, strict=True):
        assert torch.equal(a, b)
