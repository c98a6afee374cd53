"""A sweep worker: trains trials of its studies until each is at its cap.

Every trial trains one run on circle12_r4 with agent perception and the default reward
(:data:`BASE_OVERRIDES`), the study's (dynamics, frame) pair, the user's run overrides and the
trial's hyperparameters (:mod:`crowdexp.experiments.sweep.space`). The command line
(:mod:`crowdexp.commands.sweep`) composes each pair's config but the hyperparameters once (the
worker's ``bases``); a trial's config is ``with_values(base, hyperparameters)``
(:func:`crowdexp.config.with_values`): a worker composes nothing.

Objective: the mean training episode reward over the last 5% of iterations of ``metrics.csv``
(at least one iteration; :func:`objective_from_metrics`), the ``tail.reward`` of a run's final
values (:mod:`crowdexp.analysis.runs.final_values`, one definition): the reward "at the end of
training", free of an extra evaluation and smoothed over ~50 iterations of a 1000-iteration run.
With a pruner (:mod:`crowdexp.experiments.sweep.pruning`) a trial reports the running value of
the same mean after every iteration and may end early as PRUNED: its run directory then holds
``pruned.json`` (where and why it stopped; no ``summary.json``, no final evaluation).

Cap: before ``study.ask`` a worker counts the trials that take a slot (COMPLETE, PRUNED, RUNNING,
WAITING, and FAIL by an error of the trial itself;
:func:`~crowdexp.experiments.sweep.storage.takes_slot`); after ``ask`` it counts the slots taken by
lower-numbered trials and, when they already reach the cap, closes its new trial at once as FAIL
``fail_kind=over_cap`` (no parameters, no training). So exactly ``trials`` trials train per study;
racing workers leave at most ``workers - 1`` empty over-cap placeholders per study, and trial
numbers decide which racer wins (measured: 8 workers racing for 2-trial studies left 0 or 1
placeholder per study, 2 workers none). Dead workers' trials are found and freed by
:mod:`crowdexp.experiments.sweep.storage`.

A trial's run directory is ``<dir>/<dynamics>-<frame>/trial_<number>`` (``config.yaml`` saved by
``train``; ``overrides.yaml``, the overrides that compose to the same config on the command line;
metrics, summary); its hyperparameters (as values and as overrides), overrides, result and
worker are Optuna user attributes.

A trial stopped mid-way (SIGTERM, kill -9) is resumed from its checkpoint by a trial with its
parameters (:func:`enqueue_resumes`), which trains on in the stopped trial's directory.
"""

from __future__ import annotations

import csv
import dataclasses
import hashlib
import math
import os
import random
import signal
import statistics
import threading
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from crowdexp.analysis.runs.final_values import tail_rows
from crowdexp.config import RunConfig, with_values
from crowdexp.errors import ConfigError, WriteFailed, first_lines
from crowdexp.experiments.sweep import pruning
from crowdexp.experiments.sweep.campaign import eval_attrs
from crowdexp.experiments.sweep.space import Space
from crowdexp.experiments.sweep.storage import (
    HOST,
    PID_NS,
    Heartbeat,
    fail_dead_trials,
    open_storage,
    study_name,
    takes_slot,
)
from crowdexp.fileio import translate, write_text, write_yaml
from crowdexp.runs.lock import RunLock, process_start

BASE_OVERRIDES = ["scenario=circle12_r4", "perception=agents", "reward=default"]


def objective_from_metrics(path: Path, n: int | None = None) -> dict[str, Any]:
    """Mean (and standard error) of reward, energy, success over the last iterations: the last
    ``n`` rows, by default the tail of the final values
    (:func:`~crowdexp.analysis.runs.final_values.tail_rows`: ``ceil(5 % x rows)``, >= 1)."""
    with path.open() as f:
        rows = list(csv.DictReader(f))
    if not rows:
        raise RuntimeError(f"{path} has no iterations")
    n = n or tail_rows(len(rows))
    out: dict[str, Any] = {"window": n}
    for key in ("reward", "energy", "success_rate"):
        values = [float(r[key]) for r in rows[-n:] if r.get(key) not in (None, "", "nan")]
        out[key] = statistics.fmean(values) if values else math.nan
        se = statistics.stdev(values) / math.sqrt(len(values)) if len(values) > 1 else None
        out[f"{key}_se"] = se
    return out


