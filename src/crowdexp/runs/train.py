"""Training runs: one seeded PPO run per directory, resumable, with logs and a final evaluation.

A run directory holds ``config.yaml`` (the resolved config), ``metrics.csv`` (one row per
iteration), ``tb/`` (TensorBoard events), ``checkpoint.pt`` (the latest checkpoint),
``summary.json`` (the final evaluation, sampled and mean actions) and ``trajectory.npz`` (one
evaluation episode, for pictures). Each iteration derives its seeds from (run seed, iteration),
so a resumed run continues exactly as if it had never stopped.

SIGTERM (``kill PID``, SLURM's ``--signal=TERM`` before the wall time) stops a run at the end of
the iteration in progress, checkpointed, so that it loses no finished iteration (a kill -9
loses those since the last ``checkpoint_every``); a second SIGTERM stops it at once
(:class:`StopAtIteration`).
"""

from __future__ import annotations

import contextlib
import csv
import math
import multiprocessing
import os
import shutil
import signal
import threading
import time
from collections.abc import Callable
from dataclasses import asdict
from pathlib import Path

import numpy as np
import torch

from crowdexp.config import RunConfig, build_env, flat_choices
from crowdexp.errors import ConfigError, TrainingDiverged
from crowdexp.fileio import appending, atomic_open, save_torch, write_text, write_yaml
from crowdexp.jsonio import dumps
from crowdexp.rl.networks import ActorCritic
from crowdexp.rl.ppo import (
    collect_rollout,
    entropy_coef,
    learning_rate,
    make_optimizer,
    ppo_update,
)
from crowdexp.runs.events import EventLog
from crowdexp.runs.identity import run_directory
from crowdexp.runs.lock import RunLock
from crowdexp.runs.rundir import (
    check_identity,
    check_run_dir,
    load_checkpoint,
    load_state,
    read_metrics_rows,
    read_summary,
    run_identity,
    save_npz,
)
from crowdexp.runtime import configure
from crowdexp.sim.record import record_episode
from crowdexp.sim.reward import TERMS

EPISODE_METRICS = ("reward", "energy", "success_rate", "contacts_per_agent", "mean_speed",
                   "path_length", "time_to_goal", "efficiency", "energy_lower_bound")  # fmt: skip
METRICS = (*EPISODE_METRICS, *(f"total_{t}" for t in TERMS))  # a reward term's total: total_<term>
# ``on_iteration(iterations done, metrics row)`` of :func:`train`; it may raise to stop the run
IterationHook = Callable[[int, dict], None]
EVAL_SEED = 10**9  # evaluation episodes use seeds EVAL_SEED + k, never seen in training


def iteration_seed(seed: int, iteration: int) -> int:
    return seed * 1_000_003 + iteration


def episode_metrics(env) -> dict[str, float]:
    """Metrics of the episode just played, averaged over environments (NaN-aware)."""
    out = {}
    for k, v in env.metrics().items():
        v = v.float()
        ok = ~torch.isnan(v)
        out[k] = float(v[ok].mean()) if ok.any() else math.nan
    return out


# ----------------------------------------------------------------------------------- evaluation
@torch.no_grad()
def evaluate_policy(env, policy, episodes: int, seed: int = EVAL_SEED) -> dict[str, float]:
    """Mean metrics over ``episodes`` episodes of ``policy(obs) -> action [B, N, 2]``."""
    rows = []
    for k in range(episodes):
        obs = env.reset(seed + k)
        for _ in range(env.max_steps):
            obs, _, done, _ = env.step(policy(obs))
            if bool(done.all()):
                break
        rows.append(episode_metrics(env))
    return {key: _nanmean([r[key] for r in rows]) for key in rows[0]} if rows else {}


def _nanmean(values: list[float]) -> float:
    ok = [v for v in values if not math.isnan(v)]
    return sum(ok) / len(ok) if ok else math.nan


