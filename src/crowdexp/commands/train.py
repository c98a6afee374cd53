"""``crowdexp train`` as a Hydra application.

Hydra's own command line: ``--help`` (groups, options and main keys), ``--cfg job`` (the composed
config, nothing run), ``-m``/``--multirun`` with comma lists (jobs through Hydra's joblib
launcher, ``n_jobs`` at a time, into ``hydra.sweep.dir``), ``hydra.run.dir=...`` (a single run's
directory), ``--config-dir DIR`` (a user's own config groups, e.g. ``DIR/scenario/mine.yaml``).
Each run directory keeps Hydra's ``.hydra/`` (config, overrides).

Run directories (documented in the README): ``hydra.run.dir`` defaults to
:func:`crowdexp.runs.identity.run_directory`,
``<out_root>/<scenario>/<perception>-<frame>-<dynamics>/seed<k>-<fingerprint>``, and a
multirun job's subdirectory to the same path below ``hydra.sweep.dir`` (default ``out_root``):
runs of different configs never share a directory.

Before Hydra starts, every job's config and run directory are checked with the one-line errors
of :mod:`crowdexp.compose` (exit status 2): nothing is written for a command that would fail.

Compositions: the precheck composes each job once (Hydra's compose API) and converts it once
into a validated RunConfig. Hydra then composes on its own, as it writes ``.hydra/`` and names
the output directory: ``hydra.main`` twice per command (to read the mode, then for the run or the
sweep) and, in a multirun, each job twice more (the basic sweeper checks the batch, the launcher
composes the job). Hydra's config is not converted again: the run-directory resolvers and the
task look the precheck's RunConfig up by the job's values (a content key, so that no checked
RunConfig serves a job of other values); a job whose values no precheck composed (a user
sweeper's, one past MAX_CHECKED_JOBS) is converted once, then validated (tests/test_cli.py
counts all of this).
"""

from __future__ import annotations

import contextlib
import dataclasses
import itertools
import json
import sys
import time
from pathlib import Path
from typing import TYPE_CHECKING

from crowdexp.errors import ConfigError, TrainingDiverged, WriteFailed, threads_refused

if TYPE_CHECKING:
    from crowdexp.config import RunConfig

FLAGS_WITH_VALUE = ("--cfg", "-c", "--package", "-p", "--config-path", "-cp", "--config-name",
                    "-cn", "--config-dir", "-cd", "--experimental-rerun")  # fmt: skip
MAX_CHECKED_JOBS = 256


def split_argv(argv: list[str]) -> tuple[list[str], list[str], dict]:
    """(Hydra flags, overrides, facts) of a ``crowdexp train`` command line."""
    flags, overrides = [], []
    facts = {"multirun": False, "config_dirs": [], "help": False, "cfg": False}
    i = 0
    while i < len(argv):
        a = argv[i]
        if a.startswith("-") and not a.startswith("--") and "=" in a and len(a) > 2:
            overrides.append(a)  # a negative-looking override such as -x=1 is still an override
        elif a.startswith("-"):
            name, eq, value = a.partition("=")
            flags.append(a)
            if name in FLAGS_WITH_VALUE and not eq:
                if i + 1 >= len(argv):
                    raise ConfigError(f"{name} needs a value")
                value = argv[i + 1]
                flags.append(value)
                i += 1
            if name in ("-m", "--multirun"):
                facts["multirun"] = True
            elif name in ("--config-dir", "-cd"):
                facts["config_dirs"].append(value)
            elif name in ("-h", "--help", "--hydra-help", "--info", "-i", "--shell-completion",
                          "-sc", "--version"):  # fmt: skip
                facts["help"] = True
            elif name in ("--cfg", "-c"):
                facts["cfg"] = True
        else:
            overrides.append(a)
        i += 1
    return flags, overrides, facts


