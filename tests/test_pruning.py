"""Pruning in the sweep: the train hook, the reported running objective, PRUNED trials and the
cap, a killed worker with pruning on (journal and PostgreSQL), and the measured-sweep chain."""

import csv
import json
import shlex
import signal
import subprocess
import sys
import uuid
from pathlib import Path

import optuna
import pytest
from optuna.trial import TrialState

from crowdexp.analysis.runs.final_values import tail_rows
from crowdexp.cli import main
from crowdexp.commands.sweep import parse
from crowdexp.compose import compose_run
from crowdexp.experiments.sweep import objective_from_metrics, open_storage
from crowdexp.experiments.sweep.pruning import Reporter, make_pruner
from crowdexp.runs.lock import RunLock
from crowdexp.runs.train import train

REPO = Path(__file__).resolve().parents[1]
TINY = ["ppo.epochs=1", "max_steps=10", "ppo.num_envs=1", "eval_episodes=1",
        "ppo.minibatch_size=512", "threads=1"]  # fmt: skip
STEADY = ("time", "cpu_time", "charts/samples_per_s", "charts/rollout_s", "charts/update_s")


def trials_of(storage) -> list:
    return [t for n in optuna.get_all_study_names(storage)
            for t in optuna.load_study(study_name=n, storage=storage).get_trials()]  # fmt: skip


def read_rows(path: Path) -> list[dict]:
    with path.open() as f:
        return list(csv.DictReader(f))


def check_pruned_study(trials: list, cap: int) -> None:
    """COMPLETE + PRUNED fill the cap (as Optuna's MaxTrialsCallback counts); every trial's run
    directory says how it ended; reported values are the running objective."""
    slot = [t for t in trials if t.state in (TrialState.COMPLETE, TrialState.PRUNED)]
    assert len(slot) == cap and not [t for t in trials if t.state == TrialState.RUNNING]
    for t in slot:
        run_dir = Path(t.user_attrs["run_dir"])
        rows = read_rows(run_dir / "metrics.csv")
        assert t.last_step == len(rows) == t.user_attrs["iterations"]
        assert sorted(t.intermediate_values) == list(range(1, len(rows) + 1))
        if t.state == TrialState.COMPLETE:  # the last report is the objective itself
            assert (run_dir / "summary.json").exists() and not (run_dir / "pruned.json").exists()
            assert t.intermediate_values[t.last_step] == pytest.approx(t.value, rel=1e-12)
        else:  # stopped early: a marker, no final evaluation; Optuna's value is the last report
            marker = json.loads((run_dir / "pruned.json").read_text())
            assert marker["state"] == "PRUNED" and marker["iterations_done"] == len(rows)
            assert marker["iterations"] > len(rows)  # never pruned once fully trained
            assert not (run_dir / "summary.json").exists()
            assert t.value == t.intermediate_values[t.last_step] == marker["running_reward"]
            assert t.user_attrs["pruned_at"] == len(rows) and t.user_attrs["reward"] == t.value


# ------------------------------------------------------------------------------------ train hook
def test_the_iteration_hook_only_observes_and_can_stop_training(tmp_path):
    over = ["scenario=circle6", "ppo.iterations=2", "progress=false", *TINY[:-1]]
    seen = []
    train(compose_run([*over, f"run_dir={tmp_path}/a"]))
    train(compose_run([*over, f"run_dir={tmp_path}/b"]), on_iteration=lambda k, r: seen.append(r))
    a, b = (read_rows(tmp_path / x / "metrics.csv") for x in "ab")
    assert len(a) == len(b) == 2 and [int(r["iteration"]) for r in seen] == [0, 1]
    for ra, rb, rs in zip(a, b, seen, strict=True):  # bit-identical numbers with the hook
        assert {k: v for k, v in ra.items() if k not in STEADY} == {
            k: v for k, v in rb.items() if k not in STEADY
        }
        assert float(rb["reward"]) == rs["reward"]

    def stop(done, row):
        if done == 1:
            raise optuna.TrialPruned("enough")

    with pytest.raises(optuna.TrialPruned):
        train(compose_run([*over, f"run_dir={tmp_path}/c"]), on_iteration=stop)
    assert len(read_rows(tmp_path / "c" / "metrics.csv")) == 1
    assert not (tmp_path / "c" / "summary.json").exists()
    RunLock(tmp_path / "c").check()  # released: the directory can be trained again


