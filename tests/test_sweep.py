"""The hyperparameter sweep: search space, cap with racing workers, dead workers, storages."""

import csv
import dataclasses
import math
import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import optuna
import pytest
from omegaconf import OmegaConf
from optuna.trial import TrialState

from crowdexp.cli import main
from crowdexp.commands.run import best_settings
from crowdexp.commands.sweep import SweepOptions, parse, read_space
from crowdexp.compose import compose_run
from crowdexp.config import values_of
from crowdexp.errors import ConfigError
from crowdexp.experiments.sweep import (
    BASE_OVERRIDES,
    HOST,
    PID_NS,
    SPACE,
    fail_dead_trials,
    objective_from_metrics,
    open_storage,
    process_start,
    takes_slot,
)
from crowdexp.paths import conf_dir
from crowdexp.registry import options

TINY = ["ppo.iterations=1", "ppo.epochs=1", "max_steps=10", "ppo.num_envs=1", "eval_episodes=1",
        "ppo.minibatch_size=512"]  # fmt: skip
PAIRS = "pairs=polar_vel:egocentric,cart_acc:absolute"


def sweep_cmd(*args: str) -> list[str]:
    return [sys.executable, "-m", "crowdexp.cli", "sweep", *args]


def studies(storage) -> dict[str, list]:
    return {n: optuna.load_study(study_name=n, storage=storage).get_trials()
            for n in optuna.get_all_study_names(storage)}  # fmt: skip


def check_finished_sweep(storage, sweep_dir: Path, cap: int, n_pairs: int) -> dict[str, int]:
    """Every study at its cap, every trial distinct and saved; returns over-cap placeholders."""
    found = studies(storage)
    assert len(found) == n_pairs
    over = {}
    for name, trials in found.items():
        done = [t for t in trials if t.state == TrialState.COMPLETE]
        assert len(done) == cap, (name, [(t.number, t.state, t.user_attrs) for t in trials])
        assert len({tuple(sorted(t.params.items())) for t in done}) == cap  # distinct params
        assert len({t.user_attrs["run_dir"] for t in done}) == cap
        for t in done:
            run_dir = Path(t.user_attrs["run_dir"])
            assert run_dir.is_relative_to(sweep_dir) and (run_dir / "config.yaml").exists()
            assert (run_dir / "summary.json").exists() and math.isfinite(t.value)
        assert not [t for t in trials if t.state == TrialState.RUNNING]
        over[name] = sum(t.user_attrs.get("fail_kind") == "over_cap" for t in trials)
    with (sweep_dir / "top5.csv").open() as f:
        rows = list(csv.DictReader(f))
    assert len(rows) == n_pairs * min(cap, 5)
    assert {r["rank"] for r in rows} == {str(k) for k in range(1, min(cap, 5) + 1)}
    assert all(r["energy"] and r["param.lr"] for r in rows)
    assert len(list((sweep_dir / "best").glob("*.yaml"))) == n_pairs
    return over


def wait_for_trials(proc, sweep_dir: Path, seconds: float, enough) -> tuple[object, list]:
    """Poll the journal of a sweep running in ``proc`` until ``enough(done, running)`` (its
    COMPLETE trials, and its RUNNING ones whose process is recorded) or ``seconds`` pass; returns
    the storage and the running trials."""
    storage, deadline, running = None, time.time() + seconds, []
    while time.time() < deadline and proc.poll() is None:
        time.sleep(0.2)
        if not (sweep_dir / "journal.log").exists():
            continue
        storage = storage or open_storage("", sweep_dir)
        trials = sum(studies(storage).values(), [])
        done = [t for t in trials if t.state == TrialState.COMPLETE]
        running = [t for t in trials if t.state == TrialState.RUNNING and "process" in t.user_attrs]
        if enough(done, running):
            break
    return storage, running


