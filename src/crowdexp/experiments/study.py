"""The study presets of SPEC section 9, run through joblib (``crowdexp run experiment=<preset>``,
:mod:`crowdexp.commands.run`).

A preset is a grid description in ``conf/experiment/<name>.yaml``, loaded with OmegaConf (it is
not a Hydra patch of the run config: a grid is not one run). Its keys:

- ``kind``: ``train`` (train every run of the grids) or ``evaluate`` (re-evaluate trained runs);
- ``seeds``: seeded runs per grid cell (seeds ``seed``, ``seed + 1``, ..., each its own run);
- ``out_root``: runs go to ``<out_root>/<preset>/<grid>/<axis values>/seed<k>`` (explicit run
  directories: a study names its runs by their grid cell, and its committed tables list them);
- ``hparams``: a sweep directory whose ``best/<dynamics>-<frame>.yaml`` give each pair's
  hyperparameters (the reference ones of ``conf/ppo/reference.yaml`` for a pair without one);
- ``tuned: true``: the preset retrains a sweep's best against a fixed-hyperparameter study of
  the same cells (``circle12_tuned`` against ``study_circle12``). A pair without a best file is
  refused (one line naming it and the axis values that are ready), never trained with the
  reference hyperparameters; a pair whose best is the reference trial (``reference: true``) is
  not trained again, its runs would be the fixed study's: its cells are skipped with one
  ``note:`` line, and ``crowdexp analyze tuning`` takes the fixed runs as its tuned runs;
- ``ship_policies: true`` (with ``results``): every finished run's trained policy is exported
  as a shipped policy (:mod:`crowdexp.runs.policies`, a small weights-only directory) to
  ``<results>/policies/<grid>-<axis values>-seed<k>``, as soon as it is recorded, so that a
  campaign's policies are committed with its tables (``crowdexp evaluate``, ``render`` and
  ``validate`` take that directory); a run whose checkpoint is gone (recorded on another
  machine) is not exported again;
- ``overrides``: Hydra overrides of every run; ``grids``: ``name -> {overrides, axes}``, where
  ``axes`` maps an override key to its values (the grid is their product);
- evaluate presets: ``source`` (an experiment name under ``out_root``, or a directory of trained
  runs) and ``episodes`` per action mode.

The command line (:mod:`crowdexp.commands.run`) reads a preset and its own run overrides into a
typed :class:`Study`: one base config, composed there, and settings
(:class:`~crowdexp.config.Setting`). Here each run is ``with_values(base, ...)``
(:func:`crowdexp.config.with_values`) of, in order: the pair's best hyperparameters, the preset's
and the grid's overrides, the cell's axis values, the command line's run overrides,
``seed=<k>``, and ``resume=true``: a study's runs are resumable by design (a finished run is
returned as it is, a partial one continues). On the command line an axis key restricts or
replaces that axis (Hydra's sweep spelling: ``dynamics=polar_vel,cart_vel``), ``grids=`` picks
grids, ``seeds=`` the seed count (:class:`crowdexp.commands.run.StudyOptions`), and any other
``key=value`` (``ppo.iterations=3``) is a run override of every run: quick runs of any preset
need no other file.

Runs go through ``joblib.Parallel``: local processes (``loky``) by default, a Dask cluster with
``backend=dask scheduler=tcp://host:8786`` (joblib's dask backend on a ``distributed.Client``;
the workers need crowdexp installed and ``out_root`` on a shared file system), or SLURM jobs
with ``backend=slurm`` (the same on a dask-jobqueue ``SLURMCluster`` that this command starts:
``n_jobs`` jobs, :class:`crowdexp.experiments.slurm.SlurmJobs`; docs/cluster.md). A run whose
``summary.json`` exists is skipped, a run with a checkpoint resumes, so an interrupted grid
continues where it stopped. ``runs.csv`` indexes every finished run. A SIGTERM stops the runs in
flight after their iteration, checkpointed (:class:`crowdexp.runs.train.StopEveryRun`).
"""

from __future__ import annotations

import contextlib
import csv
import dataclasses
import itertools
import json
import math
import os
import signal
import time
from contextlib import contextmanager
from dataclasses import dataclass, field
from pathlib import Path

