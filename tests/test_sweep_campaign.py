"""The sweep as a campaign: the reference trial first, committed tables, a fresh storage rebuilt
from them (a finished trial is never trained again, one in flight resumes from its checkpoint
where it has one), and the preset of the SPEC 9.1 sweep at the real budget."""

import csv
import dataclasses
import socket

import optuna
import pandas as pd
import pytest
from omegaconf import OmegaConf
from optuna.trial import TrialState

from crowdexp.cli import main
from crowdexp.commands.sweep import parse, preset_args, read_space
from crowdexp.compose import compose_run
from crowdexp.errors import ConfigError
from crowdexp.experiments.sweep import BASE_OVERRIDES, open_storage, trial_overrides
from crowdexp.experiments.sweep.campaign import INTERMEDIATE, STUDIES, TRIALS, read_trials

TINY = ["ppo.iterations=4", "max_steps=10", "ppo.num_envs=1", "eval_episodes=1",
        "ppo.minibatch_size=512"]  # fmt: skip
PAIR = "polar_vel-egocentric"
STUDY = f"c/{PAIR}"


def run_sweep(tmp_path, trials: int, *extra: str) -> int:
    return main(["sweep", "name=c", "pairs=polar_vel:egocentric", f"trials={trials}",
                 f"dir={tmp_path / 'sweep'}", f"results={tmp_path / 'results'}",
                 "enqueue=reference", "pruner=median", "pruner.n_startup_trials=2",
                 "pruner.n_warmup_steps=1", "ppo.epochs=1", *TINY, *extra])  # fmt: skip


def trials_of(tmp_path) -> list:
    study = optuna.load_study(study_name=STUDY, storage=open_storage("", tmp_path / "sweep"))
    return study.get_trials()


def test_trial_0_is_the_reference_hyperparameters(tmp_path):
    assert run_sweep(tmp_path, 2) == 0
    first = trials_of(tmp_path)[0]
    assert first.number == 0 and first.user_attrs["enqueued"] == "reference"
    # its overrides compose to exactly the config without any hyperparameter override
    base = trial_overrides(("polar_vel", "egocentric"), ["ppo.epochs=1", *TINY], [])
    with_hparams = compose_run(first.user_attrs["overrides"])
    reference = compose_run(base)
    assert dataclasses.asdict(with_hparams.ppo) == dataclasses.asdict(reference.ppo)
    assert dataclasses.asdict(with_hparams.model) == dataclasses.asdict(reference.model)
    # hand-checked against SPEC 8's reference values and the model's defaults
    assert first.params["lr"] == 8.75e-5 and first.params["one_minus_gamma"] == 1 - 0.99259
    assert first.params["common_layers"] == "128x128" and first.params["activation"] == "tanh"
    # a second command line enqueues no second reference
    assert run_sweep(tmp_path, 3) == 0
    assert sum(t.user_attrs.get("enqueued") == "reference" for t in trials_of(tmp_path)) == 1