# ---------------------------------------------------------------------------------- search space
def test_search_space_is_the_spec_one_and_maps_to_overrides():
    space, rest = read_space({}, [])
    assert rest == [] and set(space.searched) == set(SPACE)
    d = space.searched
    assert (d["lr"].low, d["lr"].high, d["lr"].log) == (1e-5, 1e-2, True)
    assert (d["one_minus_gamma"].low, d["one_minus_gamma"].high, d["one_minus_gamma"].log) == (
        1e-4, 0.1, True
    )  # fmt: skip
    assert (d["epochs"].low, d["epochs"].high) == (15, 40)
    assert set(d["activation"].choices) == {"relu", "leaky_relu", "tanh"}
    assert len(d["common_layers"].choices) == 5
    params = {"lr": 3e-4, "one_minus_gamma": 0.01, "gae_lambda": 0.9, "clip_coef": 0.1,
              "target_kl": 0.02, "ent_coef": 0.0, "epochs": 17, "activation": "leaky_relu",
              "proprio_layers": "32x32x32", "neighbour_layers": "128x128",
              "common_layers": "64x64"}  # fmt: skip
    trial = optuna.trial.FixedTrial(params)
    cfg = compose_run([*BASE_OVERRIDES, *space.hparams_text(space.suggest(trial))])
    assert cfg.scenario.name == "circle12_r4" and cfg.perception.kind == "agents"
    assert cfg.ppo.lr == 3e-4 and cfg.ppo.gamma == pytest.approx(0.99)  # gamma = 1 - 0.01
    assert cfg.ppo.epochs == 17 and cfg.ppo.ent_coef == 0.0
    assert cfg.model.activation == "leaky_relu"
    assert cfg.model.proprio_layers == [32, 32, 32] and cfg.model.neighbour_layers == [128, 128]
    assert cfg.model.common_layers == [64, 64]


def test_space_options_change_ranges_fix_and_pin():
    space, rest = read_space(
        {"lr": "[1e-4,1e-3]", "activation": "tanh", "common_layers": "[64x64,256x256]"},
        ["ppo.epochs=1", "max_steps=10"],
    )
    assert (space.searched["lr"].low, space.searched["lr"].high, space.searched["lr"].log) == (
        1e-4, 1e-3, True
    )  # fmt: skip
    assert "activation" not in space.searched and space.fixed == {"activation": "tanh"}
    assert "epochs" not in space.searched and space.pinned_keys() == {"ppo.epochs"}
    assert rest == ["max_steps=10"]
    hp = space.hparams_text({"lr": 2e-4, "common_layers": "256x256"})
    assert hp == ["ppo.lr=0.0002", "model.activation=tanh", "model.common_layers=[256,256]",
                  "ppo.epochs=1"]  # fmt: skip
    values = space.hparams({"lr": 2e-4, "common_layers": "256x256"})  # the same, as values
    assert values == {"ppo.lr": 2e-4, "model.activation": "tanh",
                      "model.common_layers": [256, 256], "ppo.epochs": 1}  # fmt: skip
    with pytest.raises(ConfigError, match="allowed keys"):
        read_space({"lrr": "1"}, [])


def test_space_options_in_hydra_grammar_drop_add_and_set_fields():
    space, rest = read_space(
        ["~space.lr", "+space.vf_coef={key:ppo.vf_coef,kind:float,low:0.1,high:1.0}",
         "space.epochs.high=20", "space.one_minus_gamma.log=false"],
        ["ppo.lr=1e-3"],
    )  # fmt: skip
    assert "lr" not in space.params and rest == ["ppo.lr=1e-3"]  # not searched: a plain override
    vf = space.searched["vf_coef"]
    assert list(space.searched)[-1] == "vf_coef" and (vf.low, vf.high, vf.log) == (0.1, 1.0, False)
    assert (space.searched["epochs"].low, space.searched["epochs"].high) == (15, 20)
    assert not space.searched["one_minus_gamma"].log
    assert space.hparams_text({"vf_coef": 0.5}) == ["ppo.vf_coef=0.5"]
    assert space.hparams({"vf_coef": 0.5}) == {"ppo.vf_coef": 0.5}
    with pytest.raises(ConfigError, match="in the space already"):
        read_space(["+space.lr={key:ppo.lr,kind:float,low:0.1,high:1.0}"], [])
    with pytest.raises(ConfigError, match="allowed fields"):
        read_space(["space.lr.lowest=0.1"], [])


def test_pairs_as_a_list_or_a_comma_string_and_literal_paths(tmp_path):
    forms = ["pairs=[polar_vel:egocentric,cart_vel:*]", "pairs=polar_vel:egocentric,cart_vel:*",
             "pairs='polar_vel:egocentric,cart_vel:*'"]  # fmt: skip
    got = [parse([f, f"dir={tmp_path}"])[0].pair_list() for f in forms]
    want = sorted([("polar_vel", "egocentric"), *[("cart_vel", f) for f in options("frame")]])
    assert all(g == want for g in got)
    opts, _, rest = parse([f"dir={tmp_path}/a,b", "storage=/tmp/x?y=z", "scenario=circle6"])
    assert (opts.dir, opts.storage, rest) == (f"{tmp_path}/a,b", "/tmp/x?y=z", ["scenario=circle6"])