from crowdexp.config import RunConfig, Setting, values_of, with_values
from crowdexp.errors import ConfigError, check_choice, threads_refused
from crowdexp.experiments.slurm import SlurmJobs
from crowdexp.fileio import atomic_open, translate, write_text, write_yaml
from crowdexp.jsonio import dumps

KINDS = ("train", "evaluate")
BACKENDS = ("loky", "threading", "dask", "slurm")
PRESET_KEYS = ("kind", "description", "seeds", "out_root", "hparams", "overrides", "grids",
               "source", "episodes", "results", "tuned", "ship_policies")  # fmt: skip
CHOICE_KEYS = ("scenario", "perception", "frame", "dynamics", "seed")  # evaluate filters


@dataclass(frozen=True)
class Backend:
    """Where a study's runs go: a joblib backend (``loky``, ``threading`` or ``dask``, one of
    :data:`BACKENDS`; ``slurm``: joblib's dask backend on a dask-jobqueue ``SLURMCluster``
    started here), the Dask scheduler's address (``tcp://host:8786``; empty: a local
    cluster) and ``n_jobs`` (parallel runs of loky/threading, -1: one per core; dask: its local
    workers; slurm: SLURM jobs, -1: enough for every run, at most
    :data:`crowdexp.experiments.slurm.MAX_SLURM_JOBS`), and ``slurm``: those jobs' resources. One
    value, because these always travel together, from the command line to :func:`joblib_backend`."""

    backend: str
    scheduler: str
    n_jobs: int
    slurm: SlurmJobs | None = None


@dataclass(frozen=True)
class Grid:
    """One grid of a train preset, as typed settings: the settings of each of its runs (the
    preset's ``overrides``, then the grid's own), its axes (key -> the setting of each value, in
    the preset's order; the grid is their product) and its own seed count (None: the preset's)."""

    name: str
    settings: tuple[Setting, ...]
    axes: dict[str, tuple[Setting, ...]]
    seeds: int | None = None


@dataclass(frozen=True)
class Study:
    """A train preset with the command line's run overrides, as typed data (read from the YAML
    and the command line by :mod:`crowdexp.commands.run`, the only place that reads override
    text): every run is ``with_values(base, ...)`` of its settings."""

    name: str  # the preset (experiment), the directory of its runs below out_root
    base: RunConfig  # what every run derives from: crowdexp train's defaults, composed once
    grids: tuple[Grid, ...]  # the grids to run
    run: tuple[Setting, ...] = ()  # the command line's settings of every run; they come last
    axes: dict[str, tuple[Setting, ...]] = field(default_factory=dict)  # ...of an axis: its values
    best: dict[str, tuple[Setting, ...]] | None = None  # '<dynamics>-<frame>' -> hyperparameters
    hparams: Path | None = None  # the sweep directory of ``best`` (None: reference ones)
    seeds: int = 1  # seeded runs per grid cell, the preset's
    tuned: bool = False  # the preset's ``tuned``: every pair needs a best, reference ones skip
    reference: frozenset[str] = frozenset()  # pairs of ``best`` whose best is the reference trial


@dataclass(frozen=True)
class RunSpec:
    """One run of a preset: its name, directory, settings, grid coordinates and config."""

    name: str  # <grid>/<axis values>/seed<k>, the run directory below the preset's
    run_dir: str  # absolute
    settings: tuple[Setting, ...]  # over the study's base: best, preset, grid, cell, run, seed
    cell: tuple[tuple[str, str], ...]  # (("grid", g), (axis key, value), ..., ("seed", k))
    cfg: RunConfig = field(compare=False, repr=False)  # with_values(base, settings)

    @property
    def overrides(self) -> tuple[str, ...]:
        """The settings as command-line overrides (``crowdexp train`` composes them to the same
        config): listed by ``dry_run=true``, saved as the run's ``overrides.yaml``."""
        return tuple(s.override() for s in self.settings)

    def config(self) -> RunConfig:
        """The run's RunConfig in its directory, resumable (a partial run continues)."""
        return dataclasses.replace(self.cfg, run_dir=self.run_dir, resume=True, seeds=1)


# --------------------------------------------------------------------------------------- presets
def preset_names() -> list[str]:
    """The presets: the files ``conf/experiment/<name>.yaml``."""
    from crowdexp.paths import conf_dir

    return sorted(p.stem for p in (conf_dir() / "experiment").glob("*.yaml"))