# ------------------------------------------------------------------------------- running value
class FakeTrial:
    def __init__(self, prune_at: int | None = None):
        self.reports, self.prune_at = [], prune_at

    def report(self, value, step):
        self.reports.append((step, value))

    def should_prune(self):
        return self.reports[-1][0] == self.prune_at


def test_the_running_value_ends_at_the_objective(tmp_path):
    # 40 iterations, reward = iteration: window ceil(0.05 * 40) = 2 rows, so the reports are
    # 0 (one row), then mean(k-2, k-1): 0.5, 1.5, ..., and 38.5 after iteration 40: the objective
    rows = tail_rows(40)
    trial = FakeTrial(prune_at=40)  # the last iteration: trained in full, never pruned
    reporter = Reporter(trial, rows, 40)
    lines = ["iteration,reward,energy,success_rate"]
    for i in range(40):
        reporter(i + 1, {"reward": float(i)})
        lines.append(f"{i},{i},{2 * i},0.5")
    (tmp_path / "metrics.csv").write_text("\n".join(lines) + "\n")
    assert rows == 2 and trial.reports[:3] == [(1, 0.0), (2, 0.5), (3, 1.5)]
    assert (
        trial.reports[-1]
        == (40, 38.5)
        == (40, objective_from_metrics(tmp_path / "metrics.csv")["reward"])
    )
    nan = Reporter(FakeTrial(), 2, 10)  # non-finite rewards are left out, as in the objective
    nan(1, {"reward": float("nan")})
    nan(2, {"reward": 3.0})
    assert nan.trial.reports == [(2, 3.0)]
    stops = Reporter(FakeTrial(prune_at=3), 2, 10)
    with pytest.raises(optuna.TrialPruned, match="after iteration 3"):
        for k in range(1, 10):
            stops(k, {"reward": 1.0})
    assert stops.last == (3, 1.0)


# ------------------------------------------------------------------------------------- options
def test_pruner_options_become_optuna_pruners(tmp_path):
    opts = parse([f"dir={tmp_path}", "pruner=median", "pruner.n_startup_trials=3",
                  "pruner.n_warmup_steps=10"])[0]  # fmt: skip
    assert (opts.pruner, opts.pruner_params) == ("median", {"n_startup_trials": 3,
                                                            "n_warmup_steps": 10})  # fmt: skip
    median = make_pruner("median", opts.pruner_params, 1000)
    assert isinstance(median, optuna.pruners.MedianPruner)
    assert (median._n_startup_trials, median._n_warmup_steps, median._interval_steps) == (3, 10, 1)
    hb = make_pruner("hyperband", {"reduction_factor": 2}, 80)
    assert isinstance(hb, optuna.pruners.HyperbandPruner)
    assert (hb._min_resource, hb._max_resource, hb._reduction_factor) == (1, 80, 2)
    assert isinstance(make_pruner("none", {}, 80), optuna.pruners.NopPruner)
    assert parse([f"dir={tmp_path}"])[0].pruner == "none"  # the SPEC sweep: no pruning


@pytest.mark.parametrize(
    "args, words",
    [
        (["pruner=mediam"], ["pruner='mediam'", "hyperband, median, none"]),
        (["pruner=median", "pruner.n_startup_trials=-1"], ["pruner.n_startup_trials=-1", "[0, "]),
        (["pruner=median", "pruner.n_startup=3"], ["pruner.n_startup", "pruner.n_warmup_steps"]),
        (["pruner=median", "pruner.min_resource=2"], ["pruner=hyperband", "pruner.n_min_trials"]),
        (["pruner.n_warmup_steps=2"], ["pruner=median", "with pruner=none"]),
        (["pruner=hyperband", "pruner.reduction_factor=x"], ["reduction_factor='x'", "integer"]),
        (["pruner=hyperband", "pruner.min_resource=9", "ppo.iterations=5"],
         ["pruner.min_resource=9", "max_resource=5"]),
    ],
)  # fmt: skip
def test_bad_pruner_options_are_one_line(args, words, tmp_path, capsys):
    assert main(["sweep", f"dir={tmp_path}", *args]) == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith("error:") and "\n" not in err and "Traceback" not in err
    for w in words:
        assert w in err, err
    assert list(tmp_path.iterdir()) == []  # nothing written


