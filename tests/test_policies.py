"""Shipped policies (issue 43): ``results/policies/<name>/`` (weights.pt, config.yaml,
meta.json) by name or path in evaluate, render and validate; the weights load without running
pickled code; damaged or foreign files give one line naming them."""

from __future__ import annotations

import json
import math
import shutil
import subprocess
from pathlib import Path

import pytest
import torch

from crowdexp.cli import main
from crowdexp.errors import ConfigError
from crowdexp.runs.evaluate import evaluate_run
from crowdexp.runs.policies import (
    ACTOR_KEYS,
    FORMAT,
    PROJECT_POLICIES,
    check_shipped,
    load_weights,
    resolve,
    shipped_names,
)

DEMO = PROJECT_POLICIES / "circle6_demo"
TINY = ["ppo.iterations=1", "ppo.epochs=1", "ppo.minibatch_size=512", "max_steps=10",
        "eval_episodes=1", "ppo.num_envs=1", "progress=false", "scenario=circle6",
        "dynamics=cart_vel"]  # fmt: skip


def _same(a: dict, b: dict) -> None:
    assert set(a) == set(b)
    for k in a:
        x, y = a[k], b[k]
        if x is None or y is None or (isinstance(x, float) and math.isnan(x)):
            assert (x is None or math.isnan(x)) and (y is None or math.isnan(y)), k
        else:
            assert x == pytest.approx(y, rel=1e-6, abs=1e-9), k


SHIPPED = {"circle6_demo": 60, "circle12_main": 1000}  # name -> iterations trained


@pytest.mark.parametrize("name", sorted(SHIPPED))
def test_a_shipped_policy_is_small_weights_only_and_described_by_its_meta(name):
    assert name in shipped_names()
    where = PROJECT_POLICIES / name
    assert resolve(name) == where
    meta = json.loads((where / "meta.json").read_text())
    assert meta["format"] == FORMAT and meta["iterations"] == SHIPPED[name]
    size = (where / "weights.pt").stat().st_size
    assert size == meta["weights"]["bytes"] and size < 200_000  # docs/usage.md: 179 KB
    state = torch.load(where / "weights.pt", weights_only=True)
    assert all(torch.is_tensor(v) and k.startswith(ACTOR_KEYS) for k, v in state.items())
    assert sum(v.numel() for v in state.values()) == meta["weights"]["parameters"]


@pytest.mark.parametrize("name", sorted(SHIPPED))
def test_evaluating_the_shipped_policy_by_name_reproduces_its_recorded_numbers(
    name, tmp_path, monkeypatch
):
    where = PROJECT_POLICIES / name
    meta = json.loads((where / "meta.json").read_text())
    monkeypatch.chdir(tmp_path)  # a name resolves under the project, not the working directory
    out = evaluate_run(resolve(name), meta["evaluation"]["episodes"])
    for mode in ("mean_action", "sampled"):
        _same(out[mode], meta["evaluation"][mode])
    assert out["choices"]["trained_in"] == meta["evaluation"]["scenario"]
    assert main(["evaluate", str(where), "episodes=1", "max_steps=10"]) == 0  # and by path


def test_the_shipped_main_policy_is_the_main_jobs_run():
    """circle12_main is `crowdexp train` with the defaults (the README's main job): its source
    run's own final evaluation is the committed main-job summary, number for number."""
    meta = json.loads((PROJECT_POLICIES / "circle12_main" / "meta.json").read_text())
    summary = json.loads((PROJECT_POLICIES.parent / "train" /
                          "circle12_reference_summary.json").read_text())  # fmt: skip
    assert meta["source"]["fingerprint"] in summary["run_dir"]
    assert meta["iterations"] == summary["iterations"] == 1000
    for mode in ("mean_action", "sampled"):
        _same(meta["run_summary"][mode], summary[mode])


def test_the_weights_only_load_refuses_a_pickle_with_code(tmp_path, capsys):
    bad = tmp_path / "evil"
    shutil.copytree(DEMO, bad)
    marker = tmp_path / "ran"

    class Payload:
        def __reduce__(self):
            return (Path.touch, (marker,))

    torch.save({"actor_head.weight": Payload()}, bad / "weights.pt")
    with pytest.raises(ConfigError, match="weights-only.*pickled") as e:
        load_weights(bad)
    assert str(bad / "weights.pt") in str(e.value) and "\n" not in str(e.value)
    assert not marker.exists()  # the pickled call never ran
    assert main(["evaluate", str(bad), "episodes=1"]) == 2
    err = capsys.readouterr().err.strip()
    assert err.count("\n") == 0 and "weights.pt" in err and not marker.exists()


