"""``crowdexp run experiment=<preset>``: the study presets of SPEC section 9 through joblib
(presets, grids and runs: :mod:`crowdexp.experiments.study`).

Here, at the command line, a preset's override text (its ``overrides`` and axes), the command
line's run overrides and the best hyperparameters of a sweep are read into a typed
:class:`~crowdexp.experiments.study.Study` with one base config (:func:`read_study`); the study
derives every run from them with :func:`crowdexp.config.with_values`.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

from crowdexp.config import RunConfig, Setting
from crowdexp.errors import ConfigError, check_choice, threads_refused
from crowdexp.experiments.slurm import SlurmJobs
from crowdexp.experiments.study import (
    BACKENDS,
    Backend,
    Grid,
    Study,
    hparams_dir,
    load_preset,
    run_evaluate,
    run_train,
    runs_root,
)
from crowdexp.params import N_JOBS, SEED, param


@dataclass
class StudyOptions:
    """Options of ``crowdexp run``; every other ``key=value`` is a run override (of every run),
    or restricts an axis of the preset's grids."""

    experiment: str = param("", "preset: conf/experiment/<name>.yaml")
    grids: list[str] = param(factory=list, doc="grids of the preset to run; empty: all")
    seeds: int | None = param(None, "seeds per grid cell; null: the preset's", ge=1, le=10_000)
    seed: int = param(0, "first seed", **SEED)
    hparams: str = param("", "sweep directory (best/*.yaml); reference: none; empty: the preset's")
    backend: str = param(
        "loky", "joblib backend: loky (local processes) | threading | dask | slurm (SLURM jobs)"
    )
    scheduler: str = param("", "dask scheduler address (tcp://host:8786); empty: a local cluster")
    n_jobs: int = param(
        -1,
        "parallel runs for loky/threading (-1: one per core); dask: its workers; slurm: SLURM "
        "jobs (-1: one per run to run, at most 64)",
        **N_JOBS,
    )
    slurm_partition: str = param("", "backend=slurm: the partition; empty: the default one")
    slurm_cores: int = param(
        1, "backend=slurm: cores of each job, one run at a time on each", ge=1, le=1024
    )
    slurm_memory: str = param("4GB", "backend=slurm: memory of each job")
    slurm_walltime: str = param("24:00:00", "backend=slurm: time limit of each job")
    slurm_extra: list[str] = param(
        factory=list, doc="backend=slurm: more sbatch options, e.g. [--account=me,--qos=long]"
    )
    out_root: str = param("", "empty: the preset's")
    dry_run: bool = param(False, "list the runs without running them")
    episodes: int | None = param(
        None, "evaluate presets: episodes per action mode; null: the preset's", ge=1, le=10_000
    )
    source: str = param("", "evaluate presets: trained runs to evaluate; empty: the preset's")
    results: str = param(
        "", "train presets: the tables of finished runs; empty: the preset's (if any)"
    )

    def validate(self) -> None:
        check_choice("backend", self.backend, BACKENDS)
        if self.backend == "threading" and self.n_jobs != 1:
            raise ConfigError(threads_refused(f"backend=threading with n_jobs={self.n_jobs}"))
        if self.results:  # the tables' directory: a plain file there is not one
            from crowdexp.paths import check_writable_dir

            check_writable_dir("results", self.results)


def run_main(args: list[str]) -> int:
    """``crowdexp run experiment=<preset> [grids=[...]] [seeds=N] [backend=dask ...]
    [run overrides]``."""
    from crowdexp.command_options import parse_command, split_run_overrides
    from crowdexp.paths import check_writable_dir

    own, rest = split_run_overrides(StudyOptions, args)
    opts = parse_command(StudyOptions, own, "run")
    preset = load_preset(opts.experiment)
    check_writable_dir("out_root", runs_root(preset, opts.out_root))
    where = Backend(opts.backend, opts.scheduler, opts.n_jobs, slurm_jobs(opts, preset))
    if preset.get("kind", "train") == "evaluate":
        return run_evaluate(preset, read_filters(rest), experiment=opts.experiment, where=where,
                            out_root=opts.out_root, source=opts.source, episodes=opts.episodes,
                            dry_run=opts.dry_run)  # fmt: skip
    study = read_study(preset, opts.experiment, rest, grids=opts.grids, hparams=opts.hparams)
    return run_train(preset, study, where=where, seeds=opts.seeds, seed=opts.seed,
                     out_root=opts.out_root, results=opts.results,
                     dry_run=opts.dry_run)  # fmt: skip


def slurm_jobs(opts: StudyOptions, preset: dict) -> SlurmJobs | None:
    """The SLURM jobs of ``backend=slurm`` (logs in ``<out_root>/<experiment>/slurm-logs``)."""
    if opts.backend != "slurm":
        return None
    logs = runs_root(preset, opts.out_root) / opts.experiment / "slurm-logs"
    return SlurmJobs(opts.slurm_partition, opts.slurm_cores, opts.slurm_memory,
                     opts.slurm_walltime, tuple(opts.slurm_extra), str(logs))  # fmt: skip


