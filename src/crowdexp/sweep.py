"""``crowdexp sweep``: the hyperparameter search of SPEC section 9.1, driving Optuna directly.

One Optuna study per (dynamics, frame) pair, named ``<name>/<dynamics>-<frame>``, each capped at
``trials`` trials (150 by default); every trial trains one run on circle12_r4 with agent
perception and the default reward. The objective is the mean training episode reward over the
last 5% of iterations of ``metrics.csv`` (at least one iteration): the reward "at the end of
training", free of an extra evaluation and smoothed over ~50 iterations of a 1000-iteration run.

Storage: an Optuna journal file ``<dir>/journal.log`` by default (no server), any Optuna storage
URL (``sqlite:///...``, ``postgresql://...``) with ``storage=``. Any number of workers, on one
host or many, can run the same sweep against the same storage:

- cap: before ``study.ask`` a worker counts the trials that take a slot (COMPLETE, PRUNED,
  RUNNING, WAITING, and FAIL by an error of the trial itself); after ``ask`` it counts the slots
  taken by lower-numbered trials and, when they already reach the cap, closes its new trial at
  once as FAIL ``fail_kind=over_cap`` (no parameters, no training). So exactly ``trials`` trials
  train per study; racing workers leave at most ``workers - 1`` empty over-cap placeholders per
  study, and trial numbers decide which racer wins (measured: 8 workers racing for 2-trial
  studies left 0 or 1 placeholder per study, 2 workers none).
- death: a RUNNING trial records its ``process`` (host, pid, process start time) and a heartbeat
  thread stamps ``heartbeat`` every ``heartbeat`` seconds. Before each trial a worker marks FAIL
  (``fail_kind=died``) every RUNNING trial whose process is gone (same host) or whose heartbeat
  is older than ``stale_after`` seconds (any host). Died, interrupted and over-cap trials take no
  slot, so a restarted worker replaces them; COMPLETE trials are never rerun.

A trial's run directory is ``<dir>/<dynamics>-<frame>/trial_<number>`` (``config.yaml`` composed
with Hydra's compose API and saved by ``train``, ``overrides.yaml``, metrics, summary); its
overrides, result and worker are Optuna user attributes. At the end ``top5.csv`` and
``best/<dynamics>-<frame>.yaml`` (the best trial's hyperparameters as Hydra overrides, read by the
study presets) are exported from the storage alone, so any host can export.
"""

from __future__ import annotations

import contextlib
import csv
import dataclasses
import fnmatch
import hashlib
import math
import multiprocessing
import os
import random
import re
import signal
import socket
import statistics
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from crowdexp.errors import ConfigError, check_choice
from crowdexp.lock import PID_NS as _PID_NS
from crowdexp.lock import process_start
from crowdexp.validation import SEED_MAX, Float, Int, check_name, check_writable_dir

BASE_OVERRIDES = ["scenario=circle12_r4", "perception=agents", "reward=default"]
WINDOW = 0.05  # objective: mean episode reward over this fraction of the last iterations
TOP = 5  # rows per pair in top5.csv
NO_SLOT = ("died", "interrupted", "over_cap")  # FAIL kinds that do not count toward the cap
# run overrides the sweep owns (pairs, run directories) or that would change a study midway
FORBIDDEN = {
    "dynamics": "pairs=",
    "frame": "pairs=",
    "run_dir": "dir=",
    "out_root": "dir=",
    "resume": "nothing (a trial always starts fresh)",
    "seeds": "nothing (one seed per trial)",
}
RUNTIME_KEYS = ("device", "threads", "progress", "log_every", "checkpoint_every", "n_jobs")
HOST = socket.gethostname()
PID_NS = _PID_NS