def trial_overrides(pair: tuple[str, str], overrides: list[str], hparams: list[str]) -> list[str]:
    """The overrides of one trial: base, pair, the run overrides, then its hyperparameters (what
    the command line composes a pair's config from, and each trial's readable record)."""
    return [*BASE_OVERRIDES, f"dynamics={pair[0]}", f"frame={pair[1]}", "progress=false",
            *overrides, *hparams]  # fmt: skip


@dataclass(frozen=True)
class SweepSettings:
    """What a worker needs of a sweep's options (``crowdexp sweep``'s, resolved), one value
    because it travels whole: from the command line to every :class:`Worker`, pickled into
    worker processes."""

    name: str  # sweep name: its studies are <name>/<dynamics>-<frame>
    dir: Path  # absolute sweep directory: trial run directories, journal.log by default
    storage: str  # Optuna storage URL or journal file path; empty: <dir>/journal.log
    pairs: list[tuple[str, str]]  # the (dynamics, frame) pairs, one study each, in order
    trials: int  # trial cap per study
    sampler_seed: int  # TPE seed, mixed with the worker label and the study's trial count
    worker: int  # index of the first worker here (seed, first pair); -1: host and pid
    heartbeat: float  # seconds between heartbeats of a running trial
    stale_after: float  # a RUNNING trial without a heartbeat this long has died [s]
    pruner: str  # none | median | hyperband (crowdexp.experiments.sweep.pruning)
    pruner_params: dict[str, int]  # the pruner's options given, Optuna's names
    enqueue: str = "none"  # none | reference: the reference hyperparameters first (campaign)
    results: Path | None = None  # committed tables rewritten after every trial (campaign)
    overrides: tuple[str, ...] = ()  # the run overrides as typed, in each trial's overrides.yaml
    recorded: tuple[str, ...] = ()  # those that every worker of a study must share (all but
    # how a trial runs, crowdexp.runs.identity.RUNTIME_KEYS): the study's record