def evaluate_model(env, model: ActorCritic, episodes: int) -> dict[str, dict[str, float]]:
    """A trained model's final evaluation on the unseen seeds ``EVAL_SEED + k``, in both action
    modes: ``{"sampled": metrics, "mean_action": metrics}``. The sampled actions draw from a
    generator seeded with ``EVAL_SEED``, so the same model, environment and ``episodes`` give the
    same numbers (``crowdexp evaluate RUN_DIR`` repeats the training's own evaluation)."""
    gen = torch.Generator(device=env.device).manual_seed(EVAL_SEED)
    return {
        "sampled": evaluate_policy(env, model_policy(model, "sampled", gen), episodes),
        "mean_action": evaluate_policy(env, model_policy(model, "mean"), episodes),
    }


def model_policy(model: ActorCritic, mode: str, generator: torch.Generator | None = None):
    """``obs -> action`` for a trained model: ``sampled`` (Gaussian) or ``mean`` action."""

    def policy(obs):
        b, n = obs["self"].shape[:2]
        flat = {k: v.reshape(b * n, *v.shape[2:]) for k, v in obs.items()}
        if mode == "mean":
            action = model.mean_action(flat)
        else:
            action = model.act(flat, generator)[0]
        return action.view(b, n, -1)

    return policy


def record_trajectory(env, policy, seed: int = EVAL_SEED) -> dict[str, np.ndarray]:
    """One evaluation episode of environment 0 (see :func:`crowdexp.sim.record.record_episode`)."""
    return record_episode(env, policy, seed)


# -------------------------------------------------------------------------------------- logging
class MetricsLog:
    """Append-only ``metrics.csv``; on resume, rows at or after the resumed iteration are cut."""

    def __init__(self, path: Path, start_iteration: int):
        self.path = path
        self.fields: list[str] | None = None
        if path.exists():  # checked (rundir.read_metrics_rows); a torn last row is dropped
            header, rows = read_metrics_rows(path, drop_torn_tail=True)
            keep = [r for r in rows if float(r["iteration"]) < start_iteration]
            self.fields = header if rows else None
            with atomic_open(path, "w", newline="") as f:
                if self.fields:
                    w = csv.DictWriter(f, self.fields)
                    w.writeheader()
                    w.writerows(keep)

    def append(self, row: dict) -> None:
        new = self.fields is None or not self.path.exists() or self.path.stat().st_size == 0
        if self.fields is None:
            self.fields = list(row.keys())
        with appending(self.path, "a", newline="") as f:  # a failed append is cut back off
            w = csv.DictWriter(f, self.fields, extrasaction="ignore")
            if new:
                w.writeheader()
            w.writerow(row)


def _save_checkpoint(
    path: Path, model, optimizer, iteration: int, elapsed: float, cpu_elapsed: float | None,
    identity: dict | None = None,
) -> None:  # fmt: skip
    """``identity``: :func:`crowdexp.runs.rundir.run_identity`, checked when the run resumes."""
    state = {"model": model.state_dict(), "optimizer": optimizer.state_dict()}
    times = {"elapsed": elapsed, "cpu_elapsed": cpu_elapsed}
    extra = {"identity": identity} if identity is not None else {}
    # atomic: a kill or a full disk never leaves a half-written checkpoint
    save_torch(path, {**state, "iteration": iteration, **times, **extra})


def load_model(run_dir: Path, cfg: RunConfig, env, trained_as: RunConfig | None = None
               ) -> ActorCritic:  # fmt: skip
    """The trained network of a run directory (``checkpoint.pt``) or of a shipped policy
    (``weights.pt``, :mod:`crowdexp.runs.policies`). A checkpoint's stored identity is checked
    against the run's own config, ``trained_as`` (default ``cfg``; pass it where ``cfg`` was
    changed to evaluate elsewhere): a checkpoint of another run is refused in one line."""
    from crowdexp.runs.policies import WEIGHTS, is_shipped, load_actor, load_weights

    model = ActorCritic(env.observation_shapes, 2, cfg.model).to(env.device)
    if is_shipped(run_dir):
        load_actor(model, load_weights(run_dir, env.device), Path(run_dir) / WEIGHTS)
        return model
    path = run_dir / "checkpoint.pt"
    ckpt = load_checkpoint(path, env.device)
    check_identity(trained_as or cfg, ckpt, path, resuming=False)
    load_state(model, ckpt["model"], path)
    return model