def test_a_stopped_reference_trial_resumes_as_the_reference_and_once(tmp_path):
    # the reference trial stopped mid-way with a checkpoint: the next command enqueues its resume,
    # tagged as the reference, so enqueue=reference adds no fresh one; a trial that has resumed
    # it (the same directory, later) is not resumed again; one without a checkpoint is not
    from crowdexp.experiments.sweep.campaign import REFERENCE, enqueue_reference
    from crowdexp.experiments.sweep.worker import enqueue_resumes, resume_dir

    study = optuna.create_study(storage=optuna.storages.InMemoryStorage())
    dist = optuna.distributions.FloatDistribution(1e-5, 1e-3, log=True)
    runs = {n: tmp_path / f"trial_{n}" for n in range(3)}
    for n, (tag, kind) in enumerate([(REFERENCE, "interrupted"), (None, "died"),
                                     (None, "error")]):  # fmt: skip
        runs[n].mkdir()
        (runs[n] / "checkpoint.pt").write_bytes(b"")
        attrs = {"run_dir": str(runs[n]), "fail_kind": kind, **({"enqueued": tag} if tag else {})}
        study.add_trial(optuna.trial.create_trial(
            state=TrialState.FAIL, params={"lr": 1e-4 * (n + 1)}, distributions={"lr": dist},
            user_attrs=attrs))  # fmt: skip
    assert enqueue_resumes(study, cap=1) == []  # the error of trial 2 takes the one slot
    assert enqueue_resumes(study, cap=3) == [0, 1]  # an error of the trial itself is no stop
    assert not enqueue_reference(study, {"lr": 8.75e-5})
    waiting = study.get_trials(states=(TrialState.WAITING,))
    assert [t.user_attrs["enqueued"] for t in waiting] == [REFERENCE, "resume 1"]
    assert [resume_dir(t) for t in waiting] == [runs[0], runs[1]]
    assert [t.system_attrs["fixed_params"] for t in waiting] == [{"lr": 1e-4}, {"lr": 2e-4}]
    assert enqueue_resumes(study, cap=4) == []  # once
    (runs[1] / "checkpoint.pt").unlink()  # elsewhere: trial 1 is not resumable here
    fresh = optuna.create_study(storage=optuna.storages.InMemoryStorage())
    for t in study.get_trials(states=(TrialState.FAIL,)):
        fresh.add_trial(t)
    assert enqueue_resumes(fresh, cap=3) == [0]


def test_a_reference_outside_the_space_is_refused_in_one_line(tmp_path, capsys):
    assert run_sweep(tmp_path, 1, "space.lr=[1e-3,1e-2]") == 2
    err = capsys.readouterr().err.strip()
    assert "\n" not in err and "space.lr" in err and "ppo.lr=8.75e-05" in err


def test_the_tables_rebuild_a_fresh_storage_and_nothing_finished_is_trained_again(tmp_path):
    assert run_sweep(tmp_path, 6) == 0
    before = trials_of(tmp_path)
    assert {t.state for t in before} >= {TrialState.COMPLETE, TrialState.PRUNED}
    results = tmp_path / "results"
    rows = read_trials(results)
    assert [int(r["trial"]) for r in rows] == list(range(6))
    text = (results / TRIALS).read_text() + (results / STUDIES).read_text()
    assert str(tmp_path) not in text and socket.gethostname() not in text  # no machine names
    steps = pd.read_parquet(results / INTERMEDIATE)
    assert len(steps) == sum(len(t.intermediate_values) for t in before)

    (tmp_path / "sweep" / "journal.log").unlink()  # a fresh machine: only the tables
    assert run_sweep(tmp_path, 6) == 0  # at its cap: rebuilds, trains nothing
    after = trials_of(tmp_path)
    assert len(after) == 6
    for a, b in zip(before, after, strict=True):
        assert (a.number, a.state, a.value, a.params) == (b.number, b.state, b.value, b.params)
        assert a.intermediate_values == b.intermediate_values  # the pruner's history
        for k in ("energy", "iterations", "train_cpu_s", "eval_mean_reward", "hparams"):
            assert a.user_attrs.get(k) == b.user_attrs.get(k), k
    assert read_trials(results) == rows  # rewritten identically

    # a trial in flight at a stop comes back as FAIL (died) and, with no checkpoint on this
    # machine, is trained again as a new trial (one with a checkpoint resumes: test_sweep.py)
    rows[-1]["state"] = "RUNNING"
    with (results / TRIALS).open("w", newline="") as f:
        w = csv.DictWriter(f, list(rows[0]), lineterminator="\n")
        w.writeheader()
        w.writerows(rows)
    (tmp_path / "sweep" / "journal.log").unlink()
    (tmp_path / "sweep" / PAIR / "trial_5" / "checkpoint.pt").unlink(missing_ok=True)
    assert run_sweep(tmp_path, 7) == 0
    final = trials_of(tmp_path)
    assert final[5].state == TrialState.FAIL and final[5].user_attrs["fail_kind"] == "died"
    assert len(final) == 8 and final[6].state.is_finished() and final[7].state.is_finished()
    assert sum(t.state in (TrialState.COMPLETE, TrialState.PRUNED) for t in final) == 7
    assert not any(t.user_attrs.get("enqueued", "").startswith("resume") for t in final)
    trained = {p.name for p in (tmp_path / "sweep" / PAIR).iterdir()}
    assert {"trial_6", "trial_7"} <= trained  # the two new ones; 0-4 never again (same dirs)


