"""``crowdexp sweep``: its options, how a command line is read, and the entry point (the sweep
itself: :mod:`crowdexp.experiments.sweep`).

A command line holds three kinds of ``key=value`` arguments, all in Hydra's override grammar:

- sweep options, the fields of :class:`SweepOptions`, parsed by :func:`crowdexp.compose.
  parse_options` (``pairs=[polar_vel:egocentric,cart_vel:*]`` or today's comma string
  ``pairs=polar_vel:egocentric,cart_vel:*``; ``storage=``, ``dir=`` and ``space=`` are taken
  literally, so URLs and paths need no quoting);
- ``space.<name>...`` options of the search space (:mod:`crowdexp.experiments.sweep.space`);
- ``pruner.<param>=<value>`` options of the pruner (:mod:`crowdexp.experiments.sweep.pruning`);
- everything else: run overrides passed through to every trial (``ppo.epochs=1``,
  ``scenario=circle6``), checked by composing one trial's config before anything is written.
"""

from __future__ import annotations

import dataclasses
import multiprocessing
import re
from dataclasses import dataclass
from pathlib import Path

from crowdexp.errors import ConfigError
from crowdexp.experiments.sweep import pruning
from crowdexp.experiments.sweep.checks import check_run_overrides, check_trial, parse_pairs
from crowdexp.experiments.sweep.export import export
from crowdexp.experiments.sweep.space import Space, build_space, space_path
from crowdexp.experiments.sweep.storage import open_storage, storage_label
from crowdexp.experiments.sweep.worker import SweepSettings, Worker, _worker_process
from crowdexp.params import SEED, check_name, param
from crowdexp.paths import check_writable_dir

HELP = """\
Hyperparameter search of SPEC section 9.1: one Optuna study per (dynamics, frame) pair, each
trial one training run on circle12_r4 (agent perception, default reward); objective: the mean
episode reward over the last 5% of training iterations.

  crowdexp sweep pairs=polar_vel:egocentric,cart_vel:absolute trials=3 ppo.iterations=3
  crowdexp sweep storage=postgresql://user@dbhost/crowdexp n_workers=8 worker=0

Search space: conf/sweep/<space>.yaml (space=spec is SPEC 9.1), or space=my_space.yaml;
change it here with space.<name>=[low,high] (range), space.<name>=[a,b] (choices),
space.<name>=<value> (fixed), space.<name>.<field>=<value>, ~space.<name> (not searched),
'+space.<name>={key:ppo.vf_coef,kind:float,low:0.1,high:1.0}' (quoted: a shell
expands {a,b}).
Pruning (default none: every trial runs to the end, as SPEC 9.1): pruner=median or
pruner=hyperband stops hopeless trials early (Optuna's MedianPruner, HyperbandPruner) on the
running objective reported after each iteration; their options, Optuna's names:
pruner.n_startup_trials=5, pruner.n_warmup_steps=0, pruner.interval_steps=1,
pruner.n_min_trials=1 (median); pruner.min_resource=1, pruner.max_resource=<ppo.iterations>,
pruner.reduction_factor=3, pruner.bootstrap_count=0 (hyperband); steps are iterations done.
Every other key=value is a run override of every trial (ppo.epochs=1 pins a searched key).
At the end: <dir>/top5.csv, <dir>/trials.csv and <dir>/best/<dynamics>-<frame>.yaml."""

LITERAL = ("storage", "dir", "space", "pruner")  # strings taken as typed (URLs, paths, none)


@dataclass
class SweepOptions:
    """Options of ``crowdexp sweep``; every other ``key=value`` is a run override."""

    pairs: list[str] = param(factory=lambda: ["all"], doc="[dynamics:frame,...] or all")
    space: str = param("spec", "search space: conf/sweep/<space>.yaml, or a YAML file path")
    trials: int = param(150, "trial cap per study", ge=0, le=1_000_000)
    storage: str = param("", "Optuna storage URL or journal file path; empty: <dir>/journal.log")
    dir: str = param("", "sweep directory; empty: outputs/sweeps/<name>")
    name: str = param("default", "sweep name; studies are <name>/<dynamics>-<frame>")
    sampler_seed: int = param(
        0, "TPE seed, mixed with the worker and the study's trial count", **SEED
    )
    n_workers: int = param(
        1, "worker processes started here, each running trials until the caps", ge=1, le=1024
    )
    worker: int = param(
        -1,
        "index of the first worker here (seed, first pair); -1: host and pid",
        ge=0,
        le=1_000_000,
        also=(-1,),
    )
    heartbeat: float = param(60.0, "seconds between heartbeats of a running trial", gt=0, le=86_400)
    stale_after: float = param(
        600.0, "a RUNNING trial without a heartbeat this long has died", gt=0
    )
    export_only: bool = param(False, "only export top5.csv and best/ from the storage")
    pruner: str = param("none", "none | median | hyperband (options: pruner.<param>=, see above)")
    pruner_params: dict[str, int] = param(factory=dict, doc="set as pruner.<param>=")

    def sweep_dir(self) -> Path:
        return Path(self.dir or f"outputs/sweeps/{self.name}").resolve()

    def pair_list(self) -> list[tuple[str, str]]:
        return parse_pairs(self.pairs)

    def settings(self) -> SweepSettings:
        """What the workers need of these options (the directory and the pairs resolved)."""
        return SweepSettings(
            name=self.name, dir=self.sweep_dir(), storage=self.storage, pairs=self.pair_list(),
            trials=self.trials, sampler_seed=self.sampler_seed, worker=self.worker,
            heartbeat=self.heartbeat, stale_after=self.stale_after, pruner=self.pruner,
            pruner_params=dict(self.pruner_params),
        )  # fmt: skip

    def validate(self) -> None:
        """One-line ConfigError on a bad option (called by ``parse_options``)."""
        check_name("name", self.name)
        check_writable_dir("dir", self.sweep_dir())
        if self.stale_after <= 2 * self.heartbeat:
            raise ConfigError(
                f"stale_after={self.stale_after:g} is too short; allowed: more than 2 x "
                f"heartbeat (> {2 * self.heartbeat:g} s)"
            )
        self.pair_list()
        space_path(self.space)
        pruning.check_params(self.pruner, self.pruner_params)