def _non_finite(stats: dict, model) -> str | None:
    """What is non-finite after an update (losses or parameters), or None; one host sync."""
    losses = [k for k, v in stats.items() if k.startswith("losses/") and not math.isfinite(v)]
    if losses:
        return f"loss ({', '.join(losses)})"
    finite = torch.stack([p.detach().isfinite().all() for p in model.parameters()]).all()
    return None if bool(finite) else "parameters"


# --------------------------------------------------------------------- a stop between iterations
# how a stopped run goes on: a study resumes its runs itself, ``crowdexp train`` when told to
RESUME_HINT = {True: "the same command resumes it",
               False: "the same command with resume=true resumes it"}  # fmt: skip


class RunStopped(SystemExit):
    """A run stopped by :class:`StopAtIteration` after an iteration, checkpointed: exits the
    process with status ``128 + signum`` unless caught (a study's worker reports it)."""

    def __init__(self, signum: int) -> None:
        super().__init__(128 + signum)
        self.signum = signum


class StopAtIteration:
    """While a run trains, SIGTERM asks it to stop at the end of the iteration in progress:
    :func:`train` logs and checkpoints that iteration, prints one line and raises
    :class:`RunStopped` (exit status ``128 + 15``, SIGTERM's own), so the run resumes (a
    study's by the same command, ``crowdexp train`` with ``resume=true``) with no finished
    iteration lost. A run asked during its last iteration or its final evaluation finishes
    (summary.json). A second SIGTERM stops the process at once, as SIGTERM's default does.
    Installed only in a process's main thread whose SIGTERM is still the default (and
    uninstalled after the run); a process that runs many runs has its own handler
    (:class:`StopEveryRun`, and its workers :func:`stop_runs_on_sigterm`), and a sweep worker,
    which stops its trial itself, its own. The request (``requested``) is the process's: a
    worker asked between runs starts no other."""

    requested = 0  # the signal that asked this process to stop, 0 if none

    def __init__(self) -> None:
        self._previous = None

    @property
    def signum(self) -> int:
        return StopAtIteration.requested

    def __enter__(self) -> StopAtIteration:
        if (threading.current_thread() is threading.main_thread()
                and signal.getsignal(signal.SIGTERM) is signal.SIG_DFL):  # fmt: skip
            StopAtIteration.requested = 0
            self._previous = signal.signal(signal.SIGTERM, StopAtIteration.asked)
        return self

    @staticmethod
    def asked(signum, frame) -> None:
        if StopAtIteration.requested:  # asked twice: stop now
            signal.signal(signal.SIGTERM, signal.SIG_DFL)
            os.kill(os.getpid(), signal.SIGTERM)
        StopAtIteration.requested = signum

    def __exit__(self, *exc) -> None:
        if self._previous is not None:
            signal.signal(signal.SIGTERM, self._previous)
            StopAtIteration.requested = 0


