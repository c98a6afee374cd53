"""Limits that make a run sane, stated with each key's rule: counts and sizes any machine can
meet, reward scales whose terms stay finite, and sweep spaces checked before any trial runs."""

from __future__ import annotations

import pytest

from crowdexp.cli import main


@pytest.mark.parametrize(
    "argv, words",
    [
        (["train", "reward.e_w=1e308"], ["reward.e_w=1e+308", "[0, 1e+06]"]),
        (["train", "reward.v_0=1e10"], ["reward.v_0", "[0, 10]"]),
        (["train", "ppo.iterations=12345678901234567890"], ["ppo.iterations", "[1, 1000000]"]),
        (["train", "ppo.minibatch_size=999999999999"], ["ppo.minibatch_size", "[1, 100000000]"]),
        (["train", "threads=1000"], ["threads=1000", "[1, 256]"]),
        (["evaluate", "policy=orca", "episodes=100000000"], ["episodes", "[1, 10000]"]),
        (["sweep", "trials=1", "space.activation=[tanh,gelu]"],
         ["space.activation", "'gelu'", "allowed values: leaky_relu, relu, tanh"]),
        (["sweep", "trials=1", "space.lr=[1e-4,5]"], ["space.lr", "ppo.lr=5.0", "(0, 1]"]),
    ],
)  # fmt: skip
def test_nonsense_sizes_and_scales_are_refused_with_the_rule(argv, words, tmp_path, monkeypatch,
                                                             capsys):  # fmt: skip
    monkeypatch.chdir(tmp_path)
    assert main(argv) == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith("error:") and "\n" not in err, err
    for w in words:
        assert w in err, (w, err)
    assert list(tmp_path.iterdir()) == []


def test_threads_beyond_this_machines_cores_are_refused(tmp_path, monkeypatch, capsys):
    import os

    monkeypatch.chdir(tmp_path)
    monkeypatch.setattr(os, "cpu_count", lambda: 2)
    assert main(["train", "threads=3", "--cfg", "job"]) == 0  # --cfg runs nothing
    capsys.readouterr()
    assert main(["train", "threads=3", "scenario=circle6"]) == 2
    assert "threads=3 exceeds the 2 cores" in capsys.readouterr().err
    assert list(tmp_path.iterdir()) == []


def test_the_reward_bound_keeps_every_term_finite():
    """At the bounds (scales 1e6, v_0 = 10, c_e = 10) every term of a step is finite."""
    import torch

    from crowdexp.sim.env import CrowdEnv
    from crowdexp.sim.reward import RewardConfig
    from crowdexp.sim.scenarios import make_scenario

    big = {k: 1e6 for k in ("c_g", "c_p", "c_v", "c_c", "c_t", "e_s", "e_w")}
    for energy in (False, True):
        cfg = RewardConfig(**big, c_e=10.0, v_0=10.0, energy=energy)
        env = CrowdEnv(make_scenario("circle6"), "cart_vel", 2, reward=cfg, max_steps=20)
        env.reset(0)
        for _ in range(20):
            _, reward, _, info = env.step(torch.full((2, 6, 2), 5.0))
            assert torch.isfinite(reward).all()
            assert all(torch.isfinite(v).all() for v in info["terms"].values())