def seeds_to_sweep(overrides: list[str], facts: dict) -> list[str]:
    """``seeds=N`` (N > 1) and ``seed=0,3,7`` become a multirun over ``seed`` (one job and one
    directory per seed), so seeded copies go through the same launcher as any sweep."""
    seeds = [o for o in overrides if o.startswith("seeds=")]
    listed = [o for o in overrides if o.startswith("seed=") and "," in o]
    n = 1
    if seeds:
        try:
            n = int(seeds[-1].split("=", 1)[1])
        except ValueError:
            return overrides  # the schema check names the bad value
    if n <= 1 and not listed:
        return overrides
    if listed:
        values = listed[-1].split("=", 1)[1].strip("[]").split(",")
        if len(set(values)) != len(values):
            raise ConfigError(
                f"{listed[-1]!r} repeats a seed (two runs would share one directory); allowed: "
                "distinct seeds"
            )
        sweep = listed[-1]
    else:
        first = [o for o in overrides if o.startswith("seed=")]
        start = first[-1].split("=", 1)[1] if first else "0"
        try:
            start_i = int(start)
        except ValueError:
            return overrides
        sweep = "seed=" + ",".join(str(start_i + k) for k in range(n))
    facts["multirun"] = True
    rest = [o for o in overrides if not o.startswith(("seed=", "seeds="))]
    return [*rest, sweep, "seeds=1"]


def job_overrides(overrides: list[str], config_dirs: tuple[str, ...] = ()) -> list[list[str]]:
    """Each multirun job's overrides (the cartesian product of the comma lists; a group's
    ``glob(...)`` expands to the group's options it matches)."""
    from hydra.core.override_parser.overrides_parser import OverridesParser
    from hydra.core.override_parser.types import Glob

    from crowdexp.compose import group_options
    from crowdexp.config import GROUPS

    parsed = OverridesParser.create().parse_overrides(overrides)
    axes = []
    for text, o in zip(overrides, parsed, strict=True):
        if not o.is_sweep_override():
            axes.append([text])
            continue
        key = text.split("=", 1)[0]
        if isinstance(o.value(), Glob):  # Hydra expands it with its config loader: not here
            group = key.lstrip("+~")
            if group not in GROUPS:
                raise ConfigError(
                    f"{text}: glob() picks options of a config group; allowed groups: "
                    f"{', '.join(GROUPS)} (for other keys, a comma list: key=a,b)"
                )
            names = group_options(group, config_dirs)
            values = o.value().filter(names)
            if not values:
                raise ConfigError(
                    f"{text} matches no {group} option; allowed values: {', '.join(names)}"
                )
        else:
            values = list(o.sweep_string_iterator())
        axes.append([f"{key}={v}" for v in values])
    return [list(job) for job in itertools.product(*axes)]


def precheck(call: TrainCall, overrides: list[str], facts: dict) -> None:
    """Compose and validate every job, and check its run directory, before Hydra starts; each
    job's RunConfig is kept in ``call`` for Hydra's run of it."""
    from crowdexp.compose import check_hydra_choices, compose, plain_values
    from crowdexp.runs.identity import run_directory
    from crowdexp.runs.train import check_start

    dirs = tuple(facts["config_dirs"])
    jobs = job_overrides(overrides, dirs) if facts["multirun"] else [overrides]
    if not facts["multirun"]:
        from crowdexp.compose import parse_overrides

        if any(o.is_sweep_override() for o in parse_overrides(overrides)):
            raise ConfigError(
                "a comma list (key=a,b) needs -m/--multirun: crowdexp train -m key=a,b"
            )
    check_hydra_choices([o for o in overrides if o.startswith("hydra/")], dirs)
    seen: dict[Path, list[str]] = {}
    for job in jobs[:MAX_CHECKED_JOBS]:
        run_overrides = [o for o in job if not o.startswith(("hydra.", "hydra/"))]
        cfg = call.checked(plain_values(compose(run_overrides, dirs)))  # once per job
        if facts["cfg"]:
            continue
        values = hydra_values(job, dirs)
        if (
            facts["multirun"]
            and cfg.n_jobs != 1
            and (
                values.get(HYDRA_THREADS[0]) == "threading"
                or values.get(HYDRA_THREADS[1]) == "threads"
            )
        ):
            raise ConfigError(
                threads_refused(f"the joblib launcher in threads, n_jobs={cfg.n_jobs}")
            )
        run_dir = _hydra_dir(values, facts["multirun"], run_directory(cfg), Path(cfg.out_root))
        if facts["multirun"] and "${" not in (values.get("hydra.sweep.dir") or ""):
            call.sweep_dir = Path(values.get("hydra.sweep.dir") or cfg.out_root)
        if run_dir is None:
            continue
        if run_dir in seen:
            raise ConfigError(
                f"jobs {seen[run_dir]} and {run_overrides} would share {run_dir}; allowed: "
                "configs that differ in what they train (or distinct seeds)"
            )
        seen[run_dir] = run_overrides
        check_start(cfg, run_dir, create=False)  # nothing is written before every job passes
        hydra_dir = _check_output_subdir(values, run_dir)  # after the run directory's own checks
        if hydra_dir is not None:
            call.hydra_dirs.append(hydra_dir)