@dataclass
class Worker:
    """One sweep worker: runs trials of its pairs until every study is at its cap."""

    sweep: SweepSettings
    space: Space
    bases: dict[tuple[str, str], RunConfig]  # each pair's config but the hyperparameters
    index: int = 0  # local worker index (first pair to work on)

    def label(self) -> str:
        return f"{HOST}:{os.getpid()}" if self.sweep.worker < 0 else str(self.sweep.worker)

    def trial_overrides(self, pair: tuple[str, str], hparams: list[str]) -> list[str]:
        return trial_overrides(pair, list(self.sweep.overrides), hparams)

    def open_study(self, storage, pair: tuple[str, str]):
        import optuna

        name = study_name(self.sweep.name, pair)
        probe = optuna.create_study(
            study_name=name, storage=storage, direction="maximize", load_if_exists=True
        )
        n = len(probe.get_trials(deepcopy=False))
        key = f"{self.sweep.sampler_seed}:{self.label()}:{n}:{pair}"
        seed = int.from_bytes(hashlib.sha256(key.encode()).digest()[:4], "little")
        pruner = pruning.make_pruner(self.sweep.pruner, self.sweep.pruner_params, self.iterations())
        study = optuna.load_study(study_name=name, storage=storage, pruner=pruner,
                                  sampler=optuna.samplers.TPESampler(seed=seed))  # fmt: skip
        self._check_consistent(study)
        return study

    def iterations(self) -> int:
        """``ppo.iterations`` of the trials (the run overrides and pinned keys composed)."""
        return self.bases[self.sweep.pairs[0]].ppo.iterations

    def pruner_record(self) -> dict[str, Any] | None:
        """The pruner and all its parameters, as the study records it (None: no pruner)."""
        if self.sweep.pruner == "none":
            return None
        params = pruning.resolved(self.sweep.pruner, self.sweep.pruner_params, self.iterations())
        return {"kind": self.sweep.pruner, **params}

    def record(self) -> dict[str, Any]:
        """What every worker of a study must share (the study's ``sweep`` attribute): the run
        overrides but how a trial runs (:data:`crowdexp.runs.identity.RUNTIME_KEYS`), the space, the
        pruner (absent without one: studies of before pruning)."""
        record = {"overrides": list(self.sweep.recorded), "space": self.space.describe()}
        if self.pruner_record() is not None:
            record["pruner"] = self.pruner_record()
        return record

    def reference_point(self, pair: tuple[str, str]) -> dict[str, Any]:
        """The point of the space that the composed config of ``pair`` holds without any trial's
        hyperparameters: the reference hyperparameters (``enqueue=reference``)."""
        cfg = self.bases[pair]
        values = {}
        for name in self.space.searched:
            key = self.space.params[name].key
            node = cfg
            for part in key.split("."):
                node = getattr(node, part)
            values[key] = node
        return self.space.point(values)

    def _check_consistent(self, study) -> None:
        record = self.record()
        attrs = study.user_attrs
        if "sweep" not in attrs:
            study.set_user_attr("sweep", record)
        elif attrs["sweep"] != record:
            was = attrs["sweep"]
            if was["overrides"] != record["overrides"]:
                raise ConfigError(
                    f"study {study.study_name} was started with other overrides "
                    f"({was['overrides']}; now {record['overrides']}); rerun with the same ones "
                    "or use another name="
                )
            if was.get("pruner") != record.get("pruner"):
                raise ConfigError(
                    f"study {study.study_name} was started with pruner "
                    f"{_pruner_text(was.get('pruner'))} (now {_pruner_text(record.get('pruner'))});"
                    " rerun with the same pruner= and pruner.* options, or use another name="
                )
            differ = sorted(
                n
                for part in ("searched", "fixed")
                for n in {*was["space"][part], *record["space"][part]}
                if was["space"][part].get(n) != record["space"][part].get(n)
            )
            raise ConfigError(
                f"study {study.study_name} was started with another search space (it differs "
                f"in {', '.join(differ) or 'pinned keys'}; space={self.space.source}); rerun with "
                "the same space= file and space.* options, or use another name="
            )

    def fill(self, study, pair: tuple[str, str]) -> int:
        """Run trials of ``study`` until its cap; return how many this worker trained."""
        from optuna.exceptions import UpdateFinishedTrialError
        from optuna.trial import TrialState

        ran = 0
        while True:
            _stop_if_signalled()
            fail_dead_trials(study, self.sweep.stale_after)
            trials = study.get_trials(deepcopy=False)
            # an enqueued (WAITING) trial is the next one asked for: it takes no slot before
            if sum(takes_slot(t) and t.state != TrialState.WAITING for t in trials) >= (
                self.sweep.trials
            ):
                return ran
            announce_resumes(study, self.sweep.trials)
            trial = study.ask()
            process = {"host": HOST, "pidns": PID_NS, "pid": os.getpid(),
                       "start": process_start(os.getpid())}  # fmt: skip
            try:
                trial.set_user_attr("process", process)
                trial.set_user_attr("worker", self.label())
                ahead = [t for t in study.get_trials(deepcopy=False) if t.number < trial.number]
                if sum(takes_slot(t) for t in ahead) >= self.sweep.trials:
                    trial.set_user_attr("fail_kind", "over_cap")
                    study.tell(trial, state=TrialState.FAIL)
                    time.sleep(random.random() * 0.2)
                    continue
            except UpdateFinishedTrialError:
                continue  # closed by another worker meanwhile (it looked dead): next one
            with Heartbeat(study._storage, trial._trial_id, self.sweep.heartbeat):
                self.run_trial(study, trial, pair)
            ran += 1
            self.save_results(study._storage)

    def save_results(self, storage) -> None:
        """With ``results=``: the committed tables rewritten from the storage (campaign)."""
        if self.sweep.results is not None:
            from crowdexp.experiments.sweep import campaign

            campaign.save(storage, self.sweep.name, self.sweep.pairs, self.sweep.results,
                          self.sweep.dir)  # fmt: skip

    def run_trial(self, study, trial, pair: tuple[str, str]) -> None:
        """One trial in its run directory, holding the directory's lock (RunLock)."""
        t0, c0 = time.time(), time.process_time()
        reporter = None
        pair_dir = self.sweep.dir / f"{pair[0]}-{pair[1]}"
        run_dir = resume_dir(trial) or pair_dir / f"trial_{trial.number}"
        lock = RunLock(run_dir, "training a sweep trial in")
        try:
            self._run_trial(study, trial, pair, run_dir, lock, reporter, t0, c0)
        finally:
            lock.release()

    def _run_trial(self, study, trial, pair, run_dir: Path, lock, reporter, t0, c0) -> None:
        import optuna
        from optuna.exceptions import UpdateFinishedTrialError
        from optuna.trial import TrialState

        from crowdexp.runs.train import train

        try:
            params = self.space.suggest(trial)
            values, hparams = self.space.hparams(params), self.space.hparams_text(params)
            overrides = self.trial_overrides(pair, hparams)
            trial.set_user_attr("hparams", hparams)
            trial.set_user_attr("values", values)
            trial.set_user_attr("overrides", overrides)
            trial.set_user_attr("run_dir", str(run_dir))
            cfg = with_values(self.bases[pair], values)
            # a trial starts fresh in its own directory (overwrite: a directory left by a trial
            # of the same number, e.g. a sweep of this directory with another storage); one that
            # resumes a stopped trial continues in that trial's directory from its checkpoint
            resumed = resume_dir(trial) is not None
            cfg = dataclasses.replace(
                cfg, run_dir=str(run_dir), resume=resumed, overwrite=not resumed, seeds=1
            )
            with translate(run_dir, "creating"):
                run_dir.mkdir(parents=True, exist_ok=True)
            lock.acquire()  # the trial's files, pruned.json included, are written under it
            write_yaml(run_dir / "overrides.yaml", {"overrides": overrides})
            done_before, cpu_before = checkpointed(run_dir) if resumed else (0, 0.0)
            c0 -= cpu_before  # a resumed trial's CPU time includes its checkpointed training
            if self.sweep.pruner != "none":
                rows = tail_rows(cfg.ppo.iterations)
                reporter = pruning.Reporter(trial, rows, cfg.ppo.iterations)
                reporter.replay(run_dir / "metrics.csv", done_before)
            summary = train(cfg, on_iteration=_stoppable(reporter))
            result = objective_from_metrics(run_dir / "metrics.csv")
            result["eval_reward"] = summary.get("sampled", {}).get("reward")
            result["eval_energy"] = summary.get("sampled", {}).get("energy")
            result.update(eval_attrs(summary))
            result["train_time_s"] = summary.get("train_time_s")
            result["train_cpu_s"] = summary.get("train_cpu_s")
            result["trial_cpu_s"] = time.process_time() - c0  # training and evaluation
            result["iterations"] = cfg.ppo.iterations
            if not math.isfinite(result["reward"]):
                raise RuntimeError(f"non-finite reward {result['reward']}")
            for k, v in result.items():
                trial.set_user_attr(k, v if v is None or math.isfinite(v) else None)
        except optuna.TrialPruned:
            rows = tail_rows(cfg.ppo.iterations)
            result = objective_from_metrics(run_dir / "metrics.csv", n=rows)
            result.update(_times(run_dir / "metrics.csv"), trial_cpu_s=time.process_time() - c0)
            result["iterations"] = reporter.last[0]
            self._pruned(study, trial, run_dir, reporter, result, t0)
            return
        except (KeyboardInterrupt, SystemExit):
            self._fail(study, trial, "interrupted", "the worker was stopped")
            raise
        except Exception as e:  # noqa: BLE001 - a bad trial is a FAIL, the sweep goes on
            if _STOPPING.is_set():  # the signal's SystemExit, replaced on its way out
                self._fail(study, trial, "interrupted", "the worker was stopped")
                raise SystemExit(128 + signal.SIGTERM) from e
            self._fail(study, trial, "error", f"{type(e).__name__}: {first_lines(e, 1)}")
            return
        try:
            study.tell(trial, result["reward"])
        except UpdateFinishedTrialError:
            print(f"[{study.study_name}] trial {trial.number} was marked failed meanwhile "
                  "(heartbeat too old?); its result is lost", flush=True)  # fmt: skip
            return
        done = len(study.get_trials(deepcopy=False, states=(TrialState.COMPLETE,)))
        print(
            f"[{study.study_name}] trial {trial.number}: reward {result['reward']:.3f} "
            f"energy {result['energy']:.2f} ({time.time() - t0:.0f} s; "
            f"{done}/{self.sweep.trials} complete; worker {self.label()})",
            flush=True,
        )

    def _pruned(self, study, trial, run_dir: Path, reporter, result: dict, t0: float) -> None:
        """Close a trial its pruner stopped: ``pruned.json`` in its run directory, the partial
        result as user attributes, then PRUNED (Optuna's value: its last report)."""
        from optuna.exceptions import UpdateFinishedTrialError
        from optuna.trial import TrialState

        from crowdexp.jsonio import dumps

        step, value = reporter.last
        marker = {"state": "PRUNED", "study": study.study_name, "trial": trial.number,
                  "pruner": self.pruner_record(), **result, "iterations_done": step,
                  "iterations": reporter.iterations, "running_reward": value}  # fmt: skip
        write_text(run_dir / "pruned.json", dumps(marker, indent=2, default=str) + "\n")
        try:
            trial.set_user_attr("pruned_at", step)
            for k, v in result.items():
                trial.set_user_attr(k, v if v is None or math.isfinite(v) else None)
            study.tell(trial, state=TrialState.PRUNED)
        except UpdateFinishedTrialError:
            print(f"[{study.study_name}] trial {trial.number} was marked failed meanwhile "
                  "(heartbeat too old?)", flush=True)  # fmt: skip
            return
        print(f"[{study.study_name}] trial {trial.number}: pruned after iteration {step}/"
              f"{reporter.iterations}, running reward {value:.3f} ({time.time() - t0:.0f} s; "
              f"worker {self.label()})", flush=True)  # fmt: skip

    def _fail(self, study, trial, kind: str, reason: str) -> None:
        from optuna.trial import TrialState

        try:
            trial.set_user_attr("fail_kind", kind)
            trial.set_user_attr("fail_reason", reason)
            study.tell(trial, state=TrialState.FAIL)
        except Exception:  # noqa: BLE001 - best effort; a dead trial is caught on restart
            pass
        print(f"[{study.study_name}] trial {trial.number} failed: {reason}", flush=True)

    def run(self) -> int:
        """Work through the pairs (starting at pair ``index``); return trials trained."""
        import optuna

        optuna.logging.set_verbosity(optuna.logging.WARNING)
        pairs = self.sweep.pairs
        start = self.index if self.sweep.worker < 0 else self.sweep.worker + self.index
        order = [pairs[(start + k) % len(pairs)] for k in range(len(pairs))]
        storage = open_storage(self.sweep.storage, self.sweep.dir)
        previous = _stop_on_sigterm()
        try:
            return sum(self.fill(self.open_study(storage, p), p) for p in order)
        finally:
            _restore_sigterm(previous)