def load_preset(name: str) -> dict:
    """The preset ``conf/experiment/<name>.yaml`` as a plain dict (checked)."""
    from omegaconf import OmegaConf

    from crowdexp.paths import conf_dir

    if not name:
        raise ConfigError(
            f"run needs experiment=<name>; allowed values: {', '.join(preset_names())}"
        )
    check_choice("experiment", name, preset_names())  # one line with the allowed ones
    path = conf_dir() / "experiment" / f"{name}.yaml"
    try:
        preset = OmegaConf.to_container(OmegaConf.load(path))
    except Exception as e:  # noqa: BLE001 - YAML syntax, a duplicate key, an unreadable file
        why = " ".join(str(e).split())[:160]
        raise ConfigError(f"preset {name}: {path} cannot be read ({why})") from None
    if not isinstance(preset, dict):
        raise ConfigError(f"preset {name}: {path} is not a mapping of preset keys")
    unknown = sorted(set(preset) - set(PRESET_KEYS))
    if unknown:
        raise ConfigError(
            f"preset {name}: unknown keys {unknown}; allowed: {', '.join(PRESET_KEYS)}"
        )
    if preset.get("kind", "train") not in KINDS:
        raise ConfigError(
            f"preset {name}: kind={preset['kind']!r}; allowed values: train, evaluate"
        )
    for key in ("tuned", "ship_policies"):
        if not isinstance(preset.get(key, False), bool):
            raise ConfigError(f"preset {name}: {key}={preset[key]!r}; allowed values: true, false")
    return preset


def _canonical(value: Setting, axis: tuple[Setting, ...]) -> Setting:
    """An axis value as the preset spells it when it is numerically one of them (0.0 -> 0)."""
    for v in axis:
        try:
            if float(v.text) == float(value.text):
                return v
        except ValueError:
            if v.text == value.text:
                return v
    return value


def _dir_part(key: str, value: str) -> str:
    from crowdexp.config import GROUPS

    return value if key in GROUPS else f"{key}={value}"


def _axes(grid: Grid, chosen: dict[str, tuple[Setting, ...]]) -> dict[str, tuple[Setting, ...]]:
    """The grid's axes, each restricted or replaced by the command line's values of its key."""
    axes = dict(grid.axes)
    for key, values in chosen.items():
        if key in axes:
            axes[key] = tuple(_canonical(v, axes[key]) for v in values)
    return axes


def expand(study: Study, *, out_root: Path, seeds: int | None = None,
           seed: int = 0) -> list[RunSpec]:  # fmt: skip
    """Every run of the study's grids, seeds as separate runs.

    Each run is ``with_values(study.base, ...)`` of, in order: the pair's best hyperparameters
    (``study.best``; the pair is the one the other settings choose), the grid's settings, the
    cell's axis values, the command line's run settings and ``seed=<k>`` (later settings of a
    key win). ``seeds``: runs per cell (None: the preset's or the grid's), seeds ``seed``,
    ``seed + 1``, ...; each run's directory is ``<out_root>/<study.name>/<name>``. A ``tuned``
    study skips the cells of ``study.reference`` and refuses a pair without a best.
    """
    n_seeds = seeds if seeds is not None else study.seeds
    runs, missing, reused, ready = [], set(), set(), []
    for grid in study.grids:
        axes = _axes(grid, study.axes)
        grid_seeds = n_seeds if seeds is not None or grid.seeds is None else grid.seeds
        for cell in itertools.product(*axes.values()):
            own = (*grid.settings, *cell, *study.run)
            if study.run:  # the preset's own settings, checked before the run's mask any
                try:
                    with_values(study.base, values_of((*grid.settings, *cell)))
                except ConfigError as e:
                    raise ConfigError(f"experiment={study.name}, grid {grid.name}: {e}") from None
            cfg = with_values(study.base, values_of(own))  # a bad setting fails here, at once
            pair = f"{cfg.dynamics.kind}-{cfg.frame.kind}"
            best = () if study.best is None else study.best.get(pair)
            if study.tuned and (study.best is None or pair not in study.best):
                missing.add(pair)
                continue
            ready.append(cfg.dynamics.kind)
            if study.tuned and pair in study.reference:
                reused.add(pair)
                continue
            if best is None:
                best = ()
                missing.add(pair)
            elif best:
                cfg = with_values(study.base, values_of((*best, *own)))
            parts = [grid.name, *[_dir_part(s.key, s.text) for s in cell]]
            for k in range(grid_seeds):
                run_seed = seed + k
                name = "/".join([*parts, f"seed{run_seed}"])
                settings = (*best, *own, Setting.of("seed", run_seed))
                coords = (("grid", grid.name), *[(s.key, s.text) for s in cell],
                          ("seed", str(run_seed)))  # fmt: skip
                run_dir = str(out_root / study.name / name)
                runs.append(RunSpec(name, run_dir, settings, coords,
                                    with_values(cfg, {"seed": run_seed})))  # fmt: skip
    if study.tuned and missing:
        raise ConfigError(_untuned(study, missing, ready))
    if reused:
        print(
            f"note: the sweep's best of {', '.join(sorted(reused))} is the reference trial: "
            "not trained again (its runs are the fixed-hyperparameter study's)",
            flush=True,
        )
    if missing:
        print(f"note: no sweep result in {study.hparams} for {', '.join(sorted(missing))}: "
              "reference hyperparameters for those pairs", flush=True)  # fmt: skip
    return _share_duplicates(runs) if len(runs) <= MAX_DEDUPE else runs