# ---------------------------------------------------------------------------------- search space
# the SPEC 9.1 space: name -> (config key it sets, kind, low | choices, high, log)
LAYER_CHOICES = ("32x32", "64x64", "128x128", "32x32x32", "64x64x64")
SPACE = {
    "lr": ("ppo.lr", "float", 1e-5, 1e-2, True),
    "one_minus_gamma": ("ppo.gamma", "float", 1e-4, 0.1, True),  # gamma = 1 - value
    "gae_lambda": ("ppo.gae_lambda", "float", 0.8, 1.0, False),
    "clip_coef": ("ppo.clip_coef", "float", 0.05, 0.2, False),
    "target_kl": ("ppo.target_kl", "float", 0.01, 0.05, False),
    "ent_coef": ("ppo.ent_coef", "float", 0.0, 0.05, False),
    "epochs": ("ppo.epochs", "int", 15, 40, False),
    "activation": ("model.activation", "categorical", ("relu", "leaky_relu", "tanh"), None, False),
    "proprio_layers": ("model.proprio_layers", "categorical", LAYER_CHOICES, None, False),
    "neighbour_layers": ("model.neighbour_layers", "categorical", LAYER_CHOICES, None, False),
    "common_layers": ("model.common_layers", "categorical", LAYER_CHOICES, None, False),
}
KEY_TO_PARAM = {spec[0]: name for name, spec in SPACE.items()}


def layers(key: str) -> list[int]:
    """``"64x64x64"`` -> ``[64, 64, 64]``."""
    if not re.fullmatch(r"[1-9]\d*(x[1-9]\d*)*", str(key)):
        raise ConfigError(f"layer choice {key!r} must look like 64x64 (widths joined by x)")
    return [int(w) for w in str(key).split("x")]


def param_override(name: str, value: Any) -> str:
    """The Hydra override that one search-space value stands for."""
    key, kind = SPACE[name][0], SPACE[name][1]
    if name == "one_minus_gamma":
        return f"{key}={1.0 - float(value)!r}"
    if name.endswith("_layers"):
        return f"{key}=[{','.join(str(w) for w in layers(value))}]"
    if kind == "float":
        return f"{key}={float(value)!r}"
    return f"{key}={value}"


@dataclass
class Space:
    """The searched hyperparameters (Optuna distributions) and the ones held fixed."""

    searched: dict = field(default_factory=dict)  # name -> optuna distribution
    fixed: dict = field(default_factory=dict)  # name -> value, from space.<name>=<value>
    pinned: list = field(default_factory=list)  # run overrides of searched keys (ppo.epochs=1)

    def suggest(self, trial) -> dict[str, Any]:
        from optuna.distributions import CategoricalDistribution, IntDistribution

        out = {}
        for name, d in self.searched.items():
            if isinstance(d, CategoricalDistribution):
                out[name] = trial.suggest_categorical(name, d.choices)
            elif isinstance(d, IntDistribution):
                out[name] = trial.suggest_int(name, d.low, d.high, log=d.log)
            else:
                out[name] = trial.suggest_float(name, d.low, d.high, log=d.log)
        return out

    def corner(self) -> dict[str, Any]:
        """One point of the space (lower bounds, first choices), to check a composition."""
        return {
            n: d.choices[0] if hasattr(d, "choices") else d.low for n, d in self.searched.items()
        }

    def hparams(self, params: dict[str, Any]) -> list[str]:
        """Overrides of every searched key: the trial's values, the fixed and pinned ones."""
        chosen = {**params, **self.fixed}
        return [param_override(n, chosen[n]) for n in SPACE if n in chosen] + list(self.pinned)

    def describe(self) -> dict:
        """JSON form, stored on each study so that all workers of a study agree."""
        from optuna.distributions import distribution_to_json

        return {
            "searched": {n: distribution_to_json(d) for n, d in self.searched.items()},
            "fixed": {n: str(v) for n, v in self.fixed.items()},
            "pinned": list(self.pinned),
        }


def _items(text: str) -> list[str]:
    return [s.strip() for s in text.strip()[1:-1].split(",") if s.strip()]


def _number(name: str, text: str, kind: str) -> float | int:
    try:
        return int(text) if kind == "int" else float(text)
    except ValueError:
        what = "an integer" if kind == "int" else "a number"
        raise ConfigError(f"space.{name}={text!r} is not {what}; allowed: {what}") from None


