"""Faults: kill -9 of training and of a preset, then resume (bit-identical); two writers on one
run directory; stale locks; a torn Optuna journal; a diverging update; bad actions."""

from __future__ import annotations

import csv
import json
import math
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
import torch

from crowdexp.cli import main
from crowdexp.errors import RunLocked
from crowdexp.runs.lock import HOST, PID_NS, RunLock, process_start

TINY = ["ppo.epochs=1", "ppo.minibatch_size=512", "max_steps=20", "eval_episodes=1",
        "scenario=circle6", "ppo.num_envs=1", "progress=false", "checkpoint_every=1"]  # fmt: skip
TIMING = ("time", "cpu_time", "charts/samples_per_s", "charts/rollout_s", "charts/update_s")
SRC = str(Path(__file__).resolve().parents[1] / "src")


def _cli(*args: str, cwd: Path) -> subprocess.Popen:
    env = {**os.environ, "PYTHONPATH": SRC + os.pathsep + os.environ.get("PYTHONPATH", "")}
    return subprocess.Popen(
        [sys.executable, "-m", "crowdexp.cli", *args], cwd=cwd, env=env, text=True,
        stdout=subprocess.PIPE, stderr=subprocess.PIPE, start_new_session=True,
    )  # fmt: skip


def _rows(run: Path) -> list[dict]:
    with (run / "metrics.csv").open() as f:
        return [{k: v for k, v in r.items() if k not in TIMING} for r in csv.DictReader(f)]


def _wait(predicate, proc: subprocess.Popen, timeout: float = 120.0) -> None:
    t0 = time.time()
    while not predicate():
        assert proc.poll() is None, proc.communicate()
        assert time.time() - t0 < timeout, "timed out"
        time.sleep(0.05)


def _kill(proc: subprocess.Popen) -> None:
    os.killpg(proc.pid, signal.SIGKILL)  # kill -9 of the process and any workers it started
    proc.wait()


def _group(pgid: int) -> str:
    """The processes left in process group ``pgid``, as ``ps`` lists them."""
    return subprocess.run(["ps", "-o", "pid=,args=", "-g", str(pgid)], capture_output=True,
                          text=True).stdout.strip()  # fmt: skip


def _same_weights(a: Path, b: Path) -> bool:
    wa = torch.load(a / "checkpoint.pt", weights_only=True)["model"]
    wb = torch.load(b / "checkpoint.pt", weights_only=True)["model"]
    return wa.keys() == wb.keys() and all(torch.equal(wa[k], wb[k]) for k in wa)


# ------------------------------------------------------------------- kill -9 and two writers
def test_kill_9_of_training_then_resume_is_bit_identical_and_the_lock_guards(tmp_path, capsys):
    iters = ["ppo.iterations=40"]
    ref, run = tmp_path / "ref", tmp_path / "run"
    assert main(["train", *TINY, *iters, f"run_dir={ref}"]) == 0
    proc = _cli("train", *TINY, *iters, f"run_dir={run}", cwd=tmp_path)
    _wait(lambda: (run / "checkpoint.pt").exists() and len(_rows(run)) >= 3, proc)
    # frozen mid-run, so that it cannot finish its 40 tiny iterations while the second writer
    # composes its config (on a loaded machine that took longer than the rest of the run)
    os.killpg(proc.pid, signal.SIGSTOP)
    assert proc.poll() is None
    # a second writer while the first is alive: one line naming the holder's pid, exit 2
    capsys.readouterr()
    assert main(["train", *TINY, *iters, f"run_dir={run}", "resume=true"]) == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith("error:") and "\n" not in err and f"pid {proc.pid}" in err
    with pytest.raises(RunLocked):
        RunLock(run).acquire()
    _kill(proc)
    assert (run / ".lock").exists() and not (run / "summary.json").exists()
    # the killed writer's lock is stale: taken over; the run resumes to the same result
    assert main(["train", *TINY, *iters, f"run_dir={run}", "resume=true"]) == 0
    assert "stale lock" in capsys.readouterr().err
    assert not (run / ".lock").exists()
    assert _rows(run) == _rows(ref)  # no iteration lost or repeated, one header
    assert _same_weights(run, ref)