HYDRA_PATHS = ("hydra.run.dir", "hydra.sweep.dir", "hydra.sweep.subdir", "hydra.output_subdir")
HYDRA_THREADS = ("hydra.launcher.backend", "hydra.launcher.prefer")  # the joblib launcher's


def hydra_values(job: list[str], config_dirs: tuple[str, ...]) -> dict[str, str | None]:
    """Hydra's output paths of one job as text (``HYDRA_PATHS``), wherever they are set: the
    command line (``hydra.run.dir=...``) over a preset or config tree (a ``# @package _global_``
    file of ``--config-dir``, a ``$CROWDEXP_CONF`` tree), whose values are composed with
    Hydra's own config, once, only where such a source is in play; the package's own (an
    interpolation the run-directory resolvers fill) are left out."""
    import os

    values: dict[str, str | None] = {}
    if config_dirs or os.environ.get("CROWDEXP_CONF"):
        from crowdexp.compose import hydra_settings

        tree = hydra_settings([o for o in job if not o.startswith("hydra.")], config_dirs)
        for key in (*HYDRA_PATHS, *HYDRA_THREADS):
            node = tree
            for part in key.split(".")[1:]:
                node = node.get(part) if isinstance(node, dict) else None
            if isinstance(node, str) and "${" not in node or node is None and key == HYDRA_PATHS[3]:
                values[key] = node
    values.update(
        {
            o.split("=", 1)[0]: o.split("=", 1)[1]
            for o in job
            if o.startswith((*HYDRA_PATHS, *HYDRA_THREADS))
        }
    )
    return {k: None if v in ("null", "None") else v for k, v in values.items()}


def _check_output_subdir(values: dict[str, str | None], run_dir: Path) -> Path | None:
    """``hydra.output_subdir`` (Hydra's ``.hydra/``, inside the run directory unless absolute;
    null: none) must be a directory the run can create; returns it (None: none, or one that
    only Hydra can resolve)."""
    from crowdexp.paths import check_writable_dir

    sub = values.get("hydra.output_subdir", ".hydra")
    if sub is None or "${" in sub:
        return None
    folder = run_dir / sub if sub.strip() else Path(sub)
    check_writable_dir("hydra.output_subdir", folder)
    return folder


def _hydra_dir(values: dict[str, str | None], multirun: bool, derived: Path,
               out_root: Path) -> Path | None:  # fmt: skip
    """The directory Hydra will give this job (checked: not empty, inside its sweep directory);
    None where Hydra alone can resolve it (an interpolated ``hydra.sweep.subdir``)."""
    from crowdexp.paths import check_path, check_under

    values = {k: ("" if v is None else v) for k, v in values.items() if k in HYDRA_PATHS[:3]}
    for key in ("hydra.run.dir", "hydra.sweep.dir", "hydra.sweep.subdir"):
        if key in values and "${" not in values[key]:
            check_path(key, values[key])
    if not multirun:
        return Path(values.get("hydra.run.dir", derived))
    base = Path(values.get("hydra.sweep.dir", out_root))
    if "hydra.sweep.subdir" in values:
        sub = values["hydra.sweep.subdir"]
        if Path(sub).is_absolute() or ".." in Path(sub).parts:
            raise ConfigError(
                f"hydra.sweep.subdir={sub!r} leaves hydra.sweep.dir; allowed: a relative path "
                "inside it (no '..', not absolute)"
            )
        if "${" in sub:
            return None  # a user's own subdirectory rule: Hydra resolves it per job
        return check_under("hydra.sweep.subdir", base, base / sub)
    try:
        return base / derived.relative_to(out_root)
    except ValueError:  # run_dir set: every job in the same place, refused by the check
        return derived


