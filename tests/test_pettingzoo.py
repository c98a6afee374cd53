"""Tests for crowdexp.sim.pettingzoo_env (PettingZoo parallel API over one CrowdEnv)."""

from __future__ import annotations

import warnings

import numpy as np
import pytest
import torch
from pettingzoo.test import parallel_api_test, parallel_seed_test

from crowdexp.errors import ConfigError
from crowdexp.sim.env import CrowdEnv
from crowdexp.sim.observations import PERCEPTIONS, ObservationConfig
from crowdexp.sim.pettingzoo_env import CrowdParallelEnv
from crowdexp.sim.scenarios import FixedLayout, make_scenario

MAX_STEPS = 12


def _small(perception: str = "agents", **kw) -> CrowdParallelEnv:
    return CrowdParallelEnv(
        make_scenario("circle", n_agents=4, radius=4.0),
        observation=ObservationConfig(perception=perception),
        max_steps=MAX_STEPS,
        **kw,
    )


def _arrival_layout() -> FixedLayout:
    """agent_0 starts on its goal (done in the first decision); a pillar and a block."""
    return FixedLayout(
        start=[[0.0, 0.0], [3.0, 0.0], [-3.0, 0.0], [0.0, -3.0]],
        goal=[[0.0, 0.1], [-3.0, 1.0], [3.0, 1.0], [0.0, 3.0]],
        pillars=[[1.0, -1.0]],
        boxes=[[5.0, 5.0, 7.0, 7.0]],
    )


@pytest.mark.parametrize("layout", ["circle", "arrival"])
@pytest.mark.parametrize("perception", PERCEPTIONS)
def test_parallel_api(perception, layout):
    env = _small(perception)
    if layout == "arrival":
        cfg = ObservationConfig(perception=perception)
        env = CrowdParallelEnv(_arrival_layout(), observation=cfg, max_steps=MAX_STEPS)
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # the API test reports soft failures as warnings
        parallel_api_test(env, num_cycles=50)


def test_seeded_runs_repeat():
    parallel_seed_test(lambda: _small("hybrid"))


@pytest.mark.parametrize("perception", PERCEPTIONS)
def test_observations_lie_in_their_spaces(perception):
    env = _small(perception, dynamics="cart_acc")
    obs, _ = env.reset(seed=3)
    rng = np.random.default_rng(0)
    for _ in range(5):
        for agent, o in obs.items():
            space = env.observation_space(agent)
            assert set(o) == set(space.spaces)
            assert space.contains(o), agent
        obs, *_ = env.step({a: rng.normal(size=2).astype(np.float32) for a in env.agents})


def test_rewards_match_batched_env():
    scenario = make_scenario("circle", n_agents=6, radius=3.0)
    cfg = ObservationConfig(perception="rays")
    par = CrowdParallelEnv(scenario, "cart_vel", observation=cfg, max_steps=40, seed=5)
    ref = CrowdEnv(scenario, "cart_vel", num_envs=1, observation=cfg, max_steps=40, seed=5)
    obs, _ = par.reset(seed=11)
    ref_obs = ref.reset(11)
    g = torch.Generator().manual_seed(0)
    seen_done = False
    for _ in range(40):
        # walk towards the goal with noise, so that some agents arrive before the end
        d = ref.state.goal - ref.state.pos
        action = 3 * d / d.norm(dim=-1, keepdim=True) + torch.randn(1, 6, 2, generator=g)
        live = list(par.agents)
        obs, rew, term, trunc, _ = par.step({a: action[0, i].numpy() for i, a in _ids(live)})
        ref_obs, ref_rew, ref_done, _ = ref.step(action)
        assert set(rew) == set(live)
        for i, a in _ids(live):
            assert rew[a] == pytest.approx(ref_rew[0, i].item(), abs=1e-6)
            assert term[a] == bool(ref_done[0, i])
            np.testing.assert_allclose(obs[a]["rays"], ref_obs["rays"][0, i].numpy(), atol=1e-6)
            np.testing.assert_allclose(obs[a]["self"], ref_obs["self"][0, i].numpy(), atol=1e-6)
        seen_done |= any(term.values())
        if not par.agents:
            break
    assert seen_done, "no agent arrived: the test does not cover removal"


def _ids(agents: list[str]):
    return [(int(a.split("_")[1]), a) for a in agents]


def test_agents_leave_once_done_and_the_rest_are_truncated():
    # agent_0 starts 0.8 m from its goal; the region reaches 0.375 + 0.2 = 0.575 m, so at
    # 2 m/s (1/6 m per decision) it arrives during decision 2. agent_1 stands still.
    scenario = FixedLayout(start=[[0.0, 0.0], [-5.0, -5.0]], goal=[[0.8, 0.0], [5.0, 5.0]])
    env = CrowdParallelEnv(scenario, "cart_vel", max_steps=5)
    env.reset()
    go = {"agent_0": np.array([20.0, 0.0], np.float32), "agent_1": np.zeros(2, np.float32)}
    _, _, term, trunc, _ = env.step(go)
    assert term == {"agent_0": False, "agent_1": False}
    assert env.agents == ["agent_0", "agent_1"]
    _, rew, term, trunc, _ = env.step(go)
    assert term == {"agent_0": True, "agent_1": False}
    assert rew["agent_0"] > 9.0  # the goal reward c_g = 10 (minus small penalties)
    assert env.agents == ["agent_1"]
    for _ in range(2):
        obs, _, term, trunc, _ = env.step(go)  # agent_0's action is ignored
        assert set(obs) == {"agent_1"} and not trunc["agent_1"]
    obs, _, term, trunc, _ = env.step(go)  # decision 5 = max_steps
    assert term == {"agent_1": False} and trunc == {"agent_1": True}
    assert env.agents == []
    assert env.step({}) == ({}, {}, {}, {}, {})
    env.reset()
    assert env.agents == env.possible_agents


def test_unknown_agent_id_raises():
    env = _small()
    env.reset(seed=0)
    with pytest.raises(KeyError):
        env.step({"agent_99": np.zeros(2, np.float32)})


def test_spaces_and_state():
    env = _small("hybrid", render_mode="rgb_array")
    assert env.possible_agents == ["agent_0", "agent_1", "agent_2", "agent_3"]
    space = env.observation_space("agent_0")
    assert {k: s.shape for k, s in space.spaces.items()} == env.env.observation_shapes
    assert env.observation_space("agent_0") is not env.observation_space("agent_1")
    assert env.action_space("agent_2").shape == (2,)
    env.reset(seed=0)
    assert env.state().shape == (4, 8)
    frame = env.render()
    assert frame.ndim == 3 and frame.shape[2] == 3 and frame.dtype == np.uint8
    assert frame.min() < 128  # something was drawn
    with pytest.raises(ConfigError):
        _small(render_mode="human")