@pytest.mark.parametrize(
    "damage", ["truncated", "replaced", "meta", "no_meta", "foreign_meta", "config"]
)
def test_a_damaged_shipped_policy_is_named_in_one_line(damage, tmp_path, capsys):
    bad = tmp_path / "bad"
    shutil.copytree(DEMO, bad)
    if damage == "truncated":
        (bad / "weights.pt").write_bytes((DEMO / "weights.pt").read_bytes()[:1000])
        named = "weights.pt"
    elif damage == "replaced":  # a valid tensor file that is not the one meta.json describes
        state = torch.load(DEMO / "weights.pt", weights_only=True)
        torch.save({k: v + 1 for k, v in state.items()}, bad / "weights.pt")
        named = "weights.pt"
    elif damage == "meta":
        (bad / "meta.json").write_text("{not json")
        named = "meta.json"
    elif damage == "no_meta":
        (bad / "meta.json").unlink()
        named = "meta.json"
    elif damage == "foreign_meta":
        (bad / "meta.json").write_text(json.dumps({"format": "something-else"}))
        named = "meta.json"
    else:
        (bad / "config.yaml").write_text("scenario: [1, 2\n")
        named = "config.yaml"
    for argv in (["evaluate", str(bad), "episodes=1"],
                 ["validate", "rimea1", f"policy={bad}", f"out={tmp_path / 'v'}"]):  # fmt: skip
        assert main(argv) == 2, argv
        err = capsys.readouterr().err.strip()
        assert err.startswith("error: ") and err.count("\n") == 0, err
        assert named in err, err


def test_export_writes_a_policy_that_evaluate_render_and_validate_take(
    tmp_path, capsys, monkeypatch
):
    run = tmp_path / "run"
    assert main(["train", f"run_dir={run}", *TINY]) == 0
    out = tmp_path / "policies"
    argv = ["export", str(run), "name=tiny", f"out={out}", "episodes=1"]
    assert main(argv) == 0
    meta = json.loads((out / "tiny" / "meta.json").read_text())
    assert meta["source"]["fingerprint"] and meta["iterations"] == 1
    assert meta["source"]["run_dir"] == run.name  # tmp_path lies outside the working directory
    assert sorted(p.name for p in (out / "tiny").iterdir()) == ["config.yaml", "meta.json",
                                                                 "weights.pt"]  # fmt: skip
    capsys.readouterr()
    assert main(argv) == 2 and "overwrite=true" in capsys.readouterr().err  # never replaced
    assert main([*argv, "overwrite=true"]) == 0
    (tmp_path / "mine").mkdir()
    (tmp_path / "mine" / "notes.txt").write_text("mine")
    assert main(["export", str(run), "name=mine", f"out={tmp_path}", "overwrite=true"]) == 2
    assert (tmp_path / "mine" / "notes.txt").read_text() == "mine"
    # by name, resolved under $CROWDEXP_POLICIES
    monkeypatch.setenv("CROWDEXP_POLICIES", str(out))
    monkeypatch.chdir(tmp_path)
    capsys.readouterr()
    assert main(["evaluate", "tiny", "episodes=1"]) == 0
    _same(json.loads(capsys.readouterr().out)["mean_action"], meta["evaluation"]["mean_action"])
    assert main(["render", "tiny", f"out={tmp_path / 'pics'}"]) == 0
    assert (tmp_path / "pics" / "tiny" / "trajectory.png").is_file()
    assert sorted(p.name for p in (out / "tiny").iterdir()) == ["config.yaml", "meta.json",
                                                                 "weights.pt"]  # fmt: skip
    v = tmp_path / "v"
    assert main(["validate", "rimea1", "policy=tiny", f"out={v}"]) == 0
    assert "ppo:tiny" in (v / "rimea1.csv").read_text()
    assert main(["evaluate", "tiny", "trajectory=true"]) == 2  # read-only
    assert main(["export", str(out / "tiny"), "name=again", f"out={out}"]) == 2


def test_committed_policies_name_no_machine_path_and_are_whole():
    """Every committed policy (results/policies and a campaign's <results>/policies) records
    where it came from without naming the machine it was made on, and its files agree."""
    results = Path(__file__).resolve().parents[1] / "results"
    metas = sorted(results.glob("policies/*/meta.json"))
    metas += sorted(results.glob("*/policies/*/meta.json"))
    assert len(metas) >= len(SHIPPED)
    for meta_path in metas:
        meta = json.loads(meta_path.read_text())
        assert not Path(meta["source"]["run_dir"]).is_absolute(), meta_path
        assert "/tmp/" not in meta_path.read_text() and "/work/" not in meta_path.read_text()
        check_shipped(meta_path.parent)  # weights (size, SHA-256, tensors) and config.yaml
    # and all three files are committed (a *.pt the .gitignore swallowed is not in a clone)
    try:
        tracked = (
            subprocess.run(
                ["git", "ls-files", "-z", "--", "results"],
                cwd=results.parent,
                capture_output=True,
                check=True,
            )
            .stdout.decode()
            .split("\0")
        )
    except (OSError, subprocess.CalledProcessError):
        return  # not a git checkout: the files above are all there is
    for meta_path in metas:
        for name in ("weights.pt", "config.yaml", "meta.json"):
            path = str((meta_path.parent / name).relative_to(results.parent))
            assert path in tracked, f"{path} is not committed (.gitignore?)"