# ------------------------------------------------------------------------ Hydra plumbing
@dataclasses.dataclass
class TrainCall:
    """One call of :func:`train_main`: the RunConfig of each job it composed, keyed by the job's
    values (:func:`_content_key`), and its exit status. Hydra runs :meth:`task` and resolves
    :meth:`run_dir` and :meth:`run_subdir` (``conf/config.yaml``); a joblib worker process gets
    a copy of this object with them."""

    runs: dict[str, tuple[RunConfig, bool]] = dataclasses.field(default_factory=dict)
    exit_code: int = 0
    hydra_dirs: list[Path] = dataclasses.field(default_factory=list)  # each job's .hydra/
    sweep_dir: Path | None = None  # a multirun's hydra.sweep.dir (Hydra writes multirun.yaml)

    def checked(self, plain: dict) -> RunConfig:
        """The validated RunConfig of these values (converted once, then remembered)."""
        run, valid = self.run_config(plain)
        if not valid:
            run.validate()
            self.runs[_content_key(plain)] = (run, True)
        return run

    def run_config(self, plain: dict) -> tuple[RunConfig, bool]:
        """(RunConfig, validated) of a job's values: the one composed for the same values if
        there is one, else converted here (not validated) and remembered."""
        from crowdexp.config import run_config_from_dict

        key = _content_key(plain)
        if key not in self.runs:
            self.runs[key] = (run_config_from_dict(plain), False)
        return self.runs[key]

    def _derived(self, root) -> tuple[RunConfig, Path]:
        """The RunConfig of Hydra's config ``root`` (its values: ``hydra`` left out) and the run
        directory it derives."""
        from crowdexp.compose import plain_values
        from crowdexp.runs.identity import run_directory

        run, _ = self.run_config(plain_values(root))
        return run, run_directory(run)

    def run_dir(self, *, _root_) -> str:
        """``${crowdexp.run_dir:}``: a single run's directory."""
        return str(self._derived(_root_)[1])

    def run_subdir(self, *, _root_) -> str:
        """``${crowdexp.run_subdir:}``: a multirun job's directory below ``out_root``."""
        run, path = self._derived(_root_)
        try:
            return str(path.relative_to(Path(run.out_root)))
        except ValueError:
            return str(path)

    def task(self, cfg) -> dict | None:
        """One Hydra job: the run in Hydra's output directory."""
        from hydra.core.hydra_config import HydraConfig

        from crowdexp.compose import plain_values
        from crowdexp.jsonio import dumps
        from crowdexp.runs.train import RunStopped, train

        hydra_cfg = HydraConfig.get()
        multirun = hydra_cfg.mode.name == "MULTIRUN"
        # Hydra's joblib launcher runs the jobs here or in its worker processes: a stop there
        # stops every job (StopEveryRun); other launchers' jobs report a stop as their failure
        joblib = multirun and "joblib" in str(hydra_cfg.launcher.get("_target_", ""))
        if joblib and _stopped_job(hydra_cfg.runtime.output_dir):
            return None
        try:
            run = self.checked(plain_values(cfg))  # the precheck's, unless no job had these values
            summary = train(dataclasses.replace(run, run_dir=hydra_cfg.runtime.output_dir))
        except RunStopped:
            if joblib:  # checkpointed; the launcher's other jobs are stopped too, none starts
                return None
            raise
        except (ConfigError, TrainingDiverged, WriteFailed) as e:
            if multirun:
                raise  # Hydra reports the failed job and exits with status 1
            print(f"error: {' '.join(str(e).split())}", file=sys.stderr)
            self.exit_code = 2 if isinstance(e, ConfigError) else 1
            return None
        print(dumps({"run_dir": summary["run_dir"], "sampled": summary["sampled"]}, default=str))
        return summary


