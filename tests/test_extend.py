"""One test per extension point (docs/extending.md): a toy option is registered inside the
test as one class + one config dataclass (+ one YAML preset where it is a named preset), then
selected by name on the command line and trained for one iteration."""

from __future__ import annotations

import json
import math
from dataclasses import dataclass

import pytest
import torch

from crowdexp.cli import main
from crowdexp.compose import compose_run
from crowdexp.errors import ConfigError
from crowdexp.params import param
from crowdexp.registry import register, unregister
from crowdexp.runs.train import train
from crowdexp.sim.dynamics import CartVel, DynamicsConfig
from crowdexp.sim.observations import AgentsConfig, AgentsPerception
from crowdexp.sim.reward import RewardConfig, SpecReward
from crowdexp.sim.scenarios import Circle, Layout, Scenario, ScenarioConfig
from crowdexp.sim.world import POINT_GOAL_HALF

ONE = ["ppo.iterations=1", "ppo.epochs=1", "ppo.minibatch_size=256", "max_steps=8",
       "eval_episodes=1", "ppo.num_envs=1", "progress=false"]  # fmt: skip


@pytest.fixture
def registered():
    """Register options for one test and remove them afterwards."""
    added = []

    def add(group, name, config):
        added.append((group, name))
        return register(group, name, config)

    yield add
    for group, name in added:
        unregister(group, name)


def compose_help() -> str:
    from crowdexp.compose import help_template, store

    store()
    return help_template()


def _train(tmp_path, *overrides) -> dict:
    cfg = compose_run([*ONE, f"out_root={tmp_path}", *overrides])
    return train(cfg)


# ------------------------------------------------------------------------------- scenario
def test_a_new_scenario(registered, tmp_path):
    @dataclass
    class LineConfig(ScenarioConfig):
        kind: str = "line"
        n_agents: int = 4
        gap: float = 1.0  # distance between neighbours on the start line [m]

    @registered("scenario", "line", LineConfig)
    class Line(Scenario):
        """Agents on a line along y walk 6 m along +x."""

        def __init__(self, n_agents: int, gap: float = 1.0, world_half: float = 10.0):
            super().__init__(n_agents, world_half)
            self.gap = gap

        def sample(self, batch, g):
            y = (torch.arange(self.n_agents) - (self.n_agents - 1) / 2) * self.gap
            start = torch.stack([torch.full_like(y, -3.0), y], -1).expand(batch, -1, 2).clone()
            goal = start + torch.tensor([6.0, 0.0])
            half = torch.full_like(start, POINT_GOAL_HALF)
            return Layout(start, torch.zeros(batch, self.n_agents), goal, half,
                          torch.zeros(batch, 0, 2))  # fmt: skip

    summary = _train(tmp_path, "scenario=line", "scenario.gap=1.5")
    assert summary["choices"]["scenario"] == "line" and summary["choices"]["n_agents"] == 4
    assert summary["config"]["scenario"] == {"kind": "line", "name": "", "n_agents": 4,
                                             "world_half": 10.0, "gap": 1.5}  # fmt: skip


def test_a_new_scenario_preset_from_a_users_config_dir(tmp_path):
    # a named preset is one YAML file: its kind and what differs from the kind's defaults
    (tmp_path / "conf" / "scenario").mkdir(parents=True)
    (tmp_path / "conf" / "scenario" / "ring8.yaml").write_text(
        "# @package _global_\ndefaults:\n  - circle@scenario\n  - _self_\n"
        "scenario:\n  name: ring8\n  n_agents: 8\n  radius: 4.0\n"
    )
    cfg = compose_run(["scenario=ring8"], config_dirs=(str(tmp_path / "conf"),))
    assert (cfg.scenario.kind, cfg.scenario.n_agents, cfg.scenario.radius) == ("circle", 8, 4.0)
    assert isinstance(Circle(8, 4.0), Scenario)


# ------------------------------------------------------------------------------- dynamics
def test_a_new_dynamics(registered, tmp_path):
    @dataclass
    class SlowConfig(DynamicsConfig):
        kind: str = "slow_vel"
        scale: float = param(0.5, "fraction of v_max the agent reaches", gt=0, le=1)

    @registered("dynamics", "slow_vel", SlowConfig)
    class SlowVel(CartVel):
        """cart_vel at a fraction of the speed."""

        def __init__(self, scale: float = 0.5):
            self.scale = scale

        def command(self, action):
            return super().command(action) * self.scale

    summary = _train(tmp_path, "dynamics=slow_vel", "dynamics.scale=0.25")
    assert summary["choices"]["dynamics"] == "slow_vel"
    assert summary["sampled"]["mean_speed"] <= 0.25 * 2.0 + 1e-4  # v_max = 2 m/s
    # the option's own contract is checked like every built-in one, by the same validator
    with pytest.raises(ConfigError, match=r"dynamics.scale=-3 is out of range; allowed: a "
                       r"finite number in \(0, 1\]"):  # fmt: skip
        compose_run([*ONE, "dynamics=slow_vel", "dynamics.scale=-3"])
    code = main(
        ["train", *ONE, f"out_root={tmp_path}/x", "dynamics=slow_vel", "dynamics.scale=nan"]
    )
    assert code == 2 and not (tmp_path / "x").exists()
    assert "slow_vel" in compose_help()  # the option is listed, its field documented


# ----------------------------------------------------------------------- perception model
def test_a_new_perception_model(registered, tmp_path):
    @dataclass
    class NearConfig(AgentsConfig):
        kind: str = "near"
        k_neighbours: int = 3
        sight_radius: float = 2.0

    @registered("perception", "near", NearConfig)
    class NearPerception(AgentsPerception):
        """The 3 nearest agents within 2 m; pillars are not perceived."""

        pillars_as_neighbours = False

    summary = _train(tmp_path, "perception=near", "scenario=random20")
    assert summary["choices"]["perception"] == "near"
    assert summary["config"]["perception"]["k_neighbours"] == 3


# ----------------------------------------------------------------------------- reward term
def test_a_new_reward_term(registered, tmp_path, capsys):
    @dataclass
    class HurryConfig(RewardConfig):
        kind: str = "hurry"
        c_h: float = 0.1  # penalty per decision spent slower than 1 m/s

    @registered("reward", "hurry", HurryConfig)
    class HurryReward(SpecReward):
        term_names = (*SpecReward.term_names, "slow")

        def terms(self, d):
            return {**super().terms(d), "slow": (d.speed < 1.0).float() * d.live}

        def weights(self):
            return {**super().weights(), "slow": -self.cfg.c_h}

    assert main(["train", "reward=hurry", "reward.c_h=0.5", *ONE, f"out_root={tmp_path}"]) == 0
    out = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert math.isfinite(out["sampled"]["total_slow"]) and out["sampled"]["total_slow"] > 0