@pytest.mark.parametrize(
    "args, words",
    [
        (["sweeps=[nocolon]"], ["nocolon", "label:dir"]),
        (["sweeps=[a:{tmp}]"], ["no trials.csv", "export_only=true"]),
        (["sweeps=[a/b:{tmp}]"], ["sweeps label", "a/b"]),
        (["results={tmp}"], ["no summary.csv"]),
    ],
)
def test_bad_analyze_sweep_input_is_one_line(args, words, tmp_path, capsys):
    assert main(["analyze", "sweep", *(a.format(tmp=tmp_path) for a in args)]) == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith("error:") and "\n" not in err
    for w in words:
        assert w in err, err


# -------------------------------------------------------------- the measured-sweep chain, tiny
def make_commands(target: str, **variables: str) -> list[list[str]]:
    """The command lines of a make target as make would run them (BIN/crowdexp ...); a recursive
    ``make`` line is left out, the lines of that make follow it."""
    cmd = ["make", "-s", "-n", "-C", str(REPO), target, "BIN=BIN",
           *(f"{k}={v}" for k, v in variables.items())]  # fmt: skip
    text = subprocess.run(cmd, capture_output=True, text=True, check=True).stdout
    lines = [shlex.split(line) for line in text.replace("\\\n", " ").splitlines() if line.strip()]
    lines = [line for line in lines if line[0] != "make"]
    assert all(line[0] == "BIN/crowdexp" for line in lines), lines
    return [line[1:] for line in lines]


@pytest.mark.slow
def test_sweep_demo_chain_on_a_tiny_budget(tmp_path, monkeypatch, capsys):
    monkeypatch.chdir(REPO)  # make's relative defaults are replaced by the variables below
    budget = " ".join(["trials=3", "ppo.iterations=2", *TINY[:-1]])
    variables = {"SWEEP_DEMO_DIR": f"{tmp_path}/sweeps/demo", "SWEEP_DEMO_BUDGET": budget,
                 "SWEEP_DEMO_RESULTS": f"{tmp_path}/results",
                 "SWEEP_DEMO_PRUNER": "pruner=median pruner.n_startup_trials=1"}  # fmt: skip
    commands = make_commands("sweep-demo", **variables)
    # the two sweeps side by side (make -j2: either may print first), then the report
    assert len(commands) == 3 and sorted("pruner=none" in c for c in commands[:2]) == [0, 1]
    assert commands[2][:2] == ["analyze", "sweep"]
    for args in commands:
        assert main(args) == 0, args
    none = trials_of(open_storage("", tmp_path / "sweeps" / "demo-none"))
    median = trials_of(open_storage("", tmp_path / "sweeps" / "demo-median"))
    assert [t.state for t in none] == [TrialState.COMPLETE] * 3
    assert not any(t.intermediate_values for t in none)  # pruner=none reports nothing
    check_pruned_study(median, cap=3)
    pruned = [t for t in median if t.state == TrialState.PRUNED]
    assert pruned  # this seed prunes (trial 0 leads at every step)
    # the same sampler seed: the first trial is the same in both, to the last bit
    assert median[0].params == none[0].params and median[0].value == none[0].value

    results = tmp_path / "results"
    summary = {r["sweep"]: r for r in read_rows(results / "summary.csv")}
    assert summary["none"]["trials"] == summary["median"]["trials"] == "3"
    assert int(summary["median"]["pruned"]) == len(pruned)
    assert int(summary["median"]["iterations_trained"]) == sum(t.last_step for t in median)
    assert int(summary["none"]["iterations_trained"]) == 6
    ratio = float(summary["median"]["cpu_h"]) / float(summary["none"]["cpu_h"])
    assert float(summary["median"]["cpu_ratio"]) == pytest.approx(ratio)  # (tiny: overheads)
    assert float(summary["none"]["best_reward"]) == max(t.value for t in none)
    for path in results.glob("*.csv"):  # committed tables name no machine paths
        assert str(tmp_path) not in path.read_text() and "/tmp" not in path.read_text()
    # the figures again, from the committed tables alone
    for d in ("demo-none", "demo-median"):
        for p in sorted((tmp_path / "sweeps" / d).rglob("*"), reverse=True):
            p.unlink() if p.is_file() else p.rmdir()
    capsys.readouterr()
    (args,) = make_commands("sweep-demo-figures", **variables)
    assert main(args) == 0
    assert (results / "figures" / "top5_polar_vel-egocentric.png").stat().st_size > 10_000
    assert (
        "| median | polar_vel-egocentric | 3 |" in (results / "figures" / "summary.md").read_text()
    )