def test_tables_of_other_settings_are_refused(tmp_path, capsys):
    assert run_sweep(tmp_path, 1) == 0
    (only,) = trials_of(tmp_path)  # a cap of 1 trains the reference (enqueued, then asked)
    assert only.state == TrialState.COMPLETE and only.user_attrs["enqueued"] == "reference"
    (tmp_path / "sweep" / "journal.log").unlink()
    assert run_sweep(tmp_path, 1, "reward.c_c=0.1") == 2
    err = capsys.readouterr().err.strip()
    assert "\n" not in err and "other settings" in err and PAIR in err


def test_the_campaign_preset_is_the_issue_38_setting(tmp_path):
    opts, space, rest = parse(["preset=circle12_r4_egocentric"])
    dynamics = ["cart_acc", "cart_vel", "polar_acc", "polar_vel"]
    assert opts.pair_list() == [(d, "egocentric") for d in dynamics]
    assert (opts.trials, opts.sampler_seed, opts.enqueue, opts.pruner) == (
        20, 0, "reference", "median"
    )  # fmt: skip
    pinned = [s.override() for s in space.pinned]
    iterations = compose_run([*BASE_OVERRIDES, *rest, *pinned]).ppo.iterations
    assert iterations == 1000
    assert opts.pruner_params == {"n_startup_trials": 5, "n_warmup_steps": iterations // 4}
    assert pinned == ["ppo.epochs=20"]  # the deviation from SPEC 9.1 docs/sweep.md states
    assert space.hparams({})["ppo.epochs"] == 20
    full, _ = read_space({}, [])
    assert set(space.searched) == set(full.searched) - {"epochs"}
    assert (opts.results, opts.dir) == ("results/sweep_circle12_r4", "outputs/sweeps/circle12_r4")
    # a typed option wins over the preset's
    assert parse(["preset=circle12_r4_egocentric", "trials=3", f"dir={tmp_path}"])[0].trials == 3


@pytest.mark.parametrize(
    ("text", "words"),
    [("tirals: 3\n", "unknown key 'tirals'"), ("[1, 2]\n", "not a mapping"),
     ("trials: [3\n", "cannot be read"), ("trials: -1\n", "trials")],
)  # fmt: skip
def test_bad_presets_are_one_line(tmp_path, capsys, text, words):
    path = tmp_path / "p.yaml"
    path.write_text(text)
    assert main(["sweep", f"preset={path}", f"dir={tmp_path}"]) == 2
    err = capsys.readouterr().err.strip()
    assert "\n" not in err and words in err


def test_an_unknown_preset_names_the_known_ones():
    with pytest.raises(ConfigError, match="allowed values: circle12_r4_egocentric"):
        preset_args("nope")


def test_the_report_of_a_campaign_is_hand_checked(tmp_path):
    from crowdexp.experiments.sweep.campaign_report import report

    rows = [  # pair, trial, state, reward, trial_cpu_s, enqueued
        ("a-egocentric", 0, "COMPLETE", 1.0, 3600, ""),
        ("a-egocentric", 1, "PRUNED", -5.0, 1800, ""),
        ("a-egocentric", 2, "RUNNING", None, None, ""),
        ("b-egocentric", 0, "COMPLETE", 2.0, 3600, "reference"),
        ("b-egocentric", 1, "FAIL", None, None, ""),
    ]
    table = pd.DataFrame(rows, columns=["pair", "trial", "state", "reward", "trial_cpu_s",
                                        "enqueued"])  # fmt: skip
    table["fail_kind"] = ["", "", "", "", "died"]
    table["iterations"] = [1000, 250, None, 1000, None]
    table["reward_se"], table["energy"], table["energy_se"] = 0.5, 30.0, 0.1
    table["hparams"] = "ppo.lr=0.001 ppo.epochs=20"
    table.to_csv(tmp_path / "trials.csv", index=False)
    report(tmp_path, tmp_path / "figures", cap=4)
    prog = pd.read_csv(tmp_path / "progress.csv").set_index("pair")
    # the finished trials' mean CPU time: (3600 + 1800 + 3600) / 3 = 3000 s
    assert prog.loc["a-egocentric", ["done", "pruned", "running", "cpu_h"]].tolist() == [
        2, 1, 1, 1.5
    ]  # fmt: skip
    assert prog.loc["a-egocentric", "cpu_h_left"] == 1.7  # 2 trials left x 3000 s
    assert prog.loc["b-egocentric", ["done", "failed", "cpu_h", "cpu_h_left"]].tolist() == [
        1, 1, 1.0, 2.5
    ]  # fmt: skip
    assert prog.loc["all", ["done", "iterations_trained", "cpu_h", "cpu_h_left"]].tolist() == [
        3, 2250, 2.5, 4.2
    ]  # fmt: skip
    top = pd.read_csv(tmp_path / "top5.csv")
    assert top[["pair", "rank", "trial", "reference"]].values.tolist() == [
        ["a-egocentric", 1, 0, False], ["b-egocentric", 1, 0, True]
    ]  # fmt: skip
    assert (tmp_path / "figures" / "top5.png").stat().st_size > 10_000
    summary = (tmp_path / "figures" / "summary.md").read_text()
    assert "| b-egocentric | 1/4 | 0 | 0 | 1.00 | 2.5 | #0: 2.00 ± 0.50, 30.0 | 1 |" in summary
    # best files: only of the pairs with all their trials done (no retraining takes the best
    # of a pair's first few trials); here neither has its 4
    assert not list((tmp_path / "best").glob("*.yaml"))
    report(tmp_path, tmp_path / "figures", cap=1)  # both pairs done
    best = OmegaConf.load(tmp_path / "best" / "b-egocentric.yaml")
    assert best.reference and list(best.overrides) == ["ppo.lr=0.001", "ppo.epochs=20"]
    assert not OmegaConf.load(tmp_path / "best" / "a-egocentric.yaml").reference
    report(tmp_path, tmp_path / "figures", cap=2)  # a has 2 done, b 1: b's file goes
    assert sorted(p.name for p in (tmp_path / "best").glob("*.yaml")) == ["a-egocentric.yaml"]


def test_the_committed_campaign_report_is_what_its_tables_give_and_the_docs_quote_it(tmp_path):
    """``results/sweep_circle12_r4``: the report regenerates byte for byte from ``trials.csv``,
    and the progress blocks of the manual's sweep page (docs/sweep.md) and of the README are its
    ``summary.md`` (until the first trial lands: a note)."""
    import shutil
    from pathlib import Path

    from crowdexp.experiments.sweep.campaign_report import report

    root = Path(__file__).resolve().parents[1]
    blocks = []  # the manual's sweep page and the front page's headline results
    for page in (root / "docs" / "sweep.md", root / "README.md"):
        block = page.read_text().split("<!-- sweep-campaign-progress -->", 1)[1]
        blocks.append(block.split("<!-- /sweep-campaign-progress -->", 1)[0])
    committed = root / "results" / "sweep_circle12_r4"
    if not (committed / TRIALS).exists():
        assert all("No trial has finished yet" in block for block in blocks)
        return
    copy = tmp_path / "r"
    shutil.copytree(committed, copy)
    report(copy, copy / "figures", cap=20)
    for name in ("top5.csv", "progress.csv", "figures/summary.md"):
        assert (copy / name).read_text() == (committed / name).read_text(), name
    names = sorted(p.name for p in (committed / "best").glob("*.yaml"))
    assert sorted(p.name for p in (copy / "best").glob("*.yaml")) == names
    for name in names:
        assert (copy / "best" / name).read_text() == (committed / "best" / name).read_text()
    for block in blocks:
        assert (committed / "figures" / "summary.md").read_text().strip() in block