# ------------------------------------------------------------------ resuming a stopped trial
RESUME = "resume "  # the user attribute ``enqueued`` of a trial that resumes trial N: "resume N"
RESUMABLE = ("interrupted", "died")  # FAIL kinds of a trial stopped from outside, mid-way


def enqueue_resumes(study, cap: int) -> list[int]:
    """Enqueue, once, the parameters of every trial stopped from outside mid-way (FAIL,
    ``interrupted`` or ``died``) whose run directory on this host holds a checkpoint: the worker
    that asks for it trains it on in that directory from the checkpoint (``resume_dir``), so
    the stop costs only the iterations since the last checkpoint, and the trial's result is the
    one an unstopped trial gets (the resume is bit-identical). The new trial is tagged
    ``enqueued="resume N"``, or keeps the stopped trial's tag (the reference trial stays the
    reference: :func:`crowdexp.experiments.sweep.campaign.enqueue_reference` then adds no other).
    A trial is resumed once: not when a later trial has (or will have) its directory. One
    worker enqueues each, under the directory's lock. A trial whose checkpoint is elsewhere (a
    fresh machine, another host) is not resumed: a new trial takes its slot, as before. A study
    at its ``cap`` of trials (WAITING ones included) gets none. Returns the numbers of the
    trials enqueued."""
    from optuna.trial import TrialState

    from crowdexp.errors import RunLocked

    def place(t) -> Path | None:
        where = t.user_attrs.get("resume_dir") or t.user_attrs.get("run_dir")
        return Path(where).resolve() if where else None

    enqueued = []
    for t in study.get_trials(deepcopy=False, states=(TrialState.FAIL,)):
        if sum(map(takes_slot, study.get_trials(deepcopy=False))) >= cap:
            break
        run_dir = t.user_attrs.get("run_dir")
        if (t.user_attrs.get("fail_kind") not in RESUMABLE or not run_dir
                or not (Path(run_dir) / "checkpoint.pt").is_file()):  # fmt: skip
            continue
        lock = RunLock(run_dir, "enqueueing the resume of")
        try:
            lock.acquire()
        except RunLocked:
            continue  # being resumed or enqueued by another worker right now
        try:
            later = [u for u in study.get_trials(deepcopy=False) if u.number > t.number]
            if all(place(u) != place(t) for u in later):
                tag = t.user_attrs.get("enqueued")
                tag = tag if tag and not tag.startswith(RESUME) else f"{RESUME}{t.number}"
                study.enqueue_trial(t.params, user_attrs={"enqueued": tag, "resume_dir": run_dir},
                                    skip_if_exists=False)  # fmt: skip
                enqueued.append(t.number)
        finally:
            lock.release()
    return enqueued