def _untuned(study: Study, missing: set[str], ready: list[str]) -> str:
    """The one line that refuses a tuned study's pairs without a best file: which pairs, and
    the dynamics whose pairs are all ready (an axis restriction that runs them)."""
    if study.best is None:
        return (f"experiment={study.name} trains each pair's sweep best, and there is no sweep "
                "directory (hparams=reference, or no best/ in the preset's); allowed: "
                "hparams=<a sweep directory with best/*.yaml>")  # fmt: skip
    blocked = {pair.rsplit("-", 1)[0] for pair in missing}
    ok = [d for d in dict.fromkeys(ready) if d not in blocked]
    hint = f"dynamics={','.join(ok)}" if ok else "none yet: run it once the sweep has them"
    return (f"experiment={study.name}: no best/<pair>.yaml in {study.hparams} for "
            f"{', '.join(sorted(missing))} (the sweep has not finished them), and it trains no "
            f"pair with the reference hyperparameters; allowed: the pairs that have one, "
            f"{hint}")  # fmt: skip


# presets up to this size share the runs that repeat another's config; larger ones never did
# (their run directories stay where they were)
MAX_DEDUPE = 2000


def _share_duplicates(runs: list[RunSpec]) -> list[RunSpec]:
    """Point every run whose config equals an earlier run's at that run's directory.

    The grids of a preset may hold the same run twice (e.g. the default collision penalty is a
    cell of the collision grid and of the pairs grid): it is trained once, and both cells report
    it.
    """
    canonical: dict[str, str] = {}
    out = []
    for r in runs:
        cfg = dataclasses.asdict(r.cfg)
        cfg.pop("run_dir")
        key = json.dumps(cfg, sort_keys=True, default=str)
        out.append(dataclasses.replace(r, run_dir=canonical.setdefault(key, r.run_dir)))
    return out


def runs_root(preset: dict, out_root: str = "") -> Path:
    """The absolute directory above the preset's runs: ``out_root``, else the preset's."""
    return Path(out_root or preset.get("out_root", "outputs/experiments")).resolve()


def hparams_dir(preset: dict, hparams: str = "") -> Path | None:
    """The sweep directory of the best hyperparameters (``hparams``, else the preset's), or None:
    the reference ones."""
    if hparams == "reference":
        return None
    path = Path(hparams or preset.get("hparams") or "")
    if not str(path) or str(path) == ".":
        return None
    if not (path / "best").is_dir():
        if hparams:
            raise ConfigError(
                f"hparams={hparams}: no best/ in that sweep directory; allowed: a sweep "
                "directory with best/*.yaml, or reference"
            )
        print(f"note: no sweep results in {path}: reference hyperparameters", flush=True)
        return None
    return path.resolve()


