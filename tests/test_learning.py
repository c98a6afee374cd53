"""End to end: PPO learns a small Circle (6 agents, 3 m radius) within a couple of minutes."""

import pytest
import torch

from crowdexp.compose import compose_run
from crowdexp.config import build_env
from crowdexp.rl.networks import ActorCritic
from crowdexp.runs.train import evaluate_policy, model_policy, train

# A fast recipe for a small problem (the reference settings are tuned for 1000 iterations).
RECIPE = [
    "scenario=circle6", "dynamics=cart_vel", "ppo.lr=1e-3", "ppo.epochs=8",
    "ppo.minibatch_size=1024", "ppo.iterations=60", "ppo.target_kl=0.05", "ppo.gamma=0.98",
    "eval_episodes=2", "progress=false", "seed=0",
]  # fmt: skip


@pytest.mark.slow
# A guard against a hang, not a speed test: 5-7 min beside two training processes, over 15 min
# once at low priority beside them. The thread method, because a signal can land on a frame
# without a line number, and pytest 9.2 then crashes formatting the Timeout (INTERNALERROR, the
# rest of the run lost); the thread method ends only its xdist worker, which xdist reports as
# this test's failure and replaces.
@pytest.mark.timeout(1800, method="thread")
def test_ppo_learns_small_circle(tmp_path):
    cfg = compose_run([*RECIPE, f"run_dir={tmp_path}"])
    env = build_env(cfg)
    torch.manual_seed(cfg.seed)
    untrained = ActorCritic(env.observation_shapes, 2, cfg.model)
    before = evaluate_policy(env, model_policy(untrained, "mean"), episodes=2)["success_rate"]
    summary = train(cfg)
    after = summary["mean_action"]["success_rate"]
    sampled = summary["sampled"]["success_rate"]
    assert before < 0.3
    assert after >= 0.8 and sampled >= 0.8, (before, after, sampled)
    # it also walks efficiently: well under 2.5x the straight-line energy bound
    assert summary["mean_action"]["efficiency"] < 2.5
