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

The text is read here only: the space gets typed edits and settings (:func:`read_space`), each
pair's config is composed here once (:func:`pair_bases`), and the workers derive every trial's
config from it with :func:`crowdexp.config.with_values`.
"""

from __future__ import annotations

import dataclasses
import multiprocessing
import re
import signal
from dataclasses import dataclass
from pathlib import Path

from crowdexp.config import RunConfig
from crowdexp.errors import ConfigError, first_lines
from crowdexp.experiments.sweep import campaign, pruning
from crowdexp.experiments.sweep.checks import check_trial, parse_pairs
from crowdexp.experiments.sweep.export import export
from crowdexp.experiments.sweep.space import (
    DEFAULT,
    FORBIDDEN,
    Edit,
    Space,
    build_space,
    space_path,
)
from crowdexp.experiments.sweep.storage import open_storage, storage_label
from crowdexp.experiments.sweep.worker import (
    SweepSettings,
    Worker,
    announce_resumes,
    trial_overrides,
    worker_process,
)
from crowdexp.params import SEED, check_name, param, parse_number
from crowdexp.paths import check_writable_dir
from crowdexp.runs.identity import RUNTIME_KEYS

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

ENQUEUE = ("none", "reference")
LITERAL = (
    "storage",
    "dir",
    "space",
    "pruner",
    "results",
    "preset",
)  # strings taken as typed (URLs, paths, none)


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
    enqueue: str = param(
        "none",
        "reference: trial 0 of every empty study is the reference hyperparameters",
        choices=ENQUEUE,
    )
    results: str = param(
        "",
        "committed tables rewritten after every trial, and a fresh storage rebuilt from "
        "them (a campaign); empty: none",
    )
    preset: str = param(
        "",
        "sweep preset: conf/sweep_preset/<preset>.yaml or a YAML file (options and run "
        "overrides; the command line wins)",
    )
    slurm_array: int = param(
        0,
        "submit this many workers as one SLURM job array (worker=<worker>+task id, one process "
        "each) instead of running here; storage: a database (or journal) all nodes reach",
        ge=0,
        le=100_000,
    )
    slurm_partition: str = param("", "slurm_array: the partition; empty: the default one")
    slurm_cpus: int = param(1, "slurm_array: cores of each worker's job", ge=1, le=1024)
    slurm_memory: str = param("4G", "slurm_array: memory of each worker's job (sbatch --mem)")
    slurm_time: str = param("24:00:00", "slurm_array: time limit of each worker (sbatch --time)")
    slurm_extra: list[str] = param(
        factory=list, doc="slurm_array: more sbatch options, e.g. [--account=me,--qos=long]"
    )
    slurm_submit: bool = param(
        True, "slurm_array: submit the script (false: write <dir>/slurm/sweep.sbatch only)"
    )

    def results_dir(self) -> Path | None:
        return Path(self.results).resolve() if self.results else None

    def sweep_dir(self) -> Path:
        return Path(self.dir or f"outputs/sweeps/{self.name}").resolve()

    def pair_list(self) -> list[tuple[str, str]]:
        return parse_pairs(self.pairs)

    def settings(self, overrides: list[str] | tuple[str, ...] = ()) -> SweepSettings:
        """What the workers need of these options (the directory and the pairs resolved) and
        of the run ``overrides`` (their text, for the records)."""
        runtime = tuple(f"{k}=" for k in RUNTIME_KEYS)
        return SweepSettings(
            name=self.name, dir=self.sweep_dir(), storage=self.storage, pairs=self.pair_list(),
            trials=self.trials, sampler_seed=self.sampler_seed, worker=self.worker,
            heartbeat=self.heartbeat, stale_after=self.stale_after, pruner=self.pruner,
            pruner_params=dict(self.pruner_params), enqueue=self.enqueue,
            results=self.results_dir(), overrides=tuple(overrides),
            recorded=tuple(o for o in overrides if not o.startswith(runtime)),
        )  # fmt: skip

    def validate(self) -> None:
        """One-line ConfigError on a bad option (called by ``parse_options``)."""
        check_name("name", self.name)
        check_writable_dir("dir", self.sweep_dir())
        if self.results:
            check_writable_dir("results", self.results_dir())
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


def _arg_key(arg: str) -> str:
    return arg.split("=", 1)[0].lstrip("+~")


def preset_args(preset: str) -> list[str]:
    """A sweep preset as command-line arguments: ``conf/sweep_preset/<preset>.yaml`` (or a YAML
    file path) maps sweep options to values (``pruner_params`` to a mapping, ``space`` entries
    under ``space_options``) and lists run overrides under ``overrides``."""
    import yaml

    from crowdexp.paths import conf_dir

    names = {f.name for f in dataclasses.fields(SweepOptions)} - {"preset"}
    folder = conf_dir() / "sweep_preset"
    path = Path(preset) if preset.endswith((".yaml", ".yml")) else folder / f"{preset}.yaml"
    if not path.is_file():
        known = sorted(p.stem for p in folder.glob("*.yaml"))
        raise ConfigError(
            f"preset={preset!r} is not a preset; allowed values: {', '.join(known)}, or a YAML "
            "file path"
        )
    try:
        data = yaml.safe_load(path.read_text()) or {}
    except (OSError, yaml.YAMLError) as e:
        raise ConfigError(
            f"preset={preset!r}: {path.name} cannot be read: {first_lines(e, 1)}"
        ) from None
    if not isinstance(data, dict):
        raise ConfigError(f"preset={preset!r}: {path.name} is not a mapping of sweep options")
    out: list[str] = []
    for key, value in data.items():
        if key == "overrides" and isinstance(value, list):
            out += [str(o) for o in value]
        elif key == "pruner_params" and isinstance(value, dict):
            out += [f"pruner.{k}={v}" for k, v in value.items()]
        elif key == "space_options" and isinstance(value, dict):
            out += [f"space.{k}={v}" for k, v in value.items()]
        elif key in names:
            text = f"[{','.join(map(str, value))}]" if isinstance(value, list) else value
            out.append(f"{key}={'true' if text is True else 'false' if text is False else text}")
        else:
            raise ConfigError(
                f"preset={preset!r}: unknown key {key!r}; allowed keys: "
                f"{', '.join(sorted(names - {'pruner_params'}))}, pruner_params, space_options, "
                "overrides"
            )
    return out


def with_preset(args: list[str]) -> list[str]:
    """``args`` after the arguments of their ``preset=`` (if any): a key typed wins."""
    presets = [a for a in args if _arg_key(a) == "preset"]
    if not presets:
        return args
    rest = [a for a in args if _arg_key(a) != "preset"]
    typed = {_arg_key(a) for a in rest}
    base = [
        a for a in preset_args(_unquote(presets[-1].split("=", 1)[1])) if _arg_key(a) not in typed
    ]
    return base + rest


def parse(args: list[str]) -> tuple[SweepOptions, Space, list[str]]:
    """A sweep command line -> (options, search space, run overrides that pin nothing), all
    checked: one trial's config is composed (:func:`check_trial`)."""
    from crowdexp.compose import parse_options

    args = with_preset(list(args))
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
        opts.pruner_params = {**opts.pruner_params, **pruner_params(opts.pruner, pruner_args)}
    space, rest = read_space(space_args, check_run_overrides(run_args), opts.space)
    (base,) = pair_bases(opts.pair_list()[:1], space, rest).values()
    check_trial(base, space, opts.pruner, opts.pruner_params)
    return opts, space, rest