def test_hyperband_prunes_and_a_study_refuses_another_pruner(tmp_path, capsys):
    args = ["sweep", "pairs=polar_vel:egocentric", "trials=4", f"dir={tmp_path}", "worker=0",
            "ppo.iterations=4", *TINY, "pruner=hyperband", "pruner.reduction_factor=2"]  # fmt: skip
    assert main(args) == 0
    trials = trials_of(open_storage("", tmp_path))
    check_pruned_study(trials, cap=4)
    assert [t.state for t in trials].count(TrialState.PRUNED) >= 1
    assert main([*args, "pruner.min_resource=2"]) == 2
    assert "started with pruner hyperband (min_resource=1, max_resource=4, reduction_factor=2" in (
        capsys.readouterr().err
    )
    assert main([*args[:-2], "pruner=median"]) == 2
    assert main([*args[:-2]]) == 2  # pruner=none
    assert main(args) == 0  # the same pruner again: nothing to train, exported
    assert len(trials_of(open_storage("", tmp_path))) == 4


# ------------------------------------------------------------------ a killed worker, pruning on
# the first worker, killed (SIGKILL) mid-trial: trial 2, after it reported 2 iterations
DYING_WORKER = """
import os, signal, sys
from crowdexp.cli import main
from crowdexp.experiments.sweep import pruning
call = pruning.Reporter.__call__
def dying(self, done, row):
    if self.trial.number == 2 and done == 3:
        os.kill(os.getpid(), signal.SIGKILL)
    call(self, done, row)
pruning.Reporter.__call__ = dying
sys.exit(main(["sweep", *sys.argv[1:]]))
"""


@pytest.mark.slow
@pytest.mark.parametrize("kind", ["journal", pytest.param("postgres", marks=pytest.mark.postgres)])
def test_killed_worker_with_pruning_restarts_and_fills_the_cap(kind, tmp_path, request, capsys):
    d = tmp_path / "sweep"
    url = request.getfixturevalue("postgres_url") if kind == "postgres" else ""
    name = f"kill-{uuid.uuid4().hex[:8]}"  # a fresh study on a shared server
    args = ["pairs=polar_vel:egocentric", "trials=3", f"dir={d}", "worker=0", f"name={name}",
            f"storage={url}", "pruner=median", "pruner.n_startup_trials=1",
            "pruner.n_warmup_steps=2", "ppo.iterations=4", *TINY]  # fmt: skip
    r = subprocess.run([sys.executable, "-c", DYING_WORKER, *args], capture_output=True,
                       text=True, timeout=300)  # fmt: skip
    assert r.returncode == -signal.SIGKILL, r.stdout + r.stderr
    storage = open_storage(url, d)
    before = {t.number: t for t in trials_of(storage)}
    assert [t.state for t in before.values()][2:] == [TrialState.RUNNING]
    assert sorted(before[2].intermediate_values) == [1, 2]  # killed after 2 reports
    assert main(["sweep", *args]) == 0  # the restarted worker, here
    assert "trial 2 marked failed" in capsys.readouterr().out
    after = {t.number: t for t in trials_of(storage)}
    assert after[2].state == TrialState.FAIL and after[2].user_attrs["fail_kind"] == "died"
    for n in (0, 1):  # finished and pruned trials stay as they were
        was, now = before[n], after[n]
        assert (now.state, now.value, now.params) == (was.state, was.value, was.params)
    check_pruned_study([t for n, t in after.items() if n != 2], cap=3)
    assert sorted(after) == [0, 1, 2, 3]  # the killed trial replaced once
    assert any(t.state == TrialState.PRUNED for t in after.values())
