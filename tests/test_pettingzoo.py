"""Tests for crowdexp.pettingzoo.env (PettingZoo parallel API over one CrowdEnv)."""

from __future__ import annotations

import warnings
from pathlib import Path

import numpy as np
import pytest
import torch
from pettingzoo import AECEnv
from pettingzoo.test import api_test, parallel_api_test, parallel_seed_test

from crowdexp.errors import ConfigError
from crowdexp.pettingzoo import crowd_v0
from crowdexp.pettingzoo.env import ACTION_BOUND, ActionError, CrowdParallelEnv
from crowdexp.sim.dynamics import make_dynamics
from crowdexp.sim.env import CrowdEnv
from crowdexp.sim.observations import perception_names
from crowdexp.sim.scenarios import FixedLayout, make_scenario
from crowdexp.sim.world import V_MAX

MAX_STEPS = 12


def _small(perception: str = "agents", **kw) -> CrowdParallelEnv:
    return CrowdParallelEnv(
        make_scenario("circle", n_agents=4, radius=4.0),
        perception=perception,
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
@pytest.mark.parametrize("perception", perception_names())
def test_parallel_api(perception, layout):
    env = _small(perception)
    if layout == "arrival":
        env = CrowdParallelEnv(_arrival_layout(), perception=perception, max_steps=MAX_STEPS)
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # the API test reports soft failures as warnings
        parallel_api_test(env, num_cycles=50)


def test_seeded_runs_repeat():
    parallel_seed_test(lambda: _small("hybrid"))


@pytest.mark.parametrize("perception", perception_names())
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


@pytest.mark.parametrize("frame", ["absolute", "relative", "egocentric"])
def test_bounded_entries_of_the_spaces_hold(frame):
    """The heading (cos, sin) and, outside the absolute frame, a perceived neighbour's offset
    (within the sight radius) are bounded in the space, and every observation lies in it."""
    env = _small("hybrid", frame=frame, dynamics="cart_acc")
    space = env.observation_space("agent_0")
    at = 4 if frame == "absolute" else 2
    assert (space["self"].high[at : at + 2] == 1).all() and np.isinf(space["self"].high[0])
    bounded = frame != "absolute"
    assert np.isfinite(space["neighbours"].high[:, :2]).all() == bounded
    obs, _ = env.reset(seed=1)
    rng = np.random.default_rng(1)
    for _ in range(12):
        assert all(space.contains(o) for o in obs.values())
        obs, *_ = env.step({a: rng.normal(size=2).astype(np.float32) * 3 for a in env.agents})


def test_rewards_match_batched_env():
    scenario = make_scenario("circle", n_agents=6, radius=3.0)
    cfg = "rays"
    par = CrowdParallelEnv(scenario, "cart_vel", perception=cfg, max_steps=40, seed=5)
    ref = CrowdEnv(scenario, "cart_vel", num_envs=1, perception=cfg, max_steps=40, seed=5)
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
    with pytest.raises(ActionError, match="'agent_0' is done"):
        env.step(go)  # actions must cover exactly the live agents
    go = {"agent_1": go["agent_1"]}
    for _ in range(2):
        obs, _, term, trunc, _ = env.step(go)
        assert set(obs) == {"agent_1"} and not trunc["agent_1"]
    obs, _, term, trunc, _ = env.step(go)  # decision 5 = max_steps
    assert term == {"agent_1": False} and trunc == {"agent_1": True}
    assert env.agents == []
    assert env.step({}) == ({}, {}, {}, {}, {})
    env.reset()
    assert env.agents == env.possible_agents


def test_bad_actions_raise_action_error_naming_the_agent():
    env = _small()
    env.reset(seed=0)
    ok = {a: np.zeros(2, np.float32) for a in env.agents}
    bad = [
        ({**ok, "agent_99": np.zeros(2, np.float32)}, "unknown agent 'agent_99'"),
        ({k: v for k, v in ok.items() if k != "agent_2"}, "no action for 'agent_2'"),
        ({**ok, "agent_1": np.zeros(3, np.float32)}, r"'agent_1' has shape \(3,\)"),
        ({**ok, "agent_1": np.zeros((1, 2), np.float32)}, r"'agent_1' has shape \(1, 2\)"),
        ({**ok, "agent_0": np.array([np.nan, 0.0])}, "'agent_0' is not finite"),
        ({**ok, "agent_0": np.array([np.inf, 0.0])}, "'agent_0' is not finite"),
        ({**ok, "agent_0": "go"}, "'agent_0' is not numeric"),
        ([np.zeros(2)] * 4, "must be a dict"),
    ]
    for actions, words in bad:
        with pytest.raises(ActionError, match=words):
            env.step(actions)
    assert env.env.state.t == 0  # nothing was stepped
    env.step(ok)
    for steps in (0, -1, 1.5, True):
        with pytest.raises(ConfigError, match="max_steps"):
            CrowdParallelEnv("circle6", max_steps=steps)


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


# ------------------------------------------------------------ versioned module, names, bounds
def test_scenario_name_is_accepted():
    env = CrowdParallelEnv("circle12", max_steps=MAX_STEPS)
    assert env.possible_agents == [f"agent_{i}" for i in range(12)]
    obs, _ = env.reset(seed=0)
    assert set(obs) == set(env.possible_agents)
    ref = CrowdParallelEnv(make_scenario("circle12"), max_steps=MAX_STEPS)
    np.testing.assert_array_equal(ref.reset(seed=0)[0]["agent_3"]["self"], obs["agent_3"]["self"])
    with pytest.raises(ConfigError, match="circle12"):
        CrowdParallelEnv("circle13")


def test_versioned_parallel_env_passes_the_api_test():
    env = crowd_v0.parallel_env(scenario="circle6", max_steps=MAX_STEPS)
    assert isinstance(env, CrowdParallelEnv) and env.metadata["name"] == "crowd_v0"
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        parallel_api_test(env, num_cycles=50)


@pytest.mark.parametrize("scenario", ["circle6", "arrival"])
def test_versioned_aec_env_passes_the_api_test(scenario):
    layout = _arrival_layout() if scenario == "arrival" else scenario
    env = crowd_v0.env(scenario=layout, max_steps=MAX_STEPS)
    assert isinstance(env, AECEnv)
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        # the two soft notes that any Dict observation space draws from the AEC test
        warnings.filterwarnings("ignore", "Observation is not a NumPy array")
        warnings.filterwarnings("ignore", "Observation space for each agent probably")
        api_test(env, num_cycles=60)
    env.reset(seed=1)
    for agent in env.agent_iter():  # the standard AEC loop runs to the end of the episode
        _, _, term, trunc, _ = env.last()
        env.step(None if term or trunc else env.action_space(agent).sample())
    assert env.agents == []


def test_action_space_is_bounded_and_covers_the_dynamics():
    env = _small()
    space = env.action_space("agent_0")
    assert np.isfinite(space.low).all() and np.isfinite(space.high).all()
    assert (space.low == -ACTION_BOUND).all() and (space.high == ACTION_BOUND).all()
    assert space.contains(space.sample())
    # the box's edge saturates tanh: every dynamics reaches its full command to within 0.01 %
    edge = torch.tensor([[[ACTION_BOUND, ACTION_BOUND]]])
    assert np.tanh(ACTION_BOUND) > 0.9999
    assert make_dynamics("polar_vel").command(edge)[..., 1].item() > 0.9999 * V_MAX
    along_x = torch.tensor([[[ACTION_BOUND, 0.0]]])
    assert make_dynamics("cart_vel").command(along_x).norm().item() > 0.9999 * V_MAX


def test_actions_outside_the_box_are_squashed_not_rejected():
    # cart_vel from rest: a = (50, 0) and a = (5, 0) both walk at ~2 m/s for one decision
    layout = FixedLayout(start=[[0.0, 0.0]], goal=[[5.0, 5.0]])
    far = CrowdParallelEnv(layout, "cart_vel")
    edge = CrowdParallelEnv(layout, "cart_vel")
    far.reset(seed=0)
    edge.reset(seed=0)
    far.step({"agent_0": np.array([50.0, 0.0], np.float32)})
    edge.step({"agent_0": np.array([ACTION_BOUND, 0.0], np.float32)})
    x_far, x_edge = far.state()[0, 0], edge.state()[0, 0]
    assert x_far == pytest.approx(2.0 / 12, rel=1e-6)  # tanh(50) = 1: the unclipped value
    assert x_edge == pytest.approx(x_far, rel=2e-4)  # clipping to the box: immaterial


def test_docs_pettingzoo_example_runs():
    page = (Path(__file__).resolve().parents[1] / "docs" / "python.md").read_text()
    blocks = [b.split("```")[0] for b in page.split("```python\n")[1:]]
    (code,) = [b for b in blocks if "crowd_v0.parallel_env" in b]
    scope: dict = {}
    exec(compile(code, "docs/python.md", "exec"), scope)  # the reset/step loop to the episode's end
    assert scope["env"].agents == [] and set(scope["rewards"]) <= set(scope["env"].possible_agents)
