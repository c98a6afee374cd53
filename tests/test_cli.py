"""The real command line, with tiny budgets: smoke runs, resume, config errors."""

import csv
import json
import subprocess
import sys
from pathlib import Path

import pytest
import torch

from crowdexp.cli import main
from crowdexp.compose import compose_run
from crowdexp.config import GROUPS, RunConfig
from crowdexp.train import train
from crowdexp.sim.dynamics import DYNAMICS
from crowdexp.sim.observations import FRAMES, PERCEPTIONS

CONF = Path(__file__).resolve().parents[1] / "conf"
TINY = ["ppo.iterations=2", "ppo.epochs=1", "ppo.minibatch_size=512", "max_steps=12",
        "eval_episodes=1", "scenario=circle6", "ppo.num_envs=1", "progress=false"]  # fmt: skip


def test_defaults_compose_to_the_reference_run():
    cfg = compose_run([])
    assert (cfg.scenario.name, cfg.perception.kind, cfg.frame.name, cfg.dynamics.name) == (
        "circle12", "agents", "egocentric", "polar_vel"
    )  # fmt: skip
    assert cfg.ppo.lr == 8.75e-5 and cfg.ppo.epochs == 20 and cfg.ppo.num_envs == 2


def test_plus_and_plain_group_overrides_agree():
    a = compose_run(["+dynamics=cart_acc", "reward.c_e=2", "ppo.lr=3e-4", "perception=rays"])
    b = compose_run(["dynamics=cart_acc", "reward.c_e=2", "ppo.lr=3e-4", "perception=rays"])
    assert a == b
    assert a.dynamics.name == "cart_acc" and a.reward.c_e == 2.0 and a.perception.kind == "rays"
    c = compose_run(["scenario=crossway50"])
    assert c.scenario.n_agents == 50 and c.ppo.num_envs == 1  # the preset sets its env count


def test_registries_and_conf_agree():
    options = {g: sorted(p.stem for p in (CONF / g).glob("*.yaml")) for g in GROUPS}
    assert set(options["dynamics"]) == set(DYNAMICS)
    assert set(options["frame"]) == set(FRAMES)
    assert set(options["perception"]) == set(PERCEPTIONS)
    for name in options["scenario"]:
        compose_run([f"scenario={name}"])  # every preset composes and validates


@pytest.mark.parametrize(
    "override, words",
    [
        ("dynamics=polar_velx", ["dynamics", "polar_vel", "cart_acc"]),
        ("perception=lidar", ["perception", "rays", "hybrid"]),
        ("ppo.lrr=1e-3", ["ppo.lrr", "lr"]),
        ("ppo.lr=-1", ["ppo.lr"]),
        ("ppo.lr=fast", ["ppo.lr"]),
        ("scenario.n_agents=0", ["scenario.n_agents"]),
        ("scenario.n_agents=400", ["scenario.n_agents", "fit"]),
        ("model.activation=gelu", ["activation", "tanh"]),
        ("device=tpu", ["device", "cpu"]),
        pytest.param(
            "device=cuda",
            ["device", "CUDA"],
            marks=pytest.mark.skipif(torch.cuda.is_available(), reason="a GPU is present"),
        ),
    ],
)
def test_bad_input_is_one_line_naming_the_key(override, words, capsys):
    assert main(["train", override]) == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith("error:") and "\n" not in err and "Traceback" not in err
    for w in words:
        assert w in err


def test_bad_input_through_the_installed_entry_point():
    r = subprocess.run(
        [sys.executable, "-m", "crowdexp.cli", "train", "dynamics=nope"],
        capture_output=True, text=True, timeout=120,
    )  # fmt: skip
    assert r.returncode == 2
    assert r.stderr.count("\n") == 1 and "allowed values" in r.stderr