# ----------------------------------------------------------------------------------------- tasks
def train_one(spec: RunSpec) -> dict:
    """Train one run (resuming a partial one); a short status, never an exception."""
    from crowdexp.runs.lock import RunLock
    from crowdexp.runs.train import RunStopped, StopAtIteration, train

    t0 = time.time()
    if StopAtIteration.requested:  # this worker was asked to stop: it starts no other run
        return {"name": spec.name, "status": "stopped", "error": "not started"}
    try:
        cfg = spec.config()
        run_dir = Path(spec.run_dir)
        with translate(run_dir, "creating"):
            run_dir.mkdir(parents=True, exist_ok=True)
        with RunLock(run_dir, "training"):  # overrides.yaml too is written under the lock
            write_yaml(run_dir / "overrides.yaml", {"overrides": list(spec.overrides)})
            summary = train(cfg)
        reward = summary.get("sampled", {}).get("reward")
        return {"name": spec.name, "status": "done", "seconds": time.time() - t0, "reward": reward,
                "run_dir": spec.run_dir}  # fmt: skip
    except RunStopped as e:  # by SIGTERM, checkpointed after an iteration
        return {"name": spec.name, "status": "stopped", "signal": e.signum,
                "error": f"stopped by signal {e.signum}, checkpointed"}  # fmt: skip
    except Exception as e:  # noqa: BLE001 - one failed run does not stop the grid
        return {"name": spec.name, "status": "failed", "error": f"{type(e).__name__}: {e}"}


def evaluate_one(run_dir: str, episodes: int, out_path: str, name: str) -> dict:
    """Evaluate a trained run with sampled and mean actions into ``out_path`` (JSON)."""
    import torch

    from crowdexp.runs.evaluate import evaluate_run
    from crowdexp.runs.train import StopAtIteration

    t0 = time.time()
    if StopAtIteration.requested:  # this worker was asked to stop (SIGTERM, StopEveryRun)
        return {"name": name, "status": "stopped", "error": "not started"}
    try:
        torch.set_num_threads(1)
        result = evaluate_run(Path(run_dir), episodes, trajectory=False)
        result["episodes"] = episodes
        write_text(Path(out_path), dumps(result, indent=2, default=str))
        return {"name": name, "status": "done", "seconds": time.time() - t0}
    except Exception as e:  # noqa: BLE001
        return {"name": name, "status": "failed", "error": f"{type(e).__name__}: {e}"}


@contextmanager
def joblib_backend(where: Backend, runs: int = 1):
    """Yield ``n_jobs`` inside the chosen joblib backend (a Dask client for ``dask``; for
    ``slurm``, on a SLURMCluster of jobs for ``runs`` runs, closed, its jobs cancelled, at the
    end)."""
    import joblib

    if where.backend == "slurm":
        from distributed import Client

        from crowdexp.experiments.slurm import slurm_cluster, slurm_jobs_for

        jobs = where.slurm or SlurmJobs()
        n = slurm_jobs_for(where.n_jobs, runs, jobs.cores)
        print(f"slurm: {n} job(s) of {jobs.cores} worker(s) submitted; logs in "
              f"{jobs.log_dir or 'the working directory'}", flush=True)  # fmt: skip
        with slurm_cluster(jobs, n) as cluster, Client(cluster) as client:
            del client
            with joblib.parallel_config(backend="dask"):
                yield -1
        return
    if where.backend == "loky":  # worker processes stop their runs on SIGTERM, checkpointed
        from crowdexp.runs.train import stop_runs_on_sigterm

        with joblib.parallel_config(backend="loky", initializer=stop_runs_on_sigterm):
            yield where.n_jobs
        return
    if where.backend != "dask":
        with joblib.parallel_config(backend=where.backend):
            yield where.n_jobs
        return
    from distributed import Client

    try:
        if where.scheduler:
            client = Client(where.scheduler, timeout="10s")
        else:
            n = where.n_jobs if where.n_jobs > 0 else os.cpu_count() or 1
            client = Client(n_workers=n, threads_per_worker=1, dashboard_address=None)
    except (OSError, TimeoutError) as e:
        raise ConfigError(f"cannot reach the dask scheduler {where.scheduler!r}: {e}") from None
    with client:
        threads = max(client.nthreads().values(), default=1)
        if threads > 1:
            raise ConfigError(threads_refused(f"the dask workers of {where.scheduler} have "
                                              f"{threads} threads each"))  # fmt: skip
        with joblib.parallel_config(backend="dask"):
            yield -1