class StopEveryRun:
    """A process that runs runs itself or through worker processes (a study, a multirun):
    while it does, a SIGTERM to it asks every run to stop after its iteration, checkpointed:
    the runs of this process (:attr:`StopAtIteration.requested`) and those of each of its child
    processes, told once each by SIGTERM (their own handler, :func:`stop_runs_on_sigterm`, stops
    them); none starts after that. A second SIGTERM to it kills its children and itself at once.
    :meth:`stop` asks the same without a signal (a worker's run came back stopped). At the end
    of a stop the idle children are killed (no worker outlives the process as an orphan).
    ``signum``: the signal that stopped the runs, 0 if none."""

    def __init__(self) -> None:
        self.signum, self._told, self._previous, self._asked_before = 0, set(), None, False

    def __enter__(self) -> StopEveryRun:
        if threading.current_thread() is threading.main_thread():
            self._previous = signal.signal(signal.SIGTERM, self._asked)
        return self

    def _asked(self, signum, frame) -> None:
        if self._asked_before:  # the second to this process: now
            self._kill_children()
            signal.signal(signal.SIGTERM, signal.SIG_DFL)
            os.kill(os.getpid(), signal.SIGTERM)
        self._asked_before = True
        self.stop(signum)

    def stop(self, signum: int) -> None:
        """Ask every run, here and in each child process (once), to stop after its iteration."""
        self.signum = self.signum or signum
        StopAtIteration.requested = StopAtIteration.requested or signum
        for p in multiprocessing.active_children():
            if p.pid not in self._told:
                self._told.add(p.pid)
                with contextlib.suppress(ProcessLookupError):
                    os.kill(p.pid, signal.SIGTERM)

    def __exit__(self, *exc) -> None:
        if self._previous is not None:
            signal.signal(signal.SIGTERM, self._previous)
        if self.signum:  # the runs stopped: the idle workers go too
            self._kill_children()
            StopAtIteration.requested = 0

    @staticmethod
    def _kill_children() -> None:
        for p in multiprocessing.active_children():
            with contextlib.suppress(ProcessLookupError):
                os.kill(p.pid, signal.SIGKILL)
            p.join(10)


def stop_runs_on_sigterm() -> None:
    """Install a handler of SIGTERM in this process for good: the initializer of a study's worker
    processes, so that a SIGTERM stops the run they train after its iteration, or the next one
    before it starts, whenever it comes. Asked again, a worker still stops after the iteration
    (a scheduler may signal every process of the study and the study passes its own on): it is
    the study's process that kills its workers at a second SIGTERM."""

    def asked(signum, frame) -> None:
        StopAtIteration.requested = StopAtIteration.requested or signum

    StopAtIteration.requested = 0
    signal.signal(signal.SIGTERM, asked)


# ------------------------------------------------------------------------------------- training
def train(cfg: RunConfig, on_iteration: IterationHook | None = None) -> dict:
    """Train one seeded run; returns its summary (also written to ``summary.json``).

    ``cfg`` is checked here by :meth:`RunConfig.validate` (the field contracts, the option
    classes, the layout, the memory; under a millisecond), whatever route it came by: composed by
    the command line, derived with :func:`crowdexp.config.with_values`, or built or edited by
    hand in Python (``cfg.ppo.iterations = 0`` is one ConfigError, nothing written). The run
    directory and a resumed run's saved config are checked before anything is written; the run
    directory is locked while this process writes it (:class:`crowdexp.runs.lock.RunLock`).
    Training stops with :class:`TrainingDiverged` at the first non-finite loss or parameter; the
    checkpoint on disk stays the last good one.

    ``on_iteration(done, row)``, if given, is called after each iteration is logged (and
    checkpointed when due) with the number of iterations done (1, 2, ...) and that iteration's
    ``metrics.csv`` row; an exception it raises stops training there (no final evaluation, no
    ``summary.json``) and propagates. It only observes: the run's numbers are the same with it.
    """
    cfg.validate()
    run_dir = run_directory(cfg)
    check_start(cfg, run_dir)
    with RunLock(run_dir, "training"), StopAtIteration() as stop:
        return _train(cfg, run_dir, on_iteration, stop)


