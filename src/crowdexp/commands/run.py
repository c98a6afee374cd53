"""``crowdexp run experiment=<preset>``: the study presets of SPEC section 9 through joblib
(presets, grids and runs: :mod:`crowdexp.experiments.study`)."""

from __future__ import annotations

from dataclasses import dataclass

from crowdexp.errors import check_choice
from crowdexp.experiments.study import (
    BACKENDS,
    Backend,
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
    backend: str = param("loky", "joblib backend: loky (local processes) | threading | dask")
    scheduler: str = param("", "dask scheduler address (tcp://host:8786); empty: a local cluster")
    n_jobs: int = param(
        -1,
        "parallel runs for loky/threading (-1: one per core); dask: its workers",
        **N_JOBS,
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
    where = Backend(opts.backend, opts.scheduler, opts.n_jobs)
    if preset.get("kind", "train") == "evaluate":
        return run_evaluate(preset, rest, experiment=opts.experiment, where=where,
                            out_root=opts.out_root, source=opts.source, episodes=opts.episodes,
                            dry_run=opts.dry_run)  # fmt: skip
    return run_train(preset, rest, experiment=opts.experiment, where=where, grids=opts.grids,
                     seeds=opts.seeds, seed=opts.seed, hparams=opts.hparams,
                     out_root=opts.out_root, results=opts.results,
                     dry_run=opts.dry_run)  # fmt: skip