def check_run_overrides(overrides: list[str]) -> list[str]:
    """Run overrides the sweep passes on: none of the keys it sets itself, Hydra's grammar."""
    from hydra.core.override_parser.overrides_parser import OverridesParser
    from hydra.errors import HydraException

    parser = OverridesParser.create()
    for o in overrides:
        key = o.split("=", 1)[0].lstrip("+~")
        if key.split(".")[0] in FORBIDDEN:
            raise ConfigError(
                f"{o}: the sweep sets {key} itself; allowed: {FORBIDDEN[key.split('.')[0]]}"
            )
        try:
            parser.parse_override(o)
        except HydraException as e:
            first = " ".join(str(e).split())[:200]
            raise ConfigError(f"override {o!r}: {first}; allowed: Hydra's key=value") from None
    return list(overrides)


def read_space(space_args: dict[str, str] | list[str], run_overrides: list[str],
               space: str = DEFAULT) -> tuple[Space, list[str]]:  # fmt: skip
    """The search space of file ``space`` after ``space.*`` options and the run overrides that
    pin a searched key (:func:`~crowdexp.experiments.sweep.space.build_space`).

    ``space_args`` are ``space.*`` overrides (``["space.lr=[1e-4,1e-3]", "~space.epochs"]``) or
    ``{name: value text}`` (``{"lr": "[1e-4,1e-3]"}``). Returns the space and the run overrides
    that pin nothing.
    """
    from crowdexp.compose import settings

    if isinstance(space_args, dict):
        space_args = [f"space.{name}={text}" for name, text in space_args.items()]
    run = settings(run_overrides)
    out, rest = build_space([space_edit(a) for a in space_args], run, space)
    return out, [o for o, s in zip(run_overrides, run, strict=True) if s in rest]