def test_a_space_file_of_your_own_is_what_the_sweep_searches(tmp_path, monkeypatch, capsys):
    conf = tmp_path / "conf"
    shutil.copytree(conf_dir(), conf)
    monkeypatch.setenv("CROWDEXP_CONF", str(conf))
    mine = conf / "sweep" / "mine.yaml"
    mine.write_text(
        "lr: {key: ppo.lr, kind: float, low: 1.0e-4, high: 2.0e-4, log: true}\n"
        "vf_coef: {key: ppo.vf_coef, kind: categorical, choices: [0.25, 0.75]}\n"
    )
    assert list(read_space({}, [], "mine")[0].searched) == ["lr", "vf_coef"]
    assert list(read_space({}, [], str(mine))[0].searched) == ["lr", "vf_coef"]  # by path
    d = tmp_path / "sweep"
    args = ["sweep", "pairs=polar_vel:egocentric", "trials=2", "space=mine", f"dir={d}", *TINY]
    assert main(args) == 0
    trials = studies(open_storage("", d))["default/polar_vel-egocentric"]
    done = [t for t in trials if t.state == TrialState.COMPLETE]
    assert len(done) == 2
    for t in done:
        assert set(t.params) == {"lr", "vf_coef"}
        cfg = OmegaConf.load(Path(t.user_attrs["run_dir"]) / "config.yaml")
        assert 1e-4 <= cfg.ppo.lr <= 2e-4 and cfg.ppo.vf_coef in (0.25, 0.75)
        assert cfg.model.activation == compose_run([]).model.activation  # searched no more
    # the best trial's hyperparameters as typed values and as overrides, which read the same
    best = OmegaConf.to_container(OmegaConf.load(d / "best" / "polar_vel-egocentric.yaml"))
    assert set(best["values"]) == {"ppo.lr", "ppo.vf_coef"}
    from_text = best_settings({"overrides": best["overrides"]})
    assert values_of(best_settings(best)) == values_of(from_text)
    # an edited file is another space: the study started with the old one refuses it
    mine.write_text("lr: {key: ppo.lr, kind: float, low: 1.0e-4, high: 3.0e-4, log: true}\n")
    assert main(args) == 2
    assert "another search space" in capsys.readouterr().err
    bad = tmp_path / "bad.yaml"
    bad.write_text("lr: {key: ppo.lr, kind: floot, low: 1.0e-4, high: 2.0e-4}\n")
    assert main(["sweep", f"space={bad}", f"dir={d}"]) == 2
    err = capsys.readouterr().err.strip()
    assert "\n" not in err and "lr.kind" in err and "allowed values" in err


def test_sweep_help_lists_the_options(tmp_path, monkeypatch, capsys):
    monkeypatch.chdir(tmp_path)
    assert main(["sweep", "--help"]) == 0
    out = capsys.readouterr().out
    assert out.startswith("usage: crowdexp sweep")
    for f in dataclasses.fields(SweepOptions):
        assert f"  {f.name}=" in out
    assert "conf/sweep/" in out and "space.<name>=[low,high]" in out
    assert main(["sweep", "trials=3", "-h"]) == 0
    assert list(tmp_path.iterdir()) == []  # nothing written


def test_objective_is_the_mean_over_the_last_five_percent(tmp_path):
    path = tmp_path / "metrics.csv"
    # 40 iterations, reward = iteration: window ceil(0.05 * 40) = 2 rows (38, 39) -> mean 38.5,
    # standard error stdev(38, 39) / sqrt(2) = 0.7071 / 1.4142 = 0.5
    lines = ["iteration,reward,energy,success_rate"]
    lines += [f"{i},{i},{2 * i},0.5" for i in range(40)]
    path.write_text("\n".join(lines) + "\n")
    out = objective_from_metrics(path)
    assert out["window"] == 2 and out["reward"] == 38.5 and out["reward_se"] == pytest.approx(0.5)
    assert out["energy"] == 77.0 and out["success_rate"] == 0.5