def check_start(cfg: RunConfig, run_dir: Path, create: bool = True) -> None:
    """Everything that can refuse a run before it writes: the directory rules of
    :func:`crowdexp.runs.rundir.check_run_dir` (a new or empty directory, or this run's own), a live
    lock, the threads this machine has, and every file a resumed run reads (checked readers);
    then, if ``create``, the directory is created. ConfigError (one line) otherwise.
    ``crowdexp train`` checks every job with ``create=False`` before Hydra writes anything."""
    RunLock(run_dir).check()
    check_run_dir(cfg, run_dir)
    cores = os.cpu_count() or 1
    if cfg.threads > cores:
        raise ConfigError(
            f"threads={cfg.threads} exceeds the {cores} cores of this machine; allowed: 1..{cores}"
        )
    if cfg.resume:
        if (run_dir / "summary.json").exists():
            read_summary(run_dir / "summary.json")
        if (run_dir / "checkpoint.pt").exists():
            load_checkpoint(run_dir / "checkpoint.pt", "cpu")
        if (run_dir / "metrics.csv").exists():
            read_metrics_rows(run_dir / "metrics.csv", drop_torn_tail=True)
    if not create:
        return
    try:
        run_dir.mkdir(parents=True, exist_ok=True)
    except OSError as e:
        raise ConfigError(f"cannot create the run directory {run_dir}: {e.strerror}") from None