def _stopped_job(run_dir: str) -> bool:
    """In a job of Hydra's joblib launcher: its worker process stops its runs on SIGTERM for
    good (:func:`crowdexp.runs.train.stop_runs_on_sigterm`; in the command's own process
    :class:`~crowdexp.runs.train.StopEveryRun` already does), and a job of a multirun asked to
    stop does not start (True, with a line saying so)."""
    import signal
    import threading

    from crowdexp.runs.train import StopAtIteration, stop_runs_on_sigterm

    if (threading.current_thread() is threading.main_thread()
            and signal.getsignal(signal.SIGTERM) is signal.SIG_DFL):  # fmt: skip
        stop_runs_on_sigterm()
    if StopAtIteration.requested:
        print(f"not started (stopped by signal {StopAtIteration.requested}): {run_dir}", flush=True)
    return bool(StopAtIteration.requested)


def _content_key(plain: dict) -> str:
    """A job's values as one string: equal for equal values (a bool, an int and a float differ)."""
    return json.dumps(plain, sort_keys=True, default=repr)


def train_main(argv: list[str]) -> int:
    """``crowdexp train ARGS``: check, then hand the command line to Hydra."""
    from crowdexp.compose import normalise

    flags, overrides, facts = split_argv(argv)
    overrides = normalise(seeds_to_sweep(overrides, facts))  # Hydra composes what was checked
    if facts["multirun"] and not any(f in ("-m", "--multirun") for f in flags):
        flags.append("--multirun")
    call = TrainCall()
    # every job is composed and validated (also for --cfg and --help: a bad value is one line);
    # its directory is checked unless nothing will run
    precheck(call, overrides, {**facts, "cfg": facts["cfg"] or facts["help"]})
    if facts["multirun"] and (facts["help"] or facts["cfg"]):
        return _each_job(call, flags, overrides, facts)  # Hydra takes --cfg/--help of one job
    return _hydra(call, flags, overrides)


def _each_job(call: TrainCall, flags: list[str], overrides: list[str], facts: dict) -> int:
    """``--cfg``/``--help`` of a multirun: each job's config in turn (``--help``: the first)."""
    single = [f for f in flags if f not in ("-m", "--multirun")]
    jobs = job_overrides(overrides, tuple(facts["config_dirs"]))
    shown = jobs[:1] if facts["help"] else jobs[:MAX_CHECKED_JOBS]
    for k, job in enumerate(shown):
        if facts["cfg"]:
            print(f"# job {k} of {len(jobs)}: {' '.join(job)}", flush=True)
        code = _hydra(call, single, job)
        if code:
            return code
    if len(shown) < len(jobs) and facts["cfg"]:
        print(f"# ... and {len(jobs) - len(shown)} more jobs")
    return 0