# -------------------------------------------------------------------------------------- liveness
def test_running_trials_of_dead_workers_are_failed_and_free_their_slot(tmp_path):
    storage = open_storage("", tmp_path)
    study = optuna.create_study(study_name="s", storage=storage, direction="maximize")
    gone = subprocess.Popen(["true"])
    gone.wait()
    me = {"host": HOST, "pidns": PID_NS, "pid": os.getpid(), "start": process_start(os.getpid())}
    attrs = {
        "dead_here": {"process": {**me, "pid": gone.pid}},
        "silent_elsewhere": {
            "process": {"host": "elsewhere", "pid": 1, "start": "1"},
            "heartbeat": time.time() - 1000,
        },  # fmt: skip
        "alive_here": {"process": me, "heartbeat": time.time()},
        "alive_elsewhere": {
            "process": {"host": "elsewhere", "pid": 1, "start": "1"},
            "heartbeat": time.time(),
        },  # fmt: skip
        "just_asked": {},  # no attributes yet: alive until stale_after past its start
    }
    for values in attrs.values():
        trial = study.ask()
        for k, v in values.items():
            trial.set_user_attr(k, v)
    done = study.ask()
    study.tell(done, 1.0)
    assert fail_dead_trials(study, stale_after=600) == [0, 1]
    trials = study.get_trials()
    running, fail, complete = TrialState.RUNNING, TrialState.FAIL, TrialState.COMPLETE
    assert [t.state for t in trials] == [fail, fail, running, running, running, complete]
    assert (
        trials[0].user_attrs["fail_kind"] == "died"
        and "gone" in trials[0].user_attrs["fail_reason"]
    )
    assert "heartbeat" in trials[1].user_attrs["fail_reason"]
    assert [takes_slot(t) for t in trials] == [False, False, True, True, True, True]


# ------------------------------------------------------------------------------------- bad input
@pytest.mark.parametrize(
    "args, words",
    [
        (["storage=postgresql://nobody@127.0.0.1:1/x"], ["cannot open storage", "127.0.0.1"]),
        (["space.learning_rate=[1e-4,1e-3]"], ["space.learning_rate", "allowed keys", "lr"]),
        (["space.lr=[1e-4]"], ["space.lr", "two numbers"]),
        (["pairs=polar_vel:ego"], ["frame", "egocentric"]),
        (["dynamics=polar_vel"], ["pairs="]),
        (["trials=many"], ["trials"]),
        (["ppo.lrr=1"], ["ppo.lrr", "lr"]),
        (["space=nope"], ["space", "spec"]),
        (["space.lr.lowest=1"], ["space.lr.lowest", "allowed fields"]),
        (["pairs=[polar_vel:egocentric,cart_vel:ego]"], ["frame", "egocentric"]),
    ],
)
def test_bad_input_is_one_line(args, words, tmp_path, capsys):
    assert main(["sweep", f"dir={tmp_path}", *args]) == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith("error:") and "\n" not in err and "Traceback" not in err
    for w in words:
        assert w in err


def test_a_study_refuses_other_overrides(tmp_path, capsys):
    args = ["sweep", "pairs=polar_vel:egocentric", "trials=1", f"dir={tmp_path}", *TINY]
    assert main(args) == 0
    assert main([*args[:-1], "ppo.minibatch_size=256"]) == 2
    assert "other overrides" in capsys.readouterr().err


# ----------------------------------------------------------------------------- concurrent workers
@pytest.mark.slow
def test_two_concurrent_workers_on_a_journal_file(tmp_path):
    d = tmp_path / "sweep"
    args = sweep_cmd(PAIRS, "trials=3", f"dir={d}", *TINY)
    logs = [(tmp_path / f"w{k}.log").open("w") for k in range(2)]
    procs = [subprocess.Popen(args, cwd=tmp_path, stdout=f, stderr=subprocess.STDOUT) for f in logs]
    codes = [p.wait(timeout=240) for p in procs]
    assert codes == [0, 0], [(tmp_path / f"w{k}.log").read_text() for k in range(2)]
    storage = open_storage("", d)
    over = check_finished_sweep(storage, d, cap=3, n_pairs=2)
    assert all(n <= 1 for n in over.values())  # at most workers - 1 placeholders per study
    workers = {t.user_attrs["worker"] for trials in studies(storage).values() for t in trials
               if t.state == TrialState.COMPLETE}  # fmt: skip
    assert len(workers) == 2  # both worked
    # a rerun trains nothing and exports again
    (d / "top5.csv").unlink()
    assert main(["sweep", PAIRS, "trials=3", f"dir={d}", *TINY]) == 0
    assert check_finished_sweep(storage, d, cap=3, n_pairs=2) == over