def build_space(space_args: dict[str, str], run_overrides: list[str]) -> tuple[Space, list[str]]:
    """The search space after ``space.<name>=`` options and pinning run overrides.

    ``space.<name>=[lo,hi]`` changes a range (a log range stays log), ``space.<name>=[a,b]`` the
    choices of a categorical, ``space.<name>=<value>`` fixes it; a run override of a searched
    key (``ppo.epochs=1``) pins it too. Returns the space and the remaining run overrides.
    """
    from optuna.distributions import (
        CategoricalDistribution,
        FloatDistribution,
        IntDistribution,
    )

    space = Space()
    for name, (_, kind, low, high, log) in SPACE.items():
        if kind == "categorical":
            space.searched[name] = CategoricalDistribution(low)
        elif kind == "int":
            space.searched[name] = IntDistribution(low, high, log=log)
        else:
            space.searched[name] = FloatDistribution(low, high, log=log)
    for name, text in space_args.items():
        if name not in SPACE:
            raise ConfigError(
                f"unknown search-space key space.{name}; allowed keys: {', '.join(SPACE)}"
            )
        kind, log = SPACE[name][1], SPACE[name][4]
        is_list = text.strip().startswith("[") and text.strip().endswith("]")
        if not is_list:
            value = text if kind == "categorical" else _number(name, text, kind)
            if name.endswith("_layers"):
                layers(value)
            space.fixed[name] = value
            del space.searched[name]
            continue
        items = _items(text)
        try:
            if kind == "categorical":
                for item in items if name.endswith("_layers") else ():
                    layers(item)
                space.searched[name] = CategoricalDistribution(items)
            else:
                if len(items) != 2:
                    raise ValueError("a range needs two numbers [low,high]")
                lo, hi = (_number(name, s, kind) for s in items)
                dist = IntDistribution if kind == "int" else FloatDistribution
                space.searched[name] = dist(lo, hi, log=log)
        except ValueError as e:
            raise ConfigError(
                f"space.{name}={text}: {e}; allowed: [low,high], a choice list or one value"
            ) from None
    rest = []
    for o in run_overrides:
        key = o.split("=", 1)[0].lstrip("+")
        if key in KEY_TO_PARAM:
            space.searched.pop(KEY_TO_PARAM[key], None)
            space.fixed.pop(KEY_TO_PARAM[key], None)
            space.pinned.append(o.lstrip("+"))
        else:
            rest.append(o)
    return space, rest


# --------------------------------------------------------------------------------------- options
@dataclass
class SweepOptions:
    """Options of ``crowdexp sweep``; every other ``key=value`` is a run override."""

    pairs: str = "all"  # dynamics:frame,... (`*` matches any name), or all
    trials: int = 150  # trial cap per study
    storage: str = ""  # Optuna storage URL or journal file path; empty: <dir>/journal.log
    dir: str = ""  # sweep directory; empty: outputs/sweeps/<name>
    name: str = "default"  # sweep name; studies are <name>/<dynamics>-<frame>
    sampler_seed: int = 0  # TPE seed, mixed with the worker and the study's trial count
    n_workers: int = 1  # worker processes started here, each running trials until the caps
    worker: int = -1  # index of the first worker here (seed, first pair); -1: host and pid
    heartbeat: float = 60.0  # seconds between heartbeats of a running trial
    stale_after: float = 600.0  # a RUNNING trial without a heartbeat this long has died
    export_only: bool = False  # only export top5.csv and best/ from the storage

    def sweep_dir(self) -> Path:
        return Path(self.dir or f"outputs/sweeps/{self.name}").resolve()


def split_options(args: list[str], cls, extra_prefix: str | None = None):
    """``key=value`` args -> (options of dataclass ``cls``, ``{prefix.key: value}``, the rest)."""
    names = {f.name: f for f in dataclasses.fields(cls)}
    opts, prefixed, rest = {}, {}, []
    for a in args:
        if "=" not in a:
            raise ConfigError(
                f"argument {a!r} is not of the form key=value; allowed keys: {', '.join(names)} "
                "and run overrides"
            )
        key, value = a.split("=", 1)
        if key in names:
            opts[key] = _convert(key, value, names[key].type)
        elif extra_prefix and key.startswith(extra_prefix + "."):
            prefixed[key[len(extra_prefix) + 1 :]] = value
        else:
            rest.append(a)
    return cls(**opts), prefixed, rest