def test_sigterm_stops_training_after_its_iteration_checkpointed_and_resume_is_bit_identical(
    tmp_path,
):
    # checkpoint_every=50: a kill -9 would lose every iteration; SIGTERM loses none
    args = [*TINY, "checkpoint_every=50", "ppo.iterations=60"]
    ref, run = tmp_path / "ref", tmp_path / "run"
    assert main(["train", *args, f"run_dir={ref}"]) == 0
    proc = _cli("train", *args, f"run_dir={run}", cwd=tmp_path)
    _wait(lambda: (run / "metrics.csv").exists() and len(_rows(run)) >= 3, proc)
    proc.send_signal(signal.SIGTERM)
    out, err = proc.communicate(timeout=120)
    assert proc.returncode == 128 + signal.SIGTERM, err
    done = torch.load(run / "checkpoint.pt", weights_only=True)["iteration"]
    assert 3 <= done < 60 and len(_rows(run)) == done  # every logged iteration is checkpointed
    assert f"stopped by signal 15 after iteration {done}/60" in out
    assert "the same command with resume=true resumes it" in out
    assert not (run / "summary.json").exists() and not (run / ".lock").exists()
    assert main(["train", *args, f"run_dir={run}", "resume=true"]) == 0
    assert _rows(run) == _rows(ref)
    assert _same_weights(run, ref)


def test_a_second_sigterm_stops_at_once_and_a_foreign_handler_is_left_alone(monkeypatch):
    from crowdexp.runs.train import StopAtIteration

    killed = []
    monkeypatch.setattr(os, "kill", lambda pid, signum: killed.append((pid, signum)))
    before = signal.getsignal(signal.SIGTERM)
    assert before is signal.SIG_DFL
    with StopAtIteration() as stop:
        handler = signal.getsignal(signal.SIGTERM)
        assert handler is StopAtIteration.asked
        handler(signal.SIGTERM, None)  # the first: asked to stop after the iteration
        assert stop.signum == signal.SIGTERM and killed == []
        handler(signal.SIGTERM, None)  # the second: the default action, now
        assert killed == [(os.getpid(), signal.SIGTERM)]
        assert signal.getsignal(signal.SIGTERM) is signal.SIG_DFL
    assert signal.getsignal(signal.SIGTERM) is before

    def own(signum, frame):  # e.g. a sweep worker's, which stops its trial itself
        pass

    signal.signal(signal.SIGTERM, own)
    try:
        with StopAtIteration() as stop:
            assert signal.getsignal(signal.SIGTERM) is own
        assert signal.getsignal(signal.SIGTERM) is own and stop.signum == 0
    finally:
        signal.signal(signal.SIGTERM, before)


@pytest.mark.slow
def test_kill_9_of_a_preset_then_rerun_finishes_bit_identical(tmp_path):
    args = ["run", "experiment=exponent", "grids=circle30", "reward.c_e=1.0,2.0", "seeds=1",
            "n_jobs=1", *[a for a in TINY if a != "progress=false"],
            "ppo.iterations=30"]  # fmt: skip
    assert main([*args, f"out_root={tmp_path / 'ref'}"]) == 0
    out = tmp_path / "killed"
    proc = _cli(*args, f"out_root={out}", cwd=tmp_path)
    _wait(lambda: len(list(out.rglob("summary.json"))) == 1 and any(
        len(_rows(m.parent)) >= 3 for m in out.rglob("metrics.csv")
        if not (m.parent / "summary.json").exists()), proc)  # fmt: skip
    _kill(proc)
    assert main([*args, f"out_root={out}"]) == 0
    runs = sorted(p.parent.relative_to(out) for p in out.rglob("summary.json"))
    assert len(runs) == 2
    for r in runs:
        assert _rows(out / r) == _rows(tmp_path / "ref" / r)
        assert _same_weights(out / r, tmp_path / "ref" / r)