def run_tasks(label: str, tasks: list, total: int, where: Backend, on_done=None) -> list[dict]:
    """Run joblib ``delayed`` tasks (each returns a status dict: name, status, seconds or error)
    in parallel, printing runs done / total and an ETA; `on_done` is called (in this process)
    with the status of each task that finished well. Returns the statuses, in finishing order."""
    from joblib import Parallel

    from crowdexp.runs.train import RunStopped, StopEveryRun

    skipped, results, t0 = total - len(tasks), [], time.time()
    print(f"[{label}] {total} runs: {skipped} finished already, {len(tasks)} to run "
          f"({where.backend})", flush=True)  # fmt: skip
    if not tasks:
        return results
    # loky: a SIGTERM stops every run after its iteration (StopEveryRun); others: the default
    stopping = StopEveryRun() if where.backend == "loky" else contextlib.nullcontext()
    with joblib_backend(where, len(tasks)) as n_jobs, stopping as stop:
        parallel = Parallel(n_jobs=n_jobs, return_as="generator_unordered", batch_size=1)
        for res in parallel(tasks):
            results.append(res)
            if res["status"] == "stopped":  # the others stop too; the queue drains at once
                if stop is not None:
                    stop.stop(res.get("signal", signal.SIGTERM))
                continue
            if on_done is not None and res["status"] == "done":
                on_done(res)
            failed = sum(r["status"] != "done" for r in results)
            left = len(tasks) - len(results)
            eta = (time.time() - t0) / len(results) * left
            what = f"{res['seconds']:.0f} s" if res["status"] == "done" else res["error"]
            print(f"[{label}] {skipped + len(results)}/{total} done ({skipped} skipped, "
                  f"{failed} failed); {res['name']}: {what}; ETA {_duration(eta)}",
                  flush=True)  # fmt: skip
    if stop is not None and stop.signum:
        kept = sum(r["status"] == "stopped" and r["error"] != "not started" for r in results)
        done = sum(r["status"] == "done" for r in results)
        print(f"[{label}] stopped by signal {stop.signum}: {kept} runs in flight checkpointed "
              f"after their iteration, {done} finished this time recorded; the same command "
              "resumes", flush=True)  # fmt: skip
        raise RunStopped(stop.signum)
    return results


def _duration(seconds: float) -> str:
    if seconds < 120:
        return f"{seconds:.0f} s"
    return f"{seconds / 60:.1f} min" if seconds < 7200 else f"{seconds / 3600:.1f} h"


# ---------------------------------------------------------------------------------------- tables
def _write_csv(path: Path, rows: list[dict]) -> None:
    columns: list[str] = []
    for r in rows:
        columns += [k for k in r if k not in columns]
    with atomic_open(path, "w", newline="") as f:
        w = csv.DictWriter(f, columns or ["run"])
        w.writeheader()
        w.writerows(rows)


def _metrics(prefix: str, values: dict) -> dict:
    """Numeric entries, prefixed; ``null`` (a non-finite value in strict JSON) reads as NaN."""
    values = {k: math.nan if v is None else v for k, v in values.items()}
    return {f"{prefix}{k}": v for k, v in values.items() if isinstance(v, (int, float))}


def index_runs(path: Path, runs: list[RunSpec]) -> int:
    """``runs.csv``: one row per finished run (grid cell, choices, final evaluation)."""
    rows = []
    for r in runs:
        summary_path = Path(r.run_dir) / "summary.json"
        if not summary_path.exists():
            continue
        s = json.loads(summary_path.read_text())
        row = {"run": r.name, **dict(r.cell), **{f"choice.{k}": v for k, v in s["choices"].items()}}
        row.update(_metrics("sampled.", s.get("sampled", {})))
        row.update(_metrics("mean_action.", s.get("mean_action", {})))
        rows.append(row)
    _write_csv(path, rows)
    return len(rows)


# ------------------------------------------------------------------------------------------ runs
# each run of a study prints a progress line (cell, seed, iteration, reward, success, ETA) at its
# first iteration and every 100th, so that the log of a long study shows where its parallel runs
# are; progress=false or log_every=N after it override this (how a run prints is no part of it)
RUN_PROGRESS = Setting("log_every", 100, "100")