@pytest.mark.slow
def test_killed_worker_restarts_without_losing_or_repeating_trials(tmp_path):
    d = tmp_path / "sweep"
    budget = ["ppo.iterations=8", "ppo.epochs=1", "max_steps=20", "ppo.num_envs=1",
              "eval_episodes=1"]  # fmt: skip
    args = sweep_cmd("pairs=polar_vel:egocentric", "trials=4", f"dir={d}", "worker=0", *budget)
    log = (tmp_path / "first.log").open("w")
    proc = subprocess.Popen(args, cwd=tmp_path, stdout=log, stderr=subprocess.STDOUT)
    storage, running = wait_for_trials(
        proc, d, 180, lambda done, running: bool(done and running)
    )  # fmt: skip
    assert running and proc.poll() is None, (tmp_path / "first.log").read_text()
    os.kill(proc.pid, signal.SIGKILL)  # mid-trial
    proc.wait()
    before = {t.number: t for t in sum(studies(storage).values(), [])}
    finished = {n: t for n, t in before.items() if t.state == TrialState.COMPLETE}
    killed = [n for n, t in before.items() if t.state == TrialState.RUNNING]
    assert finished and len(killed) == 1
    stamps = {n: os.stat(Path(t.user_attrs["run_dir"]) / "summary.json").st_mtime_ns
              for n, t in finished.items()}  # fmt: skip

    r = subprocess.run(args, cwd=tmp_path, capture_output=True, text=True, timeout=240)
    assert r.returncode == 0, r.stdout + r.stderr
    assert f"trial {killed[0]} marked failed" in r.stdout
    after = {t.number: t for t in sum(studies(storage).values(), [])}
    assert after[killed[0]].state == TrialState.FAIL
    assert after[killed[0]].user_attrs["fail_kind"] == "died"
    for n, t in finished.items():  # finished trials kept as they were, not rerun
        assert after[n].state == TrialState.COMPLETE and after[n].value == t.value
        assert after[n].params == t.params
        assert os.stat(Path(t.user_attrs["run_dir"]) / "summary.json").st_mtime_ns == stamps[n]
    check_finished_sweep(storage, d, cap=4, n_pairs=1)