# checkpoint_every=50: a run killed at an iteration < 50 would lose all of it
STUDY = ["run", "experiment=exponent", "grids=circle30", "reward.c_e=1.0,2.0,3.0", "seeds=1",
         *[a for a in TINY if a not in ("progress=false", "checkpoint_every=1")],
         "checkpoint_every=50", "ppo.iterations=60"]  # fmt: skip


@pytest.fixture(scope="module")
def uninterrupted_study(tmp_path_factory) -> Path:
    ref = tmp_path_factory.mktemp("uninterrupted")
    assert main([*STUDY, "n_jobs=1", f"out_root={ref}"]) == 0
    return ref


@pytest.mark.slow
@pytest.mark.parametrize("n_jobs,target", [(2, "study"), (2, "worker"), (2, "group"), (1, "study")])
def test_sigterm_of_a_study_stops_its_runs_checkpointed_and_rerun_is_bit_identical(
    tmp_path, uninterrupted_study, n_jobs, target
):
    # a SIGTERM to the study, to one of its loky workers or to all of them stops each run in
    # flight after its iteration, checkpointed, starts no other and leaves no worker training as
    # an orphan; the same command then finishes the study bit for bit as an uninterrupted one
    args, ref = STUDY, uninterrupted_study
    out = tmp_path / "stopped"
    proc = _cli(*args, f"n_jobs={n_jobs}", f"out_root={out}", cwd=tmp_path)

    def running():
        rows = [len(_rows(m.parent)) for m in out.rglob("metrics.csv")]
        return len(rows) == n_jobs and min(rows) >= 3

    _wait(running, proc)
    if target == "study":
        proc.send_signal(signal.SIGTERM)
    elif target == "group":  # a scheduler's signal to every process: each run still checkpoints
        os.killpg(proc.pid, signal.SIGTERM)
    else:  # one loky worker: the study stops all the same
        worker = subprocess.run(["pgrep", "-f", "-g", str(proc.pid), "LokyProcess"],
                                capture_output=True, text=True).stdout.split()  # fmt: skip
        os.kill(int(worker[0]), signal.SIGTERM)
    text, err = proc.communicate(timeout=120)
    assert proc.returncode == 128 + signal.SIGTERM, err
    assert f"stopped by signal 15: {n_jobs} runs in flight checkpointed" in text, text
    t0 = time.time()  # loky's resource tracker ends when it sees the study gone
    while (left := _group(proc.pid)) and time.time() - t0 < 15:
        time.sleep(0.2)
    assert not left, f"processes of the study outlived it: {left}"
    stopped = [m.parent for m in out.rglob("metrics.csv")]
    assert len(stopped) == n_jobs and not list(out.rglob("summary.json"))  # none other started
    for run in stopped:
        done = torch.load(run / "checkpoint.pt", weights_only=True)["iteration"]
        assert 3 <= done < 60 and len(_rows(run)) == done and not (run / ".lock").exists()
    assert main([*args, f"n_jobs={n_jobs}", f"out_root={out}"]) == 0
    runs = sorted(p.parent.relative_to(out) for p in out.rglob("summary.json"))
    assert len(runs) == 3
    for r in runs:
        assert _rows(out / r) == _rows(ref / r)
        assert _same_weights(out / r, ref / r)


MULTIRUN = ["train", "-m", "seed=0,1,2", *[a for a in TINY if a != "checkpoint_every=1"],
            "checkpoint_every=50", "ppo.iterations=60"]  # fmt: skip