def run_train(preset: dict, study: Study, *, where: Backend, seeds: int | None = None,
              seed: int = 0, out_root: str = "", results: str = "",
              dry_run: bool = False) -> int:  # fmt: skip
    """Train every run of a ``kind: train`` preset (``study``: it as typed data) that is not
    finished (nor recorded in its tables: ``results``, else the preset's), through ``where``;
    ``runs.csv`` indexes the finished ones. ``seeds``, ``seed`` as :func:`expand`'s;
    ``out_root``: empty: the preset's; ``dry_run``: list the runs only. Returns the exit
    status: 1 if a run failed, else 0."""
    from joblib import delayed

    experiment = study.name
    study = dataclasses.replace(study, run=(RUN_PROGRESS, *study.run))
    runs = expand(study, out_root=runs_root(preset, out_root), seeds=seeds, seed=seed)
    root = runs_root(preset, out_root) / experiment
    tables = _results_tables(preset, results)
    if dry_run or not runs:
        for r in runs:
            print(r.name, " ".join(r.overrides))
        print(f"[{experiment}] {len(runs)} runs under {root}")
        if tables:
            _print_progress(experiment, tables, runs)
        return 0
    recorded = tables.recorded() if tables else set()
    done = [r for r in runs if (Path(r.run_dir) / "summary.json").exists() or r.name in recorded]
    stale = sum(_trained_otherwise(r) for r in {r.run_dir: r for r in done}.values())
    if stale:
        print(f"note: {stale} finished runs were trained with other overrides; they are kept "
              "(use another out_root= to train them again)", flush=True)  # fmt: skip
    # a ship_policies preset exports its runs' policies beside its tables
    ship = tables.root / "policies" if tables and preset.get("ship_policies") else None
    if tables:
        tables.record([r for r in done if r.name not in recorded])
        _print_progress(experiment, tables, runs)
    if ship:
        ship_policies(experiment, done, ship)
    todo = list({r.run_dir: r for r in runs if r not in done}.values())  # duplicates train once
    todo.sort(key=lambda r: int(dict(r.cell)["seed"]))  # every cell's first seed first
    on_done = None
    if tables:
        by_dir: dict[str, list[RunSpec]] = {}
        for r in runs:
            by_dir.setdefault(r.run_dir, []).append(r)

        def on_done(res: dict) -> None:
            tables.record(by_dir[res["run_dir"]])
            _print_progress(experiment, tables, runs)
            if ship:
                ship_policies(experiment, by_dir[res["run_dir"]], ship)

    tasks = [delayed(train_one)(r) for r in todo]
    statuses = run_tasks(experiment, tasks, len(todo) + len(done), where, on_done)
    n = index_runs(root / "runs.csv", runs)
    failed = [r for r in statuses if r["status"] != "done"]
    print(f"[{experiment}] {n}/{len(runs)} runs finished; index {root / 'runs.csv'}")
    for r in failed:
        print(f"failed: {r['name']}: {r['error']}")
    return 1 if failed else 0


def _results_tables(preset: dict, results: str):
    """The committed tables of a preset with ``results:`` (or ``results=``), else None."""
    path = results or str(preset.get("results") or "")
    if not path:
        return None
    from crowdexp.analysis.study.tables import StudyTables

    return StudyTables(Path(path))


def policy_name(spec: RunSpec) -> str:
    """The shipped policy's name of a study run: its run name with ``/`` as ``-``
    (``pairs/cart_vel/egocentric/seed0`` -> ``pairs-cart_vel-egocentric-seed0``)."""
    return spec.name.replace("/", "-")


def ship_policies(experiment: str, runs: list[RunSpec], out: Path) -> int:
    """Export each finished run among ``runs`` (``summary.json`` and ``checkpoint.pt`` in its
    directory) whose policy is not in ``out`` yet as the shipped policy
    ``out/<policy_name>`` (:func:`crowdexp.runs.policies.export_run`); returns how many were
    written. A run that cannot be exported is named in one ``note:`` line; the study goes on."""
    from crowdexp.runs.policies import META, export_run
    from crowdexp.runs.rundir import first_line

    shipped = 0
    for spec in {r.run_dir: r for r in runs}.values():  # a shared run directory ships once
        run_dir, name = Path(spec.run_dir), policy_name(spec)
        finished = (run_dir / "summary.json").is_file() and (run_dir / "checkpoint.pt").is_file()
        if not finished or (out / name / META).is_file():
            continue
        try:
            meta = export_run(run_dir, name, out, overwrite=True)
        except (ConfigError, OSError) as e:
            print(f"note: {spec.name}: its policy was not shipped ({first_line(e)[:160]})",
                  flush=True)  # fmt: skip
            continue
        shipped += 1
        print(f"[{experiment}] shipped {spec.name}'s policy as {out / name} "
              f"({meta['weights']['bytes']:,} bytes)", flush=True)  # fmt: skip
    return shipped