# ---------------------------------------------------------------------------------------- postgres
# the postgres_url fixture (a throwaway server) is in conftest.py
@pytest.mark.slow
@pytest.mark.postgres
def test_two_workers_on_a_postgres_server(postgres_url, tmp_path):
    d = tmp_path / "sweep"
    args = sweep_cmd(PAIRS, "trials=3", f"dir={d}", f"storage={postgres_url}", "n_workers=2",
                     "name=pg", *TINY)  # fmt: skip
    r = subprocess.run(args, cwd=tmp_path, capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stdout + r.stderr
    storage = open_storage(postgres_url, d)
    over = check_finished_sweep(storage, d, cap=3, n_pairs=2)
    assert all(n <= 1 for n in over.values())
    assert all(name.startswith("pg/") for name in optuna.get_all_study_names(storage))


def test_sigterm_of_a_sweep_with_two_workers_stops_both_and_marks_their_trials(tmp_path):
    """kill -TERM of the command (a scheduler's stop) reaches its worker processes: no worker is
    left training as an orphan, and their running trials are FAIL (interrupted), so the same
    command continues without them."""
    d = tmp_path / "sweep"
    budget = ["ppo.iterations=400", "ppo.epochs=1", "max_steps=20", "ppo.num_envs=1",
              "eval_episodes=1"]  # fmt: skip
    args = sweep_cmd("pairs=polar_vel:egocentric,cart_vel:egocentric", "trials=2", f"dir={d}",
                     "n_workers=2", *budget)  # fmt: skip
    log = (tmp_path / "log").open("w")
    proc = subprocess.Popen(args, cwd=tmp_path, stdout=log, stderr=subprocess.STDOUT)
    storage, running = wait_for_trials(proc, d, 240, lambda done, running: len(running) == 2)
    assert len(running) == 2 and proc.poll() is None, (tmp_path / "log").read_text()
    pids = [t.user_attrs["process"]["pid"] for t in running]
    os.kill(proc.pid, signal.SIGTERM)
    assert proc.wait(timeout=120) == 128 + signal.SIGTERM
    for pid in pids:  # the workers are gone too
        with pytest.raises(ProcessLookupError):
            os.kill(pid, 0)
    # read as the next command reads it: a fresh storage (the polling one caches byte offsets
    # of the journal's records, which a stopped worker's cut-back append may have moved)
    after = sum(studies(open_storage("", d)).values(), [])  # trial 0 of each of the two studies
    stopped = [t for t in after if t.user_attrs.get("fail_kind") == "interrupted"]
    assert len(stopped) == 2 and all(t.state == TrialState.FAIL for t in stopped)
    assert "stopped by signal" in (tmp_path / "log").read_text()


# a median pruner that never prunes (100 startup trials) makes the trial report every iteration
RESUME_ARGS = ["pairs=polar_vel:egocentric", "trials=1", "worker=0", "ppo.iterations=40",
               "ppo.epochs=1", "max_steps=20", "ppo.num_envs=1", "eval_episodes=1",
               "checkpoint_every=5", "pruner=median", "pruner.n_startup_trials=100"]  # fmt: skip


@pytest.fixture(scope="module")
def unstopped_trial(tmp_path_factory):
    """Trial 0 of a sweep of :data:`RESUME_ARGS` that was never stopped."""
    ref = tmp_path_factory.mktemp("unstopped")
    r = subprocess.run(sweep_cmd(*RESUME_ARGS, f"dir={ref}"), cwd=ref, capture_output=True,
                       text=True, timeout=240)  # fmt: skip
    assert r.returncode == 0, r.stdout + r.stderr
    (trial,) = sum(studies(open_storage("", ref)).values(), [])
    return trial


@pytest.mark.slow
@pytest.mark.parametrize("stop", ["sigterm", "kill"])
def test_a_trial_stopped_mid_way_resumes_from_its_checkpoint_to_the_unstopped_result(
    tmp_path, unstopped_trial, stop
):
    """A trial in flight at a stop (SIGTERM of the sweep, or kill -9 of its worker) is resumed by
    the next command: its parameters are enqueued once, and the trial that takes them trains on
    in its directory from the checkpoint to the value, and the intermediate values, of the same
    trial in a sweep that was never stopped."""
    args, d = RESUME_ARGS, tmp_path / "sweep"
    log = (tmp_path / "first.log").open("w")
    proc = subprocess.Popen(sweep_cmd(*args, f"dir={d}"), cwd=tmp_path, stdout=log,
                            stderr=subprocess.STDOUT)  # fmt: skip
    metrics = d / "polar_vel-egocentric" / "trial_0" / "metrics.csv"

    def far_enough(done, running):  # past the checkpoint of iteration 10
        return running and metrics.exists() and len(metrics.read_text().splitlines()) > 13

    wait_for_trials(proc, d, 180, far_enough)
    assert proc.poll() is None, (tmp_path / "first.log").read_text()
    os.kill(proc.pid, signal.SIGTERM if stop == "sigterm" else signal.SIGKILL)
    proc.wait(timeout=120)
    r = subprocess.run(sweep_cmd(*args, f"dir={d}"), cwd=tmp_path, capture_output=True,
                       text=True, timeout=240)  # fmt: skip
    assert r.returncode == 0, r.stdout + r.stderr
    assert "trial 0 was stopped mid-way: its parameters are enqueued" in r.stdout
    trials = sum(studies(open_storage("", d)).values(), [])
    assert [t.state for t in trials] == [TrialState.FAIL, TrialState.COMPLETE]
    stopped, resumed = trials
    assert stopped.user_attrs["fail_kind"] == ("interrupted" if stop == "sigterm" else "died")
    assert resumed.user_attrs["enqueued"] == "resume 0"
    assert resumed.user_attrs["run_dir"] == stopped.user_attrs["run_dir"] == str(metrics.parent)
    assert resumed.params == stopped.params == unstopped_trial.params
    assert resumed.value == unstopped_trial.value  # bit for bit
    assert resumed.intermediate_values == unstopped_trial.intermediate_values
    assert len(resumed.intermediate_values) == 40
    assert resumed.user_attrs["trial_cpu_s"] > resumed.user_attrs["train_cpu_s"] > 0
    if stop == "kill":
        return
    # resumed once: another command finds the study at its cap and enqueues nothing again
    r = subprocess.run(sweep_cmd(*args, f"dir={d}"), cwd=tmp_path, capture_output=True,
                       text=True, timeout=240)  # fmt: skip
    assert r.returncode == 0 and "enqueued" not in r.stdout
    assert len(sum(studies(open_storage("", d)).values(), [])) == 2