def space_edit(arg: str) -> Edit:
    """One ``space.*`` option (Hydra's grammar) as an :class:`Edit` of the space."""
    from hydra.core.override_parser.overrides_parser import OverridesParser
    from hydra.core.override_parser.types import OverrideType
    from hydra.errors import HydraException

    allowed = "[low,high], a choice list or one value"
    text = arg.split("=", 1)[1] if "=" in arg else ""
    try:
        o = OverridesParser.create().parse_override(arg)
    except HydraException as e:
        raise ConfigError(f"{arg}: {first_lines(e, 1)}; allowed: space.<name>={allowed}") from None
    name, _, part = o.key_or_group.removeprefix("space.").partition(".")
    if o.is_sweep_override():
        raise ConfigError(
            f"space.{name}={text}: a comma list is ambiguous; allowed: [a,b] ({allowed})"
        )
    actions = {OverrideType.ADD: "add", OverrideType.FORCE_ADD: "force_add",
               OverrideType.DEL: "drop"}  # fmt: skip
    action = actions.get(o.type, "set")
    return Edit(name, part, action, None if action == "drop" else o.value(), text)


def pruner_params(kind: str, args: list[str]) -> dict[str, int]:
    """``["pruner.n_startup_trials=3", ...]`` -> ``{"n_startup_trials": 3}``, checked
    (:func:`crowdexp.experiments.sweep.pruning.check_params`)."""
    params: dict[str, int] = {}
    for a in args:
        key, _, text = a.lstrip("+").partition("=")
        name = key.split(".", 1)[1]
        if a.startswith("~") or "=" not in a:
            raise ConfigError(
                f"{a}: a pruner option takes a value; allowed {pruning.allowed(kind)}"
            )
        if name in pruning.PARAMS.get(kind, {}):
            text = text.strip().strip("'\"")
            params[name] = parse_number(f"pruner.{name}", text, pruning.PARAMS[kind][name][0])
        else:
            params[name] = text  # check_params names the key and what is allowed
    pruning.check_params(kind, params)
    return params


def pair_bases(pairs: list[tuple[str, str]], space: Space,
               overrides: list[str]) -> dict[tuple[str, str], RunConfig]:  # fmt: skip
    """Each pair's trial config but the trial's hyperparameters, composed here once: the
    sweep's base, the pair, the run ``overrides`` and the keys they pin
    (:func:`~crowdexp.experiments.sweep.worker.trial_overrides`). A trial's config is
    ``with_values(base, space.hparams(...))``."""
    from crowdexp.compose import compose_run

    pinned = [s.override() for s in space.pinned]
    return {pair: compose_run(trial_overrides(pair, overrides, pinned)) for pair in pairs}


def _mark_interrupted(settings, worker, pairs, pids: set[int]) -> None:
    """After a stop: the running trials of the stopped workers FAIL (interrupted), where a
    worker's own mark did not land; read through a fresh storage, as the next command reads."""
    from crowdexp.experiments.sweep.storage import fail_trials_of, open_storage

    storage = open_storage(settings.storage, settings.dir)
    for pair in pairs:
        study = worker.open_study(storage, pair)
        for n in fail_trials_of(study, pids, "interrupted", "the worker was stopped"):
            print(f"[{study.study_name}] trial {n} failed: the worker was stopped (marked by "
                  "the sweep command)", flush=True)  # fmt: skip


def _join_workers(procs) -> int:
    """Wait for the worker processes; a SIGTERM to this process (a scheduler's, ``kill``) is
    passed on to each of them (they mark their running trial failed, ``interrupted``, and stop)
    instead of leaving them training as orphans. Returns the signal that stopped them, or 0.
    Ctrl-C reaches the workers itself (the terminal signals the whole process group)."""
    stopped = {"signal": 0}

    def on_term(signum, frame):
        stopped["signal"] = signum
        for p in procs:
            if p.is_alive():
                p.terminate()

    previous = signal.signal(signal.SIGTERM, on_term)
    try:
        for p in procs:
            try:
                p.join()
            except KeyboardInterrupt:
                for q in procs:
                    q.join()
                raise
    finally:
        signal.signal(signal.SIGTERM, previous)
    return stopped["signal"]