def _print_progress(experiment: str, tables, runs: list[RunSpec]) -> None:
    """One line: the preset's runs recorded in its tables, CPU hours spent and left."""
    from crowdexp.analysis.study.tables import progress

    names = {r.name for r in runs}
    final = tables.final()
    mine = final[final["run"].isin(names)] if len(final) else final
    print(f"[{experiment}] {progress(mine, len(names))}", flush=True)


def _trained_otherwise(spec: RunSpec) -> bool:
    """The run directory holds a run of another config than ``spec``'s: another fingerprint
    (what it trains, :func:`crowdexp.runs.identity.fingerprint`), seed or number of iterations.
    How it was told to run or print (:data:`crowdexp.runs.identity.RUNTIME_KEYS`) and which
    grid's overrides said it (a run that several grids share) do not count."""
    from crowdexp.runs.identity import fingerprint
    from crowdexp.runs.rundir import load_run_config

    if not (Path(spec.run_dir) / "config.yaml").exists():
        return False
    try:
        trained = load_run_config(Path(spec.run_dir))
    except ConfigError:
        return True
    mine = spec.config()
    return (fingerprint(trained), trained.seed, trained.ppo.iterations) != (
        fingerprint(mine), mine.seed, mine.ppo.iterations)  # fmt: skip


def run_evaluate(preset: dict, filters: dict[str, set[str]], *, experiment: str,
                 where: Backend, out_root: str = "", source: str = "",
                 episodes: int | None = None, dry_run: bool = False) -> int:  # fmt: skip
    """Evaluate every trained run under the source with sampled and mean actions, through
    ``where``, into ``<out_root>/<experiment>/<experiment>.csv``. ``filters``: choice key (one
    of :data:`CHOICE_KEYS`) -> the values of the runs to evaluate; ``source``, ``episodes`` (per
    action mode) and ``out_root``: empty or None: the preset's. Returns the exit status: 1 if a
    run failed, else 0."""
    from joblib import delayed

    for key in filters:
        if key not in CHOICE_KEYS:
            raise ConfigError(f"{experiment} evaluates trained runs; {key}= is not an "
                              f"option; allowed filters: {', '.join(CHOICE_KEYS)}")  # fmt: skip
    root = runs_root(preset, out_root)
    source = source or str(preset.get("source", ""))
    src = Path(source) if "/" in source or not source else root / source
    if not source or not src.is_dir():
        raise ConfigError(f"no trained runs at {src}; train them first (or give source=<dir>)")
    episodes = episodes if episodes is not None else int(preset.get("episodes", 16))
    out = root / experiment
    items = []
    for summary_path in sorted(src.rglob("summary.json")):
        run_dir = summary_path.parent
        if not (run_dir / "checkpoint.pt").exists():
            continue
        choices = json.loads(summary_path.read_text()).get("choices", {})
        if any(str(choices.get(k)) not in vs for k, vs in filters.items()):
            continue
        name = str(run_dir.relative_to(src))
        items.append((name, run_dir.resolve(), out / "evals" / name / "eval.json"))
    if dry_run:
        for name, _, _ in items:
            print(name)
        print(f"[{experiment}] {len(items)} runs from {src}")
        return 0
    todo = [delayed(evaluate_one)(str(d), episodes, str(p), n) for n, d, p in items
            if not p.exists()]  # fmt: skip
    statuses = run_tasks(experiment, todo, len(items), where)
    rows = []
    for name, _, path in items:
        if not path.exists():
            continue
        e = json.loads(path.read_text())
        for mode in ("sampled", "mean_action"):
            row = {"run": name, **e.get("choices", {}), "mode": mode, "episodes": e.get("episodes")}
            rows.append({**row, **_metrics("", e.get(mode, {}))})
    table = out / f"{experiment}.csv"
    _write_csv(table, rows)
    failed = [r for r in statuses if r["status"] != "done"]
    print(f"[{experiment}] {len(rows) // 2}/{len(items)} runs evaluated; table {table}")
    for r in failed:
        print(f"failed: {r['name']}: {r['error']}")
    return 1 if failed else 0