@pytest.mark.parametrize("dynamics", sorted(DYNAMICS))
def test_smoke_run_every_dynamics(tmp_path, dynamics):
    assert main(["train", f"dynamics={dynamics}", f"out_root={tmp_path}", *TINY]) == 0
    (run,) = tmp_path.glob("*/*/seed0")
    assert {"config.yaml", "metrics.csv", "summary.json", "checkpoint.pt", "trajectory.npz"} <= {
        p.name for p in run.iterdir()
    }
    assert (run / "tb").is_dir()


@pytest.mark.parametrize("perception", sorted(PERCEPTIONS))
@pytest.mark.parametrize("frame", ["absolute", "relative"])
def test_smoke_run_every_perception(tmp_path, perception, frame):
    args = [f"perception={perception}", f"frame={frame}", f"out_root={tmp_path}", *TINY]
    assert main(["train", *args]) == 0
    summary = json.loads(next(tmp_path.glob("*/*/seed0/summary.json")).read_text())
    assert set(summary["sampled"]) >= {"reward", "energy", "success_rate", "contacts_per_agent"}
    assert set(summary["mean_action"]) == set(summary["sampled"])


def _rows(run: Path) -> list[dict]:
    with (run / "metrics.csv").open() as f:
        return list(csv.DictReader(f))


def test_resume_continues_without_losing_or_duplicating(tmp_path):
    base = compose_run([*TINY, "ppo.iterations=4", "checkpoint_every=2", f"run_dir={tmp_path}"])
    full = compose_run([*TINY, "ppo.iterations=4", f"run_dir={tmp_path / 'ref'}"])
    train(full)
    # an interrupted run: 3 iterations logged, checkpoint after 2
    part = compose_run([*TINY, "ppo.iterations=3", "checkpoint_every=2", f"run_dir={tmp_path}"])
    train(part)
    (tmp_path / "summary.json").unlink()
    base.resume = True
    train(base)
    rows, ref = _rows(tmp_path), _rows(tmp_path / "ref")
    assert [int(r["iteration"]) for r in rows] == [0, 1, 2, 3]
    # seeds derive from (seed, iteration): the resumed run equals the uninterrupted one
    for a, b in zip(rows, ref, strict=True):
        assert float(a["reward"]) == pytest.approx(float(b["reward"]), rel=1e-5)


def test_seeds_run_in_parallel_directories(tmp_path):
    assert main(["train", "seeds=2", "n_jobs=2", f"out_root={tmp_path}", *TINY]) == 0
    assert sorted(p.name for p in tmp_path.glob("*/*/seed*")) == ["seed0", "seed1"]


def test_seed_list_form(tmp_path):
    assert main(["train", "seed=3,5", f"out_root={tmp_path}", *TINY]) == 0
    assert sorted(p.name for p in tmp_path.glob("*/*/seed*")) == ["seed3", "seed5"]


def test_evaluate_a_run_directory(tmp_path, capsys):
    assert main(["train", f"out_root={tmp_path}", *TINY]) == 0
    run = next(tmp_path.glob("*/*/seed0-*"))
    capsys.readouterr()
    assert main(["evaluate", str(run), "episodes=1", "trajectory=true"]) == 0
    out = json.loads(capsys.readouterr().out)
    assert out["choices"]["scenario"] == "circle6" and "mean_action" in out


def test_library_use_without_hydra(tmp_path):
    cfg = RunConfig(run_dir=str(tmp_path), max_steps=10, eval_episodes=1, progress=False)
    cfg.ppo.iterations, cfg.ppo.epochs, cfg.ppo.num_envs = 1, 1, 1
    summary = train(cfg)
    assert summary["choices"]["dynamics"] == "polar_vel"


def test_every_command_runs_torch_with_one_thread_like_train(capsys):
    # `crowdexp evaluate` used to run with all cores' threads (~4x slower on a shared 2-core box)
    import torch

    torch.set_num_threads(2)
    args = ["evaluate", "policy=orca", "scenario=circle6", "max_steps=3", "episodes=1"]
    assert main(args) == 0
    assert torch.get_num_threads() == 1