def _hydra(call: TrainCall, flags: list[str], overrides: list[str]) -> int:
    """Hydra's run of the command line, with ``call``'s task and run-directory resolvers."""
    import hydra
    from hydra.core.global_hydra import GlobalHydra
    from omegaconf import OmegaConf

    from crowdexp.compose import store
    from crowdexp.paths import conf_dir
    from crowdexp.runs.train import StopEveryRun

    store()
    resolvers = {"crowdexp.run_dir": call.run_dir, "crowdexp.run_subdir": call.run_subdir}
    for name, resolver in resolvers.items():
        OmegaConf.register_new_resolver(name, resolver, replace=True)
    GlobalHydra.instance().clear()
    call.exit_code = 0
    main = hydra.main(config_path=str(conf_dir()), config_name="config", version_base="1.3")
    started = time.time()
    multirun = any(f in ("-m", "--multirun") for f in flags)
    # Hydra's joblib launcher (the default) runs the jobs here or in its workers: a SIGTERM stops
    # them all after their iteration; another launcher's jobs (submitit's) handle their own
    named = [o.split("=", 1)[1] for o in overrides if o.lstrip("+").startswith("hydra/launcher=")]
    joblib = "joblib" in (named[-1] if named else "crowdexp_joblib")
    stopping = StopEveryRun() if multirun and joblib else contextlib.nullcontext()
    try:
        with _command_line([*flags, *overrides]), _errors_raised() as asked, stopping as stop:
            main(call.task)()
        if stop is not None and stop.signum:
            again = "the same command" + ("" if "resume=true" in overrides else
                                          " with resume=true")  # fmt: skip
            print(f"stopped by signal {stop.signum}: the runs in flight were checkpointed after "
                  f"their iteration, and no other job started; {again} resumes them",
                  flush=True)  # fmt: skip
            return 128 + stop.signum
    except SystemExit as e:  # Hydra's own exits (--help)
        return int(e.code or 0) if not isinstance(e.code, str) else 1
    except OSError as e:  # Hydra's own files: the output directory, .hydra/*.yaml
        if asked:
            raise
        raise _hydra_write_failed(call, e, started) from None
    except Exception as e:
        if asked or not multirun:
            raise  # a single run's task reports its own errors; anything else is a bug
        # a failed multirun job: Hydra logged which ("Error executing job with overrides")
        print(f"error: {' '.join(str(e).split()) or type(e).__name__}", file=sys.stderr)
        for note in getattr(e, "__notes__", ()):  # e.g. a submitit job's log (cluster.py)
            print(note, file=sys.stderr)
        return 1
    finally:
        for name in resolvers:
            OmegaConf.clear_resolver(name)
    return call.exit_code


@contextlib.contextmanager
def _errors_raised():
    """Hydra raises what ends its run instead of printing its traceback (``HYDRA_FULL_ERROR``,
    its documented switch, set while it runs), so the errors are reported in one line here.
    Yields whether the user had set it (or ``CROWDEXP_TRACEBACK``): then tracebacks stay."""
    import os

    saved = os.environ.get("HYDRA_FULL_ERROR")
    asked = bool(saved or os.environ.get("CROWDEXP_TRACEBACK"))
    os.environ["HYDRA_FULL_ERROR"] = "1"
    try:
        yield asked
    finally:
        if saved is None:
            os.environ.pop("HYDRA_FULL_ERROR", None)
        else:
            os.environ["HYDRA_FULL_ERROR"] = saved


def _hydra_write_failed(call: TrainCall, e: OSError, started: float) -> WriteFailed:
    """The one line of a write of Hydra's own that failed (a full disk as Hydra writes
    ``.hydra/``); the files Hydra wrote there in this call, whole or half, are removed."""
    from crowdexp.fileio import write_error
    from crowdexp.runs.rundir import HYDRA_FILES

    written = [folder / name for folder in call.hydra_dirs for name in sorted(HYDRA_FILES)]
    if call.sweep_dir is not None:
        written.append(call.sweep_dir / "multirun.yaml")
    for path in written:
        with contextlib.suppress(OSError):
            if path.stat().st_mtime >= started:
                path.unlink()
    for folder in call.hydra_dirs:
        with contextlib.suppress(OSError):
            folder.rmdir()  # only if nothing else is in it
    where = e.filename or (call.hydra_dirs[0] if len(call.hydra_dirs) == 1 else None)
    if where is None:
        where = f"Hydra's files under {call.sweep_dir}" if call.sweep_dir else "Hydra's files"
    return write_error(e, where, note="Hydra's copy of the config was not kept")


@contextlib.contextmanager
def _command_line(args: list[str]):
    """``sys.argv`` holds ``args`` while Hydra runs: ``hydra.main`` reads its command line from
    ``sys.argv`` alone, and Hydra has no public way to pass one. Restored however Hydra ends."""
    saved = sys.argv
    sys.argv = ["crowdexp-train", *args]
    try:
        yield
    finally:
        sys.argv = saved