def _train(cfg: RunConfig, run_dir: Path, on_iteration: IterationHook | None = None,
           stop: StopAtIteration | None = None) -> dict:  # fmt: skip
    from omegaconf import OmegaConf

    configure(cfg.threads)
    summary_path = run_dir / "summary.json"
    if cfg.resume and summary_path.exists():
        summary = read_summary(summary_path)
        if summary.get("iterations", 0) >= cfg.ppo.iterations:
            return summary  # finished already; a larger ppo.iterations extends the run

    torch.manual_seed(cfg.seed)
    env = build_env(cfg)
    model = ActorCritic(env.observation_shapes, 2, cfg.model).to(env.device)
    optimizer = make_optimizer(model, cfg.ppo.lr)
    # wall and CPU seconds of training so far; the CPU time (this process, all its threads) is
    # what a run costs on a shared machine; None when resumed from a checkpoint without it
    start, elapsed, cpu_elapsed = 0, 0.0, 0.0
    identity = run_identity(cfg)
    ckpt_path = run_dir / "checkpoint.pt"
    if cfg.resume and ckpt_path.exists():
        ckpt = load_checkpoint(ckpt_path, env.device)
        check_identity(cfg, ckpt, ckpt_path)  # the run it was trained as, not config.yaml alone
        load_state(model, ckpt["model"], ckpt_path)
        load_state(optimizer, ckpt["optimizer"], ckpt_path)
        start, elapsed = ckpt["iteration"], ckpt["elapsed"]
        cpu_elapsed = ckpt.get("cpu_elapsed")
    elif not cfg.resume:  # a fresh run (check_run_dir allowed it: overwrite=true or no results)
        for stale in ("metrics.csv", "checkpoint.pt", "summary.json", "trajectory.npz"):
            (run_dir / stale).unlink(missing_ok=True)
        shutil.rmtree(run_dir / "tb", ignore_errors=True)
    write_yaml(run_dir / "config.yaml", OmegaConf.structured(cfg))  # once the checkpoint fits
    log = MetricsLog(run_dir / "metrics.csv", start)
    saved = start  # iteration of the checkpoint on disk
    events = EventLog(run_dir / "tb", start)  # TensorBoard's scalars, through fileio

    iterations = cfg.ppo.iterations
    t_run = time.perf_counter()
    for it in range(start, iterations):
        t0, c0 = time.perf_counter(), time.process_time()
        # rollout: one full episode of every environment
        rollout, _ = collect_rollout(env, model, seed=iteration_seed(cfg.seed, it))
        episode = episode_metrics(env)
        t1 = time.perf_counter()
        # update
        for group in optimizer.param_groups:
            group["lr"] = learning_rate(cfg.ppo, it)
        gen = torch.Generator(device=env.device).manual_seed(iteration_seed(cfg.seed, it))
        stats = ppo_update(model, optimizer, rollout, cfg.ppo, entropy_coef(cfg.ppo, it), gen)
        bad = _non_finite(stats, model)  # stop before logging or checkpointing a broken update
        if bad:
            kept = f"{ckpt_path} keeps iteration {saved}" if saved else "no checkpoint yet"
            raise TrainingDiverged(
                f"{cfg.label()} seed {cfg.seed}: non-finite {bad} at iteration {it + 1}; "
                f"training stopped ({kept}; try a smaller ppo.lr or ppo.max_grad_norm)"
            )
        t2 = time.perf_counter()
        samples = int(rollout.live.sum())
        elapsed += t2 - t0
        if cpu_elapsed is not None:
            cpu_elapsed += time.process_time() - c0
        row = {"iteration": it, "samples": samples, "time": elapsed, **episode, **stats}
        row["cpu_time"] = math.nan if cpu_elapsed is None else cpu_elapsed
        row["charts/samples_per_s"] = samples / (t2 - t0)
        row["charts/rollout_s"], row["charts/update_s"] = t1 - t0, t2 - t1
        row["charts/entropy_coef"] = entropy_coef(cfg.ppo, it)
        row["charts/learning_rate"] = learning_rate(cfg.ppo, it)
        log.append(row)
        events.append(it, row)
        stopping = stop is not None and stop.signum and it + 1 < iterations
        if (it + 1) % cfg.checkpoint_every == 0 or it + 1 == iterations or stopping:
            _save_checkpoint(ckpt_path, model, optimizer, it + 1, elapsed, cpu_elapsed, identity)
            saved = it + 1
        if stopping:
            print(f"[{cfg.label()} seed {cfg.seed}] stopped by signal {stop.signum} after "
                  f"iteration {it + 1}/{iterations}, checkpointed in {ckpt_path}; "
                  f"{RESUME_HINT[cfg.resume]}", flush=True)  # fmt: skip
            raise RunStopped(stop.signum)
        if cfg.progress and ((it + 1) % cfg.log_every == 0 or it + 1 == iterations or it == start):
            done_its = it + 1 - start
            eta = (time.perf_counter() - t_run) / done_its * (iterations - it - 1)
            print(  # a closed stdout never stops training (crowdexp.fileio.guard_stdout)
                f"[{cfg.label()} seed {cfg.seed}] it {it + 1}/{iterations} "
                f"reward {episode['reward']:.2f} energy {episode['energy']:.1f} "
                f"success {episode['success_rate']:.2f} {row['charts/samples_per_s']:.0f} "
                f"samples/s ETA {eta / 60:.1f} min",
                flush=True,
            )
        if on_iteration is not None:
            on_iteration(it + 1, row)
    summary = finish(cfg, run_dir, env, model, elapsed, cpu_elapsed)
    return summary


def finish(
    cfg: RunConfig, run_dir: Path, env, model, elapsed: float, cpu_elapsed: float | None = None
) -> dict:
    """Final evaluation (sampled and mean action), ``summary.json`` and ``trajectory.npz``."""
    if cfg.eval_episodes == 0:
        print(f"note: eval_episodes=0: {run_dir} gets no final evaluation (its summary.json "
              "holds none); crowdexp evaluate RUN_DIR gives one later", flush=True)  # fmt: skip
    summary = {
        "run_dir": str(run_dir),
        "choices": flat_choices(cfg),
        "iterations": cfg.ppo.iterations,
        "train_time_s": elapsed,
        "train_cpu_s": cpu_elapsed,
        **evaluate_model(env, model, cfg.eval_episodes),
        "config": asdict(cfg),
    }
    save_npz(run_dir / "trajectory.npz", record_trajectory(env, model_policy(model, "mean")))
    write_text(run_dir / "summary.json", dumps(summary, indent=2, default=str))
    return summary