# --------------------------------------------------------------------------------------- parsing
def _quote(text: str) -> str:
    """``text`` as one quoted Hydra string, taken literally."""
    text = re.sub(r"(\\+)(?='|$)", lambda m: m.group(1) * 2, text)
    return "'" + text.replace("'", "\\'") + "'"


def _unquote(text: str) -> str:
    if len(text) >= 2 and text[0] == text[-1] and text[0] in "'\"":
        return text[1:-1]
    return text


def _option_arg(arg: str, key: str) -> str:
    """One option argument as ``parse_options`` reads it: literal paths and URLs quoted, a
    comma string of pairs as a list."""
    if "=" not in arg:
        return arg  # ~key
    head, text = arg.split("=", 1)
    if key in LITERAL and text and _unquote(text) == text:
        return f"{head}={_quote(text)}"
    if key == "pairs" and not text.strip().startswith("["):
        items = [s.strip() for s in _unquote(text.strip()).split(",") if s.strip()]
        return f"{head}=[{','.join(_quote(s) for s in items)}]"
    return arg


def parse(args: list[str]) -> tuple[SweepOptions, Space, list[str]]:
    """A sweep command line -> (options, search space, run overrides), all checked."""
    from crowdexp.compose import parse_options

    names = [f.name for f in dataclasses.fields(SweepOptions)]
    option_args, space_args, pruner_args, run_args = [], [], [], []
    for a in args:
        if "=" not in a and not a.startswith("~"):
            raise ConfigError(
                f"argument {a!r} is not of the form key=value; allowed keys: {', '.join(names)}, "
                "space.<name>, pruner.<param> and run overrides"
            )
        key = a.split("=", 1)[0].lstrip("+~")
        if key in names:
            option_args.append(_option_arg(a, key))
        elif key.startswith("space."):
            space_args.append(a)
        elif key.startswith("pruner."):
            pruner_args.append(a)
        else:
            run_args.append(a)
    opts = parse_options(SweepOptions, option_args, "sweep")
    if pruner_args:
        opts.pruner_params = {
            **opts.pruner_params,
            **pruning.parse_params(opts.pruner, pruner_args),
        }
    space, rest = build_space(space_args, check_run_overrides(run_args), opts.space)
    check_trial(opts.pair_list()[0], space, rest, opts.pruner, opts.pruner_params)
    return opts, space, rest


# ----------------------------------------------------------------------------------------- entry
def sweep_main(args: list[str]) -> int:
    """``crowdexp sweep [pairs=...] [trials=N] [storage=URL] [space=NAME] [overrides...]``;
    ``--help`` prints the options."""
    import optuna

    if "-h" in args or "--help" in args:
        from crowdexp.compose import options_help

        print(options_help(SweepOptions, "sweep", HELP))
        return 0
    optuna.logging.set_verbosity(optuna.logging.WARNING)

    opts, space, overrides = parse(args)  # composes one trial: nothing is written on bad input
    storage = open_storage(opts.storage, opts.sweep_dir())  # fails fast, one line
    pairs = opts.pair_list()
    if not opts.export_only and opts.trials > 0:
        settings = opts.settings()
        worker = Worker(settings, space, overrides)
        for pair in pairs:  # fail fast on a study started with other overrides or space
            worker.open_study(storage, pair)
        print(f"sweep {opts.name}: {len(pairs)} studies x {opts.trials} trials, storage "
              f"{storage_label(opts.storage) or opts.sweep_dir() / 'journal.log'}, "
              f"{opts.n_workers} worker(s) here", flush=True)  # fmt: skip
        if opts.n_workers == 1:
            worker.run()
        else:
            ctx = multiprocessing.get_context("spawn")
            procs = [ctx.Process(target=_worker_process, args=(settings, space, overrides, k))
                     for k in range(opts.n_workers)]  # fmt: skip
            for p in procs:
                p.start()
            try:
                for p in procs:
                    p.join()
            except KeyboardInterrupt:
                for p in procs:
                    p.join()
                raise
            bad = [p.exitcode for p in procs if p.exitcode != 0]
            if bad:
                print(f"error: {len(bad)} worker(s) failed (exit codes {bad})", flush=True)
                return 1
    table, best = export(storage, opts.sweep_dir(), opts.name)
    print(f"top trials: {table}; best hyperparameters: {len(best)} file(s) in {table.parent}/best")
    return 0