@pytest.mark.slow
@pytest.mark.parametrize("n_jobs", [2, 1])
def test_sigterm_of_a_multirun_stops_its_jobs_checkpointed_and_rerun_is_bit_identical(
    tmp_path, n_jobs
):
    # Hydra's joblib launcher, in its worker processes or in this one: a SIGTERM to the command
    # stops each job in flight after its iteration, checkpointed, starts no other, exits 143 and
    # leaves no worker behind; the same command then finishes every job bit for bit
    ref, out = tmp_path / "ref", tmp_path / "stopped"
    assert main([*MULTIRUN, "n_jobs=1", f"out_root={ref}"]) == 0
    proc = _cli(*MULTIRUN, f"n_jobs={n_jobs}", f"out_root={out}", cwd=tmp_path)

    def running():
        rows = [len(_rows(m.parent)) for m in out.rglob("metrics.csv")]
        return len(rows) == n_jobs and min(rows) >= 3

    _wait(running, proc)
    proc.send_signal(signal.SIGTERM)
    text, err = proc.communicate(timeout=120)
    assert proc.returncode == 128 + signal.SIGTERM, err
    assert "stopped by signal 15: the runs in flight were checkpointed" in text, text
    assert "not started (stopped by signal 15)" in text
    t0 = time.time()
    while (left := _group(proc.pid)) and time.time() - t0 < 15:
        time.sleep(0.2)
    assert not left, f"processes of the multirun outlived it: {left}"
    stopped = [m.parent for m in out.rglob("metrics.csv")]
    assert len(stopped) == n_jobs and not list(out.rglob("summary.json"))
    for run in stopped:
        done = torch.load(run / "checkpoint.pt", weights_only=True)["iteration"]
        assert 3 <= done < 60 and len(_rows(run)) == done and not (run / ".lock").exists()
    assert "the same command with resume=true resumes them" in text
    assert main([*MULTIRUN, f"n_jobs={n_jobs}", f"out_root={out}", "resume=true"]) == 0
    runs = sorted(p.parent.relative_to(out) for p in out.rglob("summary.json"))
    assert len(runs) == 3 and runs == sorted(p.parent.relative_to(ref)
                                             for p in ref.rglob("summary.json"))  # fmt: skip
    for r in runs:
        assert _rows(out / r) == _rows(ref / r)
        assert _same_weights(out / r, ref / r)


def test_stale_and_foreign_locks(tmp_path, capsys):
    dead = subprocess.Popen(["true"])
    dead.wait()
    holder = {"host": HOST, "pidns": PID_NS, "pid": dead.pid, "start": "1", "since": 0}
    (tmp_path / ".lock").write_text(json.dumps(holder))
    with RunLock(tmp_path):  # the pid is gone: stale, taken over
        assert json.loads((tmp_path / ".lock").read_text())["pid"] == os.getpid()
        with RunLock(tmp_path):  # nested use in one process keeps it
            pass
        assert (tmp_path / ".lock").exists()
    assert not (tmp_path / ".lock").exists() and "stale lock" in capsys.readouterr().err
    # pid 1 is alive, a reused pid (other start time) is not
    live = {"host": HOST, "pidns": PID_NS, "pid": 1, "start": process_start(1), "since": 0}
    (tmp_path / ".lock").write_text(json.dumps(live))
    with pytest.raises(RunLocked, match="pid 1 "):
        RunLock(tmp_path).acquire()
    (tmp_path / ".lock").write_text(json.dumps({**live, "start": "-5"}))
    RunLock(tmp_path).acquire().release()
    (tmp_path / ".lock").write_text(json.dumps({**live, "host": "elsewhere"}))
    with pytest.raises(RunLocked, match="elsewhere"):  # never taken over from another host
        RunLock(tmp_path).acquire()


