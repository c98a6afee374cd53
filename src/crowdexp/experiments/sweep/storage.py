"""Where a sweep's studies live, and which of their trials are alive and take a slot.

Storage: an Optuna journal file ``<dir>/journal.log`` by default (no server), any Optuna storage
URL (``sqlite:///...``, ``postgresql://...``) with ``storage=``. Any number of workers, on one
host or many, can run the same sweep against the same storage. There is one study per
(dynamics, frame) pair, named ``<name>/<dynamics>-<frame>``.

Liveness (death): a RUNNING trial records its ``process`` (host, pid namespace, pid, process
start time) and a :class:`Heartbeat` thread stamps ``heartbeat`` every ``heartbeat`` seconds.
Before each trial a worker marks FAIL (``fail_kind=died``) every RUNNING trial whose process is
gone (same host) or whose heartbeat is older than ``stale_after`` seconds (any host; host clocks
must agree within it). Died, interrupted and over-cap trials take no slot
(:func:`takes_slot`), so a restarted worker replaces them; COMPLETE trials are never rerun.
The cap that counts the slots is in :mod:`crowdexp.experiments.sweep.worker`.
"""

from __future__ import annotations

import contextlib
import random
import re
import socket
import threading
import time
from pathlib import Path

from crowdexp.errors import ConfigError, first_lines
from crowdexp.runs.lock import PID_NS as _PID_NS
from crowdexp.runs.lock import process_start

HOST = socket.gethostname()
PID_NS = _PID_NS
NO_SLOT = ("died", "interrupted", "over_cap")  # FAIL kinds that do not count toward the cap

__all__ = ["HOST", "NO_SLOT", "PID_NS", "Heartbeat", "death_reason", "every_pair",
           "fail_dead_trials", "open_storage", "process_start", "storage_label", "storage_url",
           "study_name", "takes_slot"]  # fmt: skip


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

    from crowdexp.experiments.sweep.journal import RepairingJournalFileBackend

    if "://" not in storage:
        path = Path(storage) if storage else sweep_dir / "journal.log"
        if path.is_dir():
            raise ConfigError(f"storage={str(path)!r} is a directory; allowed: a journal file path")
        try:
            path.parent.mkdir(parents=True, exist_ok=True)
            # a torn last record (a worker killed mid-write) is set aside, never fatal
            backend = RepairingJournalFileBackend(str(path))
        except (OSError, ValueError) as e:
            raise ConfigError(f"cannot open journal storage {path}: {first_lines(e, 1)}") from None
        try:  # replaying the records: one that is JSON but not an Optuna record is damage
            return JournalStorage(backend)
        except (AssertionError, KeyError, TypeError, ValueError, IndexError, AttributeError) as e:
            raise ConfigError(
                f"{path} is damaged: a record cannot be replayed ({type(e).__name__}: "
                f"{first_lines(e, 1)}); allowed: a journal written by crowdexp sweep (remove the "
                "damaged line, or start another sweep with dir=...)"
            ) from None
    storage = storage_url(storage)
    check_persists(storage)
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
    # SQLAlchemy prefixes the driver's error class, "(psycopg2.OperationalError) ...": not ours
    reason = re.sub(r"^\([\w.]+\)\s*", "", first_lines(last, 1))
    raise ConfigError(f"cannot open storage {storage_label(storage)}: {reason}")


RDB_KINDS = ("sqlite", "postgresql", "mysql")  # the databases of Optuna's RDBStorage


def check_persists(url: str) -> None:
    """Refuse a URL of no database Optuna stores studies in, and one whose database lives in
    one process's memory (``sqlite://``, ``sqlite:///:memory:``): each worker process would see
    its own, empty, and a stopped sweep could not continue."""
    from sqlalchemy.engine import make_url
    from sqlalchemy.exc import ArgumentError

    try:
        parsed = make_url(url)
    except ArgumentError as e:
        raise ConfigError(
            f"storage={url!r} is not a database URL ({first_lines(e, 1)}); allowed: a journal "
            "file path (the default), sqlite:///path/to/file.db or postgresql://..."
        ) from None
    if parsed.get_backend_name() not in RDB_KINDS:
        raise ConfigError(
            f"storage={storage_label(url)!r}: {parsed.get_backend_name()!r} is not a database "
            f"Optuna stores studies in; allowed: a journal file path (the default), "
            f"{', '.join(k + '://...' for k in RDB_KINDS)}"
        )
    database = parsed.database or ""
    if parsed.drivername.startswith("sqlite") and (
        database in ("", ":memory:") or database.startswith("file::memory:")
        or "mode=memory" in url
    ):  # fmt: skip
        raise ConfigError(
            f"storage={url!r} is an in-memory database, which does not persist: the sweep's "
            "worker processes would each see their own, and a stopped sweep could not go on; "
            "allowed: a journal file path (the default), sqlite:///path/to/file.db or "
            "postgresql://..."
        )


# --------------------------------------------------------------------------------------- studies
def study_name(name: str, pair: tuple[str, str]) -> str:
    return f"{name}/{pair[0]}-{pair[1]}"


def every_pair() -> list[tuple[str, str]]:
    """Every (dynamics, frame) pair of the registry, in the fixed order of studies and exports."""
    from crowdexp.registry import options

    return [(d, f) for d in sorted(options("dynamics")) for f in sorted(options("frame"))]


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
    from optuna.trial import TrialState

    failed, now = [], time.time()
    for t in study.get_trials(deepcopy=False, states=(TrialState.RUNNING,)):
        why = death_reason(t, now, stale_after)
        if why is not None and _mark_failed(study, t, "died", why):
            failed.append(t.number)
            print(f"[{study.study_name}] trial {t.number} marked failed: {why}", flush=True)
    return failed


def _mark_failed(study, trial, kind: str, reason: str) -> bool:
    """A RUNNING trial FAIL with ``fail_kind`` and ``fail_reason``; False where another process
    finished it first."""
    from optuna.exceptions import UpdateFinishedTrialError
    from optuna.trial import TrialState

    try:
        study._storage.set_trial_user_attr(trial._trial_id, "fail_kind", kind)
        study._storage.set_trial_user_attr(trial._trial_id, "fail_reason", reason)
        study.tell(trial.number, state=TrialState.FAIL, skip_if_finished=True)
    except UpdateFinishedTrialError:
        return False
    return True


def fail_trials_of(study, pids: set[int], kind: str, reason: str) -> list[int]:
    """Mark RUNNING trials of this host's processes ``pids`` FAIL (``fail_kind=kind``): what a
    sweep command does for its stopped workers whose own mark did not land (a signal that came
    while the worker held the journal's lock); returns their numbers."""
    from optuna.trial import TrialState

    failed = []
    for t in study.get_trials(deepcopy=False, states=(TrialState.RUNNING,)):
        process = t.user_attrs.get("process") or {}
        mine = process.get("host") == HOST and process.get("pid") in pids
        if mine and _mark_failed(study, t, kind, reason):
            failed.append(t.number)
    return failed


def takes_slot(trial) -> bool:
    """Whether a trial counts toward the cap: all but died, interrupted and over-cap FAILs."""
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