def submit_array(args: list[str], opts: SweepOptions) -> int:
    """``slurm_array=N``: write ``<dir>/slurm/sweep.sbatch`` (N workers as one job array,
    :func:`crowdexp.commands.cluster.sweep_array_script`) and submit it unless
    ``slurm_submit=false``."""
    from crowdexp.commands.cluster import submit, sweep_array_script
    from crowdexp.fileio import write_text

    if not opts.storage:
        print(f"note: the journal {opts.sweep_dir() / 'journal.log'} is the storage: every node "
              "must see it on a shared file system (or give storage=postgresql://...)",
              flush=True)  # fmt: skip
    folder = opts.sweep_dir() / "slurm"
    folder.mkdir(parents=True, exist_ok=True)
    script = write_text(folder / "sweep.sbatch", sweep_array_script(
        args, name=opts.name, sweep_dir=opts.sweep_dir(), workers=opts.slurm_array,
        first=max(opts.worker, 0), partition=opts.slurm_partition, memory=opts.slurm_memory,
        time=opts.slurm_time, cpus=opts.slurm_cpus, extra=tuple(opts.slurm_extra),
    ))  # fmt: skip
    if not opts.slurm_submit:
        print(f"sweep {opts.name}: wrote {script}; submit it with: sbatch {script}", flush=True)
        return 0
    job = submit(script)
    print(f"sweep {opts.name}: submitted job array {job} ({opts.slurm_array} workers): "
          f"{script}; logs {folder}/{job}_<task>.out; the same command submits more workers, "
          "which continue the studies", flush=True)  # fmt: skip
    return 0


# ----------------------------------------------------------------------------------------- entry
def sweep_main(args: list[str]) -> int:
    """``crowdexp sweep [pairs=...] [trials=N] [storage=URL] [space=NAME] [overrides...]``;
    ``--help`` prints the options."""
    import optuna

    optuna.logging.set_verbosity(optuna.logging.WARNING)

    opts, space, overrides = parse(args)  # composes one trial: nothing is written on bad input
    storage = open_storage(opts.storage, opts.sweep_dir())  # fails fast, one line
    pairs = opts.pair_list()
    if not opts.export_only and opts.trials > 0:
        settings = opts.settings(overrides)
        bases = pair_bases(pairs, space, overrides)  # each pair's config, composed once
        worker = Worker(settings, space, bases)
        if settings.results is not None:  # a campaign: a fresh storage rebuilt from its tables
            added = campaign.restore(storage, opts.name, pairs, settings.results, space,
                                     worker.record(), settings.dir)  # fmt: skip
            for key, n in added.items():
                print(f"sweep {opts.name}: {key}: {n} trial(s) restored from "
                      f"{settings.results / campaign.TRIALS}", flush=True)  # fmt: skip
        for pair in pairs:  # fail fast on a study started with other overrides or space
            study = worker.open_study(storage, pair)
            # first: a stopped reference trial resumes as the reference (enqueues no other)
            announce_resumes(study, opts.trials)
            if opts.enqueue == "reference" and campaign.enqueue_reference(
                study, worker.reference_point(pair)
            ):
                print(f"sweep {opts.name}: {pair[0]}-{pair[1]}: the reference hyperparameters "
                      "enqueued", flush=True)  # fmt: skip
        worker.save_results(storage)
        print(f"sweep {opts.name}: {len(pairs)} studies x {opts.trials} trials, storage "
              f"{storage_label(opts.storage) or opts.sweep_dir() / 'journal.log'}, "
              f"{opts.n_workers} worker(s) here", flush=True)  # fmt: skip
        if opts.slurm_array:
            return submit_array(args, opts)
        if opts.n_workers == 1:
            worker.run()
        else:
            ctx = multiprocessing.get_context("spawn")
            procs = [ctx.Process(target=worker_process, args=(settings, space, bases, k))
                     for k in range(opts.n_workers)]  # fmt: skip
            for p in procs:
                p.start()
            stopped = _join_workers(procs)
            if stopped:
                _mark_interrupted(settings, worker, pairs, {p.pid for p in procs})
                print(f"sweep {opts.name}: stopped by signal {stopped}: the workers marked their "
                      "running trials failed (interrupted); the same command continues",
                      flush=True)  # fmt: skip
                return 128 + stopped
            bad = [p.exitcode for p in procs if p.exitcode != 0]
            if bad:
                print(f"error: {len(bad)} worker(s) failed (exit codes {bad})", flush=True)
                return 1
    table, best = export(storage, opts.sweep_dir(), opts.name)
    print(f"top trials: {table}; best hyperparameters: {len(best)} file(s) in {table.parent}/best")
    return 0