def _convert(key: str, value: str, type_name) -> Any:
    type_name = str(type_name)
    try:
        if type_name == "bool":
            if value.lower() not in ("true", "false", "1", "0", "yes", "no"):
                raise ValueError
            return value.lower() in ("true", "1", "yes")
        if type_name == "int":
            return int(value)
        if type_name == "float":
            return float(value)
    except ValueError:
        allowed = {"bool": "true, false", "int": "an integer", "float": "a number"}[type_name]
        raise ConfigError(
            f"{key}={value!r} is not a valid {type_name}; allowed: {allowed}"
        ) from None
    return value


def parse_pairs(text: str) -> list[tuple[str, str]]:
    """``polar_vel:egocentric,cart_vel:*`` -> [(dynamics, frame), ...] in a fixed order."""
    from crowdexp.sim.dynamics import DYNAMICS
    from crowdexp.sim.observations import FRAMES

    every = [(d, f) for d in sorted(DYNAMICS) for f in sorted(FRAMES)]
    if text.strip() in ("", "all"):
        return every
    chosen = []
    for item in text.split(","):
        if item.count(":") != 1:
            raise ConfigError(
                f"pairs item {item!r} is not dynamics:frame; allowed: e.g. polar_vel:egocentric, "
                "cart_vel:*, or all"
            )
        d, f = item.split(":")
        if d != "*":
            check_choice("pairs dynamics", d, DYNAMICS)
        if f != "*":
            check_choice("pairs frame", f, FRAMES)
        chosen += [p for p in every if fnmatch.fnmatch(p[0], d) and fnmatch.fnmatch(p[1], f)]
    return [p for p in every if p in chosen]


def check_run_overrides(overrides: list[str]) -> list[str]:
    from crowdexp.compose import check_override

    out = []
    for o in overrides:
        key = o.split("=", 1)[0].lstrip("+~")
        if key.split(".")[0] in FORBIDDEN:
            raise ConfigError(
                f"{o}: the sweep sets {key} itself; allowed: {FORBIDDEN[key.split('.')[0]]}"
            )
        out.append(check_override(o))
    return out


# --------------------------------------------------------------------------------------- storage
def storage_label(url: str) -> str:
    try:
        from sqlalchemy.engine import make_url

        return make_url(url).render_as_string(hide_password=True)
    except Exception:
        return url


def storage_url(url: str) -> str:
    """``postgresql://`` means psycopg (3) to SQLAlchemy >= 2.1: use psycopg2 if only it is here."""
    from importlib.util import find_spec

    bare = url.startswith("postgresql://")
    if bare and find_spec("psycopg") is None and find_spec("psycopg2") is not None:
        return "postgresql+psycopg2://" + url[len("postgresql://") :]
    return url


def open_storage(storage: str, sweep_dir: Path):
    """The Optuna storage: a journal file (default ``<dir>/journal.log``) or an RDB URL."""
    import optuna
    from optuna.storages import JournalStorage

    from crowdexp.journal import RepairingJournalFileBackend

    if "://" not in storage:
        path = Path(storage) if storage else sweep_dir / "journal.log"
        if path.is_dir():
            raise ConfigError(f"storage={str(path)!r} is a directory; allowed: a journal file path")
        try:
            path.parent.mkdir(parents=True, exist_ok=True)
            # a torn last record (a worker killed mid-write) is set aside, never fatal
            return JournalStorage(RepairingJournalFileBackend(str(path)))
        except (OSError, ValueError) as e:
            raise ConfigError(f"cannot open journal storage {path}: {_first_line(e)}") from None
    storage = storage_url(storage)
    kwargs: dict = {}
    if storage.startswith("postgresql"):
        kwargs["engine_kwargs"] = {"connect_args": {"connect_timeout": 10}}
    last: Exception | None = None
    for attempt in range(4):
        try:
            return optuna.storages.RDBStorage(storage, **kwargs)
        except Exception as e:  # noqa: BLE001 - any driver error becomes one line
            last = e
            if "OperationalError" in type(e).__name__ or attempt == 3:
                break  # unreachable server: no point retrying; else a table-creation race
            time.sleep(0.5 + random.random())
    raise ConfigError(f"cannot open storage {storage_label(storage)}: {_first_line(last)}")