def announce_resumes(study, cap: int) -> None:
    """:func:`enqueue_resumes`, a line for each trial enqueued."""
    for n in enqueue_resumes(study, cap):
        print(f"[{study.study_name}] trial {n} was stopped mid-way: its parameters are enqueued "
              "to resume from its checkpoint", flush=True)  # fmt: skip


def resume_dir(trial) -> Path | None:
    """The run directory a trial enqueued by :func:`enqueue_resumes` continues, else None."""
    where = trial.user_attrs.get("resume_dir")
    return Path(where) if where else None


def checkpointed(run_dir: Path) -> tuple[int, float]:
    """Iterations and training CPU seconds in the checkpoint of ``run_dir`` (0, 0.0 if none)."""
    from crowdexp.runs.rundir import load_checkpoint

    path = run_dir / "checkpoint.pt"
    if not path.is_file():
        return 0, 0.0
    ckpt = load_checkpoint(path, "cpu")  # checked: a damaged one fails the trial in one line
    return int(ckpt["iteration"]), float(ckpt.get("cpu_elapsed") or 0.0)


def _stoppable(reporter):
    """The trial's ``on_iteration``: the pruning reporter (if any), after a check that no
    SIGTERM was swallowed during the iteration."""

    def on_iteration(done: int, row: dict) -> None:
        _stop_if_signalled()
        if reporter is not None:
            reporter(done, row)

    return on_iteration