# ------------------------------------------------------------------------- reading a preset
def read_study(preset: dict, experiment: str, run_overrides: list[str], *,
               grids: list[str] | None = None, hparams: str = "") -> Study:  # fmt: skip
    """A train preset (:func:`~crowdexp.experiments.study.load_preset` of ``experiment``) and
    the command line's run overrides as a typed Study: the base config (``crowdexp train``'s
    defaults, composed here), the chosen ``grids`` (None or empty: all), an override of an axis
    key restricts or replaces that axis (``dynamics=polar_vel,cart_vel``), any other one is a
    setting of every run; ``hparams``: a sweep directory, ``reference``, or empty (the
    preset's). A ``tuned: true`` preset's study knows the pairs whose best is the reference
    trial (:func:`crowdexp.experiments.sweep.export.reference_pairs`)."""
    from crowdexp.compose import axis_settings, compose_run, setting
    from crowdexp.experiments.sweep.export import read_best as records
    from crowdexp.experiments.sweep.export import reference_pairs

    chosen = read_grids(preset, grids)
    axis_keys = {key for g in chosen for key in g.axes}
    axes, run = {}, []
    for o in run_overrides:
        if o.split("=", 1)[0].lstrip("+") in axis_keys:
            key, values = axis_settings(o)
            axes[key] = tuple(values)
        else:
            run.append(setting(o))
    sweep = hparams_dir(preset, hparams)
    base = compose_run([])
    best = read_best(sweep, base) if sweep else None
    reference = frozenset(reference_pairs(records(sweep))) if sweep else frozenset()
    return Study(experiment, base, chosen, tuple(run), axes, best, sweep,
                 int(preset.get("seeds", 1)), bool(preset.get("tuned")),
                 reference)  # fmt: skip


def read_grids(preset: dict, chosen: list[str] | None = None) -> tuple[Grid, ...]:
    """The preset's grids (``chosen``: those, in that order; None or empty: all) as typed
    grids: the preset's and each grid's ``overrides``, and each axis value, read as the command
    line reads ``key=value``."""
    from crowdexp.compose import setting, settings

    grids = {str(k): dict(v or {}) for k, v in (preset.get("grids") or {}).items()}
    for g in chosen or []:
        if g not in grids:
            raise ConfigError(f"grids={g!r} is not known; allowed values: {', '.join(grids)}")
    common = settings([str(o) for o in preset.get("overrides") or []])
    out = []
    for name in chosen or list(grids):
        grid = grids[name]
        own = settings([str(o) for o in grid.get("overrides") or []])
        axes = {str(k): tuple(setting(f"{k}={v}") for v in values)
                for k, values in (grid.get("axes") or {}).items()}  # fmt: skip
        seeds = int(grid["seeds"]) if "seeds" in grid else None
        out.append(Grid(name, (*common, *own), axes, seeds))
    return tuple(out)


def read_best(sweep_dir: Path, base: RunConfig) -> dict[str, tuple[Setting, ...]]:
    """The best hyperparameters of each pair of a sweep directory as settings
    (:func:`best_settings` of each ``best/<dynamics>-<frame>.yaml``), each file checked on its
    own before any run uses it: its name a known pair (and its ``pair:`` the same), its keys
    hyperparameters (none the study sets itself), its values within their contracts on
    ``base``. A file that fails is one line naming it."""
    from crowdexp.config import group_names, values_of, with_values
    from crowdexp.experiments.sweep.export import read_best as records
    from crowdexp.experiments.sweep.space import FORBIDDEN

    pairs = [f"{d}-{f}" for d in group_names("dynamics") for f in group_names("frame")]
    out = {}
    for pair, record in records(sweep_dir).items():
        where = f"hparams={sweep_dir}: best/{pair}.yaml"
        try:
            if not isinstance(record, dict) or not isinstance(record.get("values") or {}, dict) \
                    or not isinstance(record.get("overrides") or [], list):  # fmt: skip
                raise ConfigError(
                    "is not a best file; allowed: a mapping with pair:, values: {key: value} "
                    "and overrides: [key=value, ...] (crowdexp sweep writes them)"
                )
            if pair not in pairs or record.get("pair", pair) != pair:
                raise ConfigError(
                    f"names the pair {record.get('pair', pair)!r}; allowed: a file "
                    f"<dynamics>-<frame>.yaml of its own pair ({', '.join(pairs)})"
                )
            settings = best_settings(record)
            study_keys = [s.key for s in settings if s.key.split(".")[0] in (*FORBIDDEN, "seed")]
            if study_keys:
                raise ConfigError(
                    f"sets {study_keys[0]}, which the study sets itself; allowed: hyperparameters "
                    "(ppo.*, model.*, ...)"
                )
            with_values(base, values_of(settings))
        except ConfigError as e:
            raise ConfigError(f"{where}: {e}") from None
        out[pair] = settings
    return out


def best_settings(record: dict) -> tuple[Setting, ...]:
    """The settings of one ``best/<pair>.yaml`` record: its typed ``values`` where it has them,
    else (a file of before typed values) its ``overrides`` read as the command line reads
    them. The one reader of a best file's override text."""
    from crowdexp.compose import settings

    if record.get("values") is not None:
        return tuple(Setting.of(str(k), v) for k, v in record["values"].items())
    return tuple(settings([str(o) for o in record.get("overrides") or []]))


def read_filters(run_overrides: list[str]) -> dict[str, set[str]]:
    """The filters of an evaluate preset (``dynamics=polar_vel,cart_vel``): key -> values."""
    from crowdexp.compose import axis_settings

    filters = {}
    for o in run_overrides:
        key, values = axis_settings(o)
        filters[key] = {s.text for s in values}
    return filters