def _first_line(e: BaseException | None) -> str:
    lines = [s.strip() for s in str(e).strip().splitlines() if s.strip()]
    return lines[0] if lines else type(e).__name__


def study_name(name: str, pair: tuple[str, str]) -> str:
    return f"{name}/{pair[0]}-{pair[1]}"


# -------------------------------------------------------------------------------------- liveness
def death_reason(trial, now: float, stale_after: float) -> str | None:
    """Why a RUNNING trial's worker is dead, or None while it may be alive."""
    a = trial.user_attrs
    proc = a.get("process") or {}  # one attribute, so that it is never seen half-written
    here = proc.get("host") == HOST and proc.get("pidns", "") == PID_NS
    if here and process_start(proc["pid"]) != proc["start"]:
        return f"worker process {proc['pid']} on {HOST} is gone"
    last = a.get("heartbeat")
    if last is None and trial.datetime_start is not None:
        last = trial.datetime_start.timestamp()
    if last is not None and now - last > stale_after:
        return f"no heartbeat for {now - last:.0f} s (stale_after={stale_after:g})"
    return None


def fail_dead_trials(study, stale_after: float) -> list[int]:
    """Mark RUNNING trials of dead workers FAIL (``fail_kind=died``); return their numbers."""
    from optuna.exceptions import UpdateFinishedTrialError
    from optuna.trial import TrialState

    failed, now = [], time.time()
    for t in study.get_trials(deepcopy=False, states=(TrialState.RUNNING,)):
        why = death_reason(t, now, stale_after)
        if why is None:
            continue
        try:
            study._storage.set_trial_user_attr(t._trial_id, "fail_kind", "died")
            study._storage.set_trial_user_attr(t._trial_id, "fail_reason", why)
            study.tell(t.number, state=TrialState.FAIL, skip_if_finished=True)
            failed.append(t.number)
            print(f"[{study.study_name}] trial {t.number} marked failed: {why}", flush=True)
        except UpdateFinishedTrialError:
            pass  # another worker got there first
    return failed


def takes_slot(trial) -> bool:
    from optuna.trial import TrialState

    if trial.state == TrialState.FAIL:
        return trial.user_attrs.get("fail_kind") not in NO_SLOT
    return True


class Heartbeat:
    """Context manager: stamp ``heartbeat`` on a running trial every ``interval`` seconds."""

    def __init__(self, storage, trial_id: int, interval: float):
        self.storage, self.trial_id, self.interval = storage, trial_id, interval
        self.stop = threading.Event()
        self.thread = threading.Thread(target=self._beat, daemon=True)

    def _beat(self) -> None:
        while not self.stop.wait(self.interval):
            with contextlib.suppress(Exception):  # finished meanwhile, or a storage hiccup
                self.storage.set_trial_user_attr(self.trial_id, "heartbeat", time.time())

    def __enter__(self):
        self.thread.start()
        return self

    def __exit__(self, *exc) -> None:
        self.stop.set()
        self.thread.join()


# ---------------------------------------------------------------------------------------- trials
def objective_from_metrics(path: Path, window: float = WINDOW) -> dict[str, Any]:
    """Mean (and standard error) of reward, energy, success over the last iterations."""
    with path.open() as f:
        rows = list(csv.DictReader(f))
    if not rows:
        raise RuntimeError(f"{path} has no iterations")
    n = max(1, math.ceil(window * len(rows)))
    out: dict[str, Any] = {"window": n}
    for key in ("reward", "energy", "success_rate"):
        values = [float(r[key]) for r in rows[-n:] if r.get(key) not in (None, "", "nan")]
        out[key] = statistics.fmean(values) if values else math.nan
        se = statistics.stdev(values) / math.sqrt(len(values)) if len(values) > 1 else None
        out[f"{key}_se"] = se
    return out


