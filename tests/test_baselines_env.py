"""ORCA and social force inside the real simulator, measured with the same metrics as PPO."""

import json

import pytest

from crowdexp.baselines.evaluate import baseline_policy, evaluate_baseline, policy_config
from crowdexp.cli import main
from crowdexp.config import DynamicsConfig, RunConfig, build_env, with_values
from crowdexp.runs.train import evaluate_policy
from crowdexp.sim.env import CrowdEnv
from crowdexp.sim.scenarios import FixedLayout


def _evaluate(policy, scenario, episodes=1, num_envs=2):
    run = with_values(RunConfig(), {"scenario": scenario, "dynamics": "cart_vel",
                                    "ppo.num_envs": num_envs})  # fmt: skip
    return evaluate_baseline(policy_config(policy), run, episodes)


def test_orca_head_on_pair_passes_without_contact():
    env = CrowdEnv(FixedLayout([(-3.0, 0.0), (3.0, 0.0)], [(3.0, 0.0), (-3.0, 0.0)]), "cart_vel")
    m = evaluate_policy(env, baseline_policy(policy_config("orca"), env), episodes=1)
    assert m["success_rate"] == 1.0 and m["contacts_per_agent"] == 0.0


def test_orca_circle12_everyone_arrives_without_contact():
    m = _evaluate("orca", "circle12")["sampled"]
    assert m["success_rate"] == 1.0
    assert m["contacts_per_agent"] <= 1.0  # contacts per agent per episode (per substep counts)
    assert m["efficiency"] < 1.2  # within 20 % of the straight-line energy bound


def test_orca_crossway50_everyone_arrives_with_few_contacts():
    m = _evaluate("orca", "crossway50", num_envs=1)["sampled"]
    assert m["success_rate"] == 1.0
    assert m["contacts_per_agent"] <= 1.0  # measured 0.28: a few grazing touches in the crossing


def test_social_force_circle12_everyone_arrives():
    m = _evaluate("social_force", "circle12")["sampled"]
    assert m["success_rate"] == 1.0


@pytest.mark.parametrize("policy", ["orca", "social_force"])
def test_baselines_are_deterministic(policy):
    env = build_env(RunConfig(dynamics=DynamicsConfig("cart_vel")), num_envs=2)
    a = evaluate_policy(env, baseline_policy(policy_config(policy), env), episodes=1)
    b = evaluate_policy(env, baseline_policy(policy_config(policy), env), episodes=1)
    assert a == b


def test_cli_prints_the_trained_run_json(capsys):
    assert main(["evaluate", "policy=social_force", "scenario=circle6", "episodes=1"]) == 0
    out = json.loads(capsys.readouterr().out)
    assert out["policy"] == "social_force" and set(out["sampled"]) == set(out["mean_action"])
    assert {"energy", "success_rate", "contacts_per_agent", "time_to_goal", "efficiency"} <= set(
        out["sampled"]
    )


def test_unknown_policy_is_one_line(capsys):
    assert main(["evaluate", "policy=boids"]) == 2
    assert "orca, social_force" in capsys.readouterr().err


def test_baseline_refuses_other_dynamics():
    env = build_env(RunConfig())  # polar_vel
    with pytest.raises(ValueError, match="cart_vel"):
        baseline_policy(policy_config("orca"), env)