def _times(path: Path) -> dict[str, float | None]:
    """Training wall and CPU seconds so far: the last row of ``metrics.csv``."""
    with path.open() as f:
        last = list(csv.DictReader(f))[-1]
    times = {"train_time_s": last.get("time"), "train_cpu_s": last.get("cpu_time")}
    return {k: float(v) if v not in (None, "", "nan") else None for k, v in times.items()}


def _pruner_text(record: dict[str, Any] | None) -> str:
    if not record:
        return "none"
    params = ", ".join(f"{k}={v}" for k, v in record.items() if k != "kind")
    return f"{record['kind']} ({params})"


# Set by SIGTERM in this process. The signal raises SystemExit wherever the worker is, and a
# library may swallow it or replace it on the way out (a SIGTERM inside Optuna's journal-lock
# release came out as FileNotFoundError, and the worker went on): so the worker also checks this
# after every iteration, after a failed trial and before the next one.
_STOPPING = threading.Event()


def _stop_on_sigterm():
    """SIGTERM (cluster schedulers) stops like Ctrl-C, so the running trial is marked failed."""
    if threading.current_thread() is not threading.main_thread():
        return None

    def handler(signum, frame):
        _STOPPING.set()
        raise SystemExit(128 + signum)

    return signal.signal(signal.SIGTERM, handler)


def _stop_if_signalled() -> None:
    if _STOPPING.is_set():
        raise SystemExit(128 + signal.SIGTERM)


def _restore_sigterm(previous) -> None:
    if previous is not None:
        signal.signal(signal.SIGTERM, previous)


def worker_process(sweep: SweepSettings, space: Space, bases: dict[tuple[str, str], RunConfig],
                    index: int) -> None:  # fmt: skip
    import sys

    try:
        Worker(sweep, space, bases, index).run()
    except ConfigError as e:
        print(f"error: {e}", file=sys.stderr, flush=True)
        sys.exit(2)
    except WriteFailed as e:  # the sweep's tables (results=) could not be written: one line
        print(f"error: {e}", file=sys.stderr, flush=True)
        sys.exit(1)
    except (KeyboardInterrupt, SystemExit):
        sys.exit(130)