@dataclass
class Worker:
    """One sweep worker: runs trials of its pairs until every study is at its cap."""

    opts: SweepOptions
    space: Space
    overrides: list[str]  # run overrides passed through to every trial
    index: int = 0  # local worker index (first pair to work on)

    def label(self) -> str:
        return f"{HOST}:{os.getpid()}" if self.opts.worker < 0 else str(self.opts.worker)

    def trial_overrides(self, pair: tuple[str, str], hparams: list[str]) -> list[str]:
        return [*BASE_OVERRIDES, f"dynamics={pair[0]}", f"frame={pair[1]}", "progress=false",
                *self.overrides, *hparams]  # fmt: skip

    def open_study(self, storage, pair: tuple[str, str]):
        import optuna

        name = study_name(self.opts.name, pair)
        probe = optuna.create_study(
            study_name=name, storage=storage, direction="maximize", load_if_exists=True
        )
        n = len(probe.get_trials(deepcopy=False))
        key = f"{self.opts.sampler_seed}:{self.label()}:{n}:{pair}"
        seed = int.from_bytes(hashlib.sha256(key.encode()).digest()[:4], "little")
        study = optuna.load_study(
            study_name=name, storage=storage, sampler=optuna.samplers.TPESampler(seed=seed)
        )
        self._check_consistent(study)
        return study

    def _check_consistent(self, study) -> None:
        runtime = tuple(f"{k}=" for k in RUNTIME_KEYS)
        record = {
            "overrides": [o for o in self.overrides if not o.startswith(runtime)],
            "space": self.space.describe(),
        }
        attrs = study.user_attrs
        if "sweep" not in attrs:
            study.set_user_attr("sweep", record)
        elif attrs["sweep"] != record:
            was = attrs["sweep"]
            what = "overrides" if was["overrides"] != record["overrides"] else "space.* options"
            raise ConfigError(
                f"study {study.study_name} was started with other {what} "
                f"({was['overrides']}, space {was['space']['fixed'] or 'default'}; now "
                f"{record['overrides']}); rerun with the same ones or use another name="
            )

    def fill(self, study, pair: tuple[str, str]) -> int:
        """Run trials of ``study`` until its cap; return how many this worker trained."""
        from optuna.exceptions import UpdateFinishedTrialError
        from optuna.trial import TrialState

        ran = 0
        while True:
            fail_dead_trials(study, self.opts.stale_after)
            trials = study.get_trials(deepcopy=False)
            if sum(takes_slot(t) for t in trials) >= self.opts.trials:
                return ran
            trial = study.ask()
            process = {"host": HOST, "pidns": PID_NS, "pid": os.getpid(),
                       "start": process_start(os.getpid())}  # fmt: skip
            try:
                trial.set_user_attr("process", process)
                trial.set_user_attr("worker", self.label())
                ahead = [t for t in study.get_trials(deepcopy=False) if t.number < trial.number]
                if sum(takes_slot(t) for t in ahead) >= self.opts.trials:
                    trial.set_user_attr("fail_kind", "over_cap")
                    study.tell(trial, state=TrialState.FAIL)
                    time.sleep(random.random() * 0.2)
                    continue
            except UpdateFinishedTrialError:
                continue  # closed by another worker meanwhile (it looked dead): next one
            with Heartbeat(study._storage, trial._trial_id, self.opts.heartbeat):
                self.run_trial(study, trial, pair)
            ran += 1

    def run_trial(self, study, trial, pair: tuple[str, str]) -> None:
        from omegaconf import OmegaConf
        from optuna.exceptions import UpdateFinishedTrialError
        from optuna.trial import TrialState

        from crowdexp.compose import compose, to_run_config
        from crowdexp.train import train

        t0 = time.time()
        run_dir = self.opts.sweep_dir() / f"{pair[0]}-{pair[1]}" / f"trial_{trial.number}"
        try:
            hparams = self.space.hparams(self.space.suggest(trial))
            overrides = self.trial_overrides(pair, hparams)
            trial.set_user_attr("hparams", hparams)
            trial.set_user_attr("overrides", overrides)
            trial.set_user_attr("run_dir", str(run_dir))
            cfg = to_run_config(compose(overrides))
            cfg = dataclasses.replace(cfg, run_dir=str(run_dir), resume=False, seeds=1)
            run_dir.mkdir(parents=True, exist_ok=True)
            OmegaConf.save(OmegaConf.create({"overrides": overrides}), run_dir / "overrides.yaml")
            summary = train(cfg)
            result = objective_from_metrics(run_dir / "metrics.csv")
            result["eval_reward"] = summary.get("sampled", {}).get("reward")
            result["eval_energy"] = summary.get("sampled", {}).get("energy")
            result["train_time_s"] = summary.get("train_time_s")
            if not math.isfinite(result["reward"]):
                raise RuntimeError(f"non-finite reward {result['reward']}")
            for k, v in result.items():
                trial.set_user_attr(k, v if v is None or math.isfinite(v) else None)
        except (KeyboardInterrupt, SystemExit):
            self._fail(study, trial, "interrupted", "the worker was stopped")
            raise
        except Exception as e:  # noqa: BLE001 - a bad trial is a FAIL, the sweep goes on
            self._fail(study, trial, "error", f"{type(e).__name__}: {_first_line(e)}")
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
            f"{done}/{self.opts.trials} complete; worker {self.label()})",
            flush=True,
        )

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
        pairs = parse_pairs(self.opts.pairs)
        start = self.index if self.opts.worker < 0 else self.opts.worker + self.index
        order = [pairs[(start + k) % len(pairs)] for k in range(len(pairs))]
        storage = open_storage(self.opts.storage, self.opts.sweep_dir())
        previous = _stop_on_sigterm()
        try:
            return sum(self.fill(self.open_study(storage, p), p) for p in order)
        finally:
            _restore_sigterm(previous)