# ---------------------------------------------------------------------------- torn journal
def _journal_with_trials(sweep_dir: Path, n: int) -> Path:
    import optuna
    from optuna.distributions import FloatDistribution

    from crowdexp.experiments.sweep import open_storage, study_name

    storage = open_storage("", sweep_dir)
    study = optuna.create_study(
        study_name=study_name("default", ("polar_vel", "egocentric")), storage=storage,
        direction="maximize",
    )  # fmt: skip
    lr = {"lr": FloatDistribution(1e-5, 1e-2, log=True)}
    for k in range(n):
        study.add_trial(optuna.trial.create_trial(
            params={"lr": 1e-4 * (k + 1)}, distributions=lr,
            value=float(k), user_attrs={"hparams": [f"ppo.lr={1e-4 * (k + 1)!r}"]},
        ))  # fmt: skip
    return sweep_dir / "journal.log"


def test_a_torn_journal_record_is_set_aside_and_the_sweep_goes_on(tmp_path, capsys):
    sweep_dir = tmp_path / "sweep"
    journal = _journal_with_trials(sweep_dir, 3)
    complete = journal.read_bytes()
    last = complete.splitlines()[-1]
    with journal.open("ab") as f:  # a worker killed mid-write
        f.write(last[: len(last) // 2])
    pairs = ["pairs=polar_vel:egocentric", f"dir={sweep_dir}"]
    assert main(["sweep", *pairs, "export_only=true"]) == 0
    err = capsys.readouterr().err
    assert "set aside" in err and ".torn-" in err
    side = list(sweep_dir.glob("journal.log.torn-*"))
    assert len(side) == 1 and side[0].read_bytes().strip() == last[: len(last) // 2]
    assert journal.read_bytes() == complete
    with (sweep_dir / "top5.csv").open() as f:
        assert [int(r["trial"]) for r in csv.DictReader(f)] == [2, 1, 0]
    # a further trial trains and completes next to the three
    tiny = [a for a in TINY if a != "scenario=circle6" and a != "progress=false"]
    assert main(["sweep", *pairs, "trials=4", "ppo.iterations=2", *tiny]) == 0
    with (sweep_dir / "top5.csv").open() as f:
        assert sorted(int(r["trial"]) for r in csv.DictReader(f)) == [0, 1, 2, 3]


def test_a_record_glued_onto_a_torn_one_is_kept(tmp_path, capsys):
    """A writer that appended onto a dead sibling's half record: its record is salvaged."""
    from crowdexp.experiments.sweep.journal import RepairingJournalFileBackend

    path = tmp_path / "journal.log"
    backend = RepairingJournalFileBackend(str(path))
    backend.append_logs([{"op_code": 0, "n": 1}])
    with path.open("ab") as f:
        f.write(b'{"op_code": 5, "tor')  # killed mid-write
    backend.append_logs([{"op_code": 0, "n": 2}])  # a live worker: repairs, then appends
    assert [r["n"] for r in backend.read_logs(0)] == [1, 2]
    with path.open("ab") as f:  # a writer without the repair glued its record on a torn one
        f.write(b'{"op_code": 5, "tor{"op_code":0,"n":3}\n')
    again = RepairingJournalFileBackend(str(path))
    assert [r["n"] for r in again.read_logs(0)] == [1, 2, 3]
    assert capsys.readouterr().err.count("set aside") == 2


# ---------------------------------------------------------------- divergence, bad actions
def test_training_stops_at_the_first_non_finite_update(tmp_path, monkeypatch, capsys):
    import crowdexp.runs.train as train_module

    real = train_module.ppo_update
    calls = []

    def poisoned(model, *args, **kwargs):
        stats = real(model, *args, **kwargs)
        calls.append(1)
        if len(calls) == 3:  # the third update blows up
            with torch.no_grad():
                next(model.parameters()).fill_(math.nan)
        return stats

    monkeypatch.setattr(train_module, "ppo_update", poisoned)
    run = tmp_path / "run"
    args = ["train", *TINY, "ppo.iterations=6", "checkpoint_every=2", f"run_dir={run}"]
    assert main(args) == 1
    err = capsys.readouterr().err.strip()
    assert err.startswith("error:") and "\n" not in err
    assert "non-finite parameters at iteration 3" in err and "keeps iteration 2" in err
    ckpt = torch.load(run / "checkpoint.pt", weights_only=True)
    assert ckpt["iteration"] == 2
    assert all(torch.isfinite(v).all() for v in ckpt["model"].values())
    assert len(_rows(run)) == 2 and not (run / "summary.json").exists()
    assert not (run / ".lock").exists()


def test_step_rejects_bad_actions():
    from crowdexp.sim.env import CrowdEnv
    from crowdexp.sim.scenarios import make_scenario

    env = CrowdEnv(make_scenario("circle6"), num_envs=2)
    with pytest.raises(ValueError, match="before reset"):
        env.step(torch.zeros(2, 6, 2))
    env.reset(0)
    for bad in (torch.zeros(2, 6), torch.zeros(1, 6, 2), torch.zeros(2, 6, 3), [[0.0, 0.0]]):
        with pytest.raises(ValueError, match="shape"):
            env.step(bad)
    with pytest.raises(ValueError, match="dtype"):
        env.step(torch.zeros(2, 6, 2, dtype=torch.long))
    for value in (math.nan, math.inf, -math.inf):
        action = torch.zeros(2, 6, 2)
        action[1, 4, 0] = value
        with pytest.raises(ValueError, match="env 1, agent 4"):
            env.step(action)
    big = torch.full((2, 6, 2), 3e38)  # finite values whose sum overflows: still accepted
    env.step(big)
    assert torch.isfinite(env.state.pos).all()
    env.check_actions = False  # the switch for speed: the caller's responsibility
    env.step(torch.full((2, 6, 2), math.nan))


def test_a_worker_asked_to_stop_starts_no_run_and_no_evaluation(tmp_path, monkeypatch):
    # a loky worker that got SIGTERM between tasks returns at once: the study drains its queue
    # without training or evaluating anything more (the study then exits 143)
    from crowdexp.experiments.study import RunSpec, evaluate_one, train_one
    from crowdexp.runs.train import StopAtIteration

    monkeypatch.setattr(StopAtIteration, "requested", signal.SIGTERM)
    spec = RunSpec(name="a/seed0", run_dir=str(tmp_path / "a"), settings=(), cell=(), cfg=None)
    assert train_one(spec) == {"name": "a/seed0", "status": "stopped", "error": "not started"}
    out = tmp_path / "e.json"
    assert evaluate_one(str(tmp_path / "a"), 1, str(out), "a")["status"] == "stopped"
    assert not (tmp_path / "a").exists() and not out.exists()


def test_a_study_tells_each_worker_once_and_kills_them_at_its_own_second_sigterm(monkeypatch):
    import multiprocessing

    from crowdexp.runs.train import StopAtIteration, StopEveryRun

    class Worker:
        def __init__(self, pid):
            self.pid = pid

        def join(self, timeout=None):
            pass

    sent = []
    monkeypatch.setattr(os, "kill", lambda pid, signum: sent.append((pid, signum)))
    monkeypatch.setattr(multiprocessing, "active_children", lambda: [Worker(11), Worker(12)])
    before = signal.getsignal(signal.SIGTERM)
    with StopEveryRun() as stop:
        handler = signal.getsignal(signal.SIGTERM)
        stop.stop(signal.SIGTERM)  # a worker's run came back stopped: tell the others
        assert sent == [(11, signal.SIGTERM), (12, signal.SIGTERM)] and stop.signum == 15
        assert StopAtIteration.requested == 15  # and a run of this process
        handler(signal.SIGTERM, None)  # the study's first SIGTERM: everyone is told already
        assert len(sent) == 2
        handler(signal.SIGTERM, None)  # its second: the workers are killed, then the study
        assert sent[2:] == [(11, signal.SIGKILL), (12, signal.SIGKILL), (os.getpid(), 15)]
        signal.signal(signal.SIGTERM, handler)
    assert signal.getsignal(signal.SIGTERM) is before and StopAtIteration.requested == 0
