"""A lock file per run directory, so that two processes never write one run at once.

``<run_dir>/.lock`` holds the writer's host, pid namespace, pid and process start time (JSON),
created with ``O_EXCL``. A second writer gets :class:`~crowdexp.errors.RunLocked` naming the
holder. A lock whose process is gone (same host and pid namespace, and the pid is dead or now
belongs to a process started at another time) is stale: it is taken over, with a note. A lock
from another host is never taken over automatically (delete the file once that host is known to
be done).
"""

from __future__ import annotations

import contextlib
import json
import os
import socket
import sys
import time
from pathlib import Path

from crowdexp.errors import ConfigError, RunLocked
from crowdexp.fileio import write_error

LOCK_NAME = ".lock"
HOST = socket.gethostname()


def _pid_namespace() -> str:
    try:  # containers sharing a host name may still have their own process ids
        return os.readlink("/proc/self/ns/pid")
    except OSError:
        return ""


PID_NS = _pid_namespace()


def process_start(pid: int) -> str | None:
    """Start time of process ``pid`` (``/proc``; "" where there is none), None if it is gone."""
    try:
        stat = Path(f"/proc/{pid}/stat").read_text()
        return stat.rsplit(")", 1)[1].split()[19]  # field 22: starttime in clock ticks
    except FileNotFoundError:
        if Path("/proc/self/stat").exists():
            return None
    except (OSError, IndexError):
        pass
    try:
        os.kill(pid, 0)
        return ""
    except ProcessLookupError:
        return None
    except OSError:
        return ""


def holder_alive(holder: dict) -> bool:
    """Whether the process recorded in a lock may still be running (True when unsure)."""
    if holder.get("host") != HOST or holder.get("pidns", "") != PID_NS:
        return True
    try:
        pid = int(holder["pid"])
    except (KeyError, TypeError, ValueError):
        return False  # unreadable record: no one can be holding it
    start = process_start(pid)
    return start is not None and start == holder.get("start", start)


class RunLock:
    """Context manager: hold ``<run_dir>/.lock`` while writing the run directory."""

    def __init__(self, run_dir: str | Path, what: str = "writing"):
        self.path = Path(run_dir) / LOCK_NAME
        self.what = what
        self.held = False

    def acquire(self) -> RunLock:
        me = {"host": HOST, "pidns": PID_NS, "pid": os.getpid(),
              "start": process_start(os.getpid()), "since": time.time(),
              "what": self.what}  # fmt: skip
        self._check_kind()
        for _ in range(3):
            try:
                fd = os.open(self.path, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o644)
            except FileExistsError:
                holder = self._read()
                if holder is not None and self._mine(holder):
                    return self  # this process holds it already (nested use): keep it held
                if holder is not None and holder_alive(holder):
                    since = time.strftime("%Y-%m-%d %H:%M:%S",
                                          time.localtime(holder.get("since", 0)))  # fmt: skip
                    raise RunLocked(
                        f"{self.path.parent} is locked: pid {holder.get('pid')} on "
                        f"{holder.get('host')} has been {holder.get('what', 'writing')} it since "
                        f"{since}; wait for it to finish, or stop it (a lock of a killed process "
                        f"is taken over); lock file {self.path}"
                    ) from None
                if holder is None and time.time() - self._mtime() < 2.0:
                    time.sleep(0.2)  # being written by its holder right now
                    continue
                pid = (holder or {}).get("pid", "?")
                print(f"note: taking over the stale lock of {self.path.parent} (pid {pid} is gone)",
                      file=sys.stderr)  # fmt: skip
                with contextlib.suppress(FileNotFoundError):
                    os.unlink(self.path)
                continue
            except OSError as e:
                where = self.path.parent
                raise ConfigError(f"cannot lock the run directory {where}: {e}") from None
            try:  # the O_EXCL file is the lock: written in place (fileio's rename would race)
                with os.fdopen(fd, "w") as f:
                    f.write(json.dumps(me))
            except OSError as e:
                with contextlib.suppress(OSError):
                    os.unlink(self.path)
                note = "the run is not locked"
                raise write_error(e, self.path, "writing the lock", note) from None
            self.held = True
            return self
        raise RunLocked(f"{self.path.parent}: could not take its lock {self.path}; retry")

    def _check_kind(self) -> None:
        """The lock path, if present, must be a plain file (a directory or a device there is
        not a lock: ConfigError, instead of failing on unlink)."""
        if (self.path.exists() or self.path.is_symlink()) and not self.path.is_file():
            raise ConfigError(
                f"{self.path} is not a lock file (a directory, a link or a device); allowed: a "
                "run directory whose .lock is a file or absent (remove it)"
            )

    def check(self) -> None:
        """RunLocked if another live process holds the lock now (nothing is written)."""
        self._check_kind()
        holder = self._read() if self.path.exists() else None
        if holder is not None and not self._mine(holder) and holder_alive(holder):
            raise RunLocked(
                f"{self.path.parent} is locked: pid {holder.get('pid')} on {holder.get('host')} "
                f"is {holder.get('what', 'writing')} it; wait for it to finish, or stop it; "
                f"lock file {self.path}"
            )

    @staticmethod
    def _mine(holder: dict) -> bool:
        return (holder.get("host"), holder.get("pidns", ""), holder.get("pid")) == (
            HOST, PID_NS, os.getpid()
        )  # fmt: skip

    def _read(self) -> dict | None:
        try:
            value = json.loads(self.path.read_text())
            return value if isinstance(value, dict) else None
        except (OSError, ValueError):
            return None

    def _mtime(self) -> float:
        try:
            return self.path.stat().st_mtime
        except OSError:
            return 0.0

    def release(self) -> None:
        if self.held:
            with contextlib.suppress(FileNotFoundError):
                os.unlink(self.path)
            self.held = False

    def __enter__(self) -> RunLock:
        return self.acquire()

    def __exit__(self, *exc) -> None:
        self.release()