def _stop_on_sigterm():
    """SIGTERM (cluster schedulers) stops like Ctrl-C, so the running trial is marked failed."""
    if threading.current_thread() is not threading.main_thread():
        return None

    def handler(signum, frame):
        raise SystemExit(128 + signum)

    return signal.signal(signal.SIGTERM, handler)


def _restore_sigterm(previous) -> None:
    if previous is not None:
        signal.signal(signal.SIGTERM, previous)


def _worker_process(opts: SweepOptions, space: Space, overrides: list[str], index: int) -> None:
    import sys

    try:
        Worker(opts, space, overrides, index).run()
    except ConfigError as e:
        print(f"error: {e}", file=sys.stderr, flush=True)
        sys.exit(2)
    except (KeyboardInterrupt, SystemExit):
        sys.exit(130)


# ---------------------------------------------------------------------------------------- export
def export(storage, opts: SweepOptions) -> tuple[Path, list[Path]]:
    """Write ``top5.csv`` and ``best/<dynamics>-<frame>.yaml`` for every study of the sweep."""
    import optuna
    from omegaconf import OmegaConf
    from optuna.trial import TrialState

    sweep_dir = opts.sweep_dir()
    names = set(optuna.get_all_study_names(storage))
    rows, best_files = [], []
    for pair in parse_pairs("all"):
        name = study_name(opts.name, pair)
        if name not in names:
            continue
        study = optuna.load_study(study_name=name, storage=storage)
        done = study.get_trials(deepcopy=False, states=(TrialState.COMPLETE,))
        done = sorted(done, key=lambda t: (-t.value, t.number))
        for rank, t in enumerate(done[:TOP], 1):
            a = t.user_attrs
            row = {"pair": f"{pair[0]}-{pair[1]}", "dynamics": pair[0], "frame": pair[1],
                   "rank": rank, "trial": t.number, "reward": t.value}  # fmt: skip
            for k in ("reward_se", "energy", "energy_se", "success_rate", "eval_reward",
                      "eval_energy", "train_time_s"):  # fmt: skip
                row[k] = a.get(k)
            row.update({f"param.{k}": v for k, v in sorted(t.params.items())})
            row["hparams"] = " ".join(a.get("hparams", []))
            row["run_dir"] = a.get("run_dir")
            rows.append(row)
        if done:
            best = done[0]
            path = sweep_dir / "best" / f"{pair[0]}-{pair[1]}.yaml"
            path.parent.mkdir(parents=True, exist_ok=True)
            record = {"study": name, "trial": best.number, "reward": best.value,
                      "energy": best.user_attrs.get("energy"), "params": dict(best.params),
                      "overrides": list(best.user_attrs.get("hparams", []))}  # fmt: skip
            OmegaConf.save(OmegaConf.create(record), path)
            best_files.append(path)
    table = sweep_dir / "top5.csv"
    table.parent.mkdir(parents=True, exist_ok=True)
    columns: list[str] = []
    for r in rows:
        columns += [k for k in r if k not in columns]
    with table.open("w", newline="") as f:
        w = csv.DictWriter(f, columns or ["pair", "rank", "trial", "reward"])
        w.writeheader()
        w.writerows(rows)
    return table, best_files


def best_overrides(sweep_dir: Path, dynamics: str, frame: str) -> list[str] | None:
    """The best hyperparameters of a pair as Hydra overrides, or None without a result."""
    from omegaconf import OmegaConf

    path = Path(sweep_dir) / "best" / f"{dynamics}-{frame}.yaml"
    if not path.exists():
        return None
    return [str(o) for o in OmegaConf.load(path).get("overrides", [])]


# ----------------------------------------------------------------------------------------- entry
OPTION_RULES = {
    "trials": Int(ge=0, le=1_000_000),
    "sampler_seed": Int(ge=0, le=SEED_MAX),
    "n_workers": Int(ge=1, le=1024),
    "worker": Int(ge=0, le=1_000_000, also=(-1,)),
    "heartbeat": Float(gt=0, le=86_400),
    "stale_after": Float(gt=0),
}


def parse(args: list[str]) -> tuple[SweepOptions, Space, list[str]]:
    opts, space_args, rest = split_options(args, SweepOptions, extra_prefix="space")
    for key, rule in OPTION_RULES.items():
        rule.check(key, getattr(opts, key))
    check_name("name", opts.name)
    check_writable_dir("dir", opts.sweep_dir())
    if opts.stale_after <= 2 * opts.heartbeat:
        raise ConfigError(
            f"stale_after={opts.stale_after:g} is too short; allowed: more than 2 x heartbeat "
            f"(> {2 * opts.heartbeat:g} s)"
        )
    parse_pairs(opts.pairs)
    space, rest = build_space(space_args, check_run_overrides(rest))
    return opts, space, rest


def sweep_main(args: list[str]) -> int:
    """``crowdexp sweep [pairs=...] [trials=N] [storage=URL] [n_workers=K] [overrides...]``."""
    import optuna

    from crowdexp.compose import compose, to_run_config

    optuna.logging.set_verbosity(optuna.logging.WARNING)

    opts, space, overrides = parse(args)
    storage = open_storage(opts.storage, opts.sweep_dir())  # fails fast, one line
    pairs = parse_pairs(opts.pairs)
    if not opts.export_only and opts.trials > 0:
        # fail fast on a bad override (compose one trial) or a study started otherwise
        worker = Worker(opts, space, overrides)
        for pair in pairs:
            worker.open_study(storage, pair)
        probe = space.hparams(space.suggest(optuna.trial.FixedTrial(space.corner())))
        to_run_config(compose(worker.trial_overrides(pairs[0], probe)))
        print(f"sweep {opts.name}: {len(pairs)} studies x {opts.trials} trials, storage "
              f"{storage_label(opts.storage) or opts.sweep_dir() / 'journal.log'}, "
              f"{opts.n_workers} worker(s) here", flush=True)  # fmt: skip
        if opts.n_workers == 1:
            worker.run()
        else:
            ctx = multiprocessing.get_context("spawn")
            procs = [ctx.Process(target=_worker_process, args=(opts, space, overrides, k))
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
    table, best = export(storage, opts)
    print(f"top trials: {table}; best hyperparameters: {len(best)} file(s) in {table.parent}/best")
    return 0
