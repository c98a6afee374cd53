"""An Optuna journal file that survives a torn record (a worker killed in the middle of a write).

Optuna's :class:`~optuna.storages.journal.JournalFileBackend` appends one JSON record per line.
A worker killed mid-write leaves a partial last line; the next append then glues a complete
record onto it, and from then on every read of the journal fails with a JSON decode error, so
the completed trials are unreachable. :class:`RepairingJournalFileBackend` fixes the file under
the journal's own lock:

- on open, every line that is not a JSON record is set aside: the longest JSON record that ends
  the line (a complete record glued onto a torn one) is kept, the rest is moved to the side file
  ``<journal>.torn-<timestamp>``, and one line on stderr says so;
- before each append, a partial last line (no newline, or not JSON) is set aside the same way,
  so a live worker never glues its record onto a dead sibling's half.
"""

from __future__ import annotations

import json
import os
import sys
import time
from pathlib import Path
from typing import Any

from optuna.storages.journal import JournalFileBackend
from optuna.storages.journal._file import get_lock_file

from crowdexp.fileio import APPEND_NOTE, appending, atomic_open, translate

TAIL_CHUNK = 1 << 16


def _is_record(line: bytes) -> bool:
    try:
        return isinstance(json.loads(line), dict)
    except ValueError:
        return False


def salvage(line: bytes) -> tuple[bytes, bytes]:
    """Split a bad line into (torn prefix, the longest JSON record that ends it, or b"")."""
    body = line.rstrip(b"\r\n")
    start = body.find(b"{", 1)
    while start != -1:
        if _is_record(body[start:]):
            return body[:start], body[start:] + b"\n"
        start = body.find(b"{", start + 1)
    return body, b""


def _set_aside(path: Path, torn: list[bytes], why: str) -> Path:
    side = path.with_name(f"{path.name}.torn-{time.strftime('%Y%m%d-%H%M%S')}-{os.getpid()}")
    with appending(side, "ab") as f:
        for t in torn:
            f.write(t.rstrip(b"\n") + b"\n")
    n = sum(len(t) for t in torn)
    print(f"note: journal {path}: {why} ({n} bytes) set aside in {side}; the sweep continues "
          "with every complete record", file=sys.stderr, flush=True)  # fmt: skip
    return side


def repair_file(path: str | Path) -> Path | None:
    """Set aside every non-record of the journal (call under its lock); the side file or None."""
    path = Path(path)
    if not path.exists():
        return None
    data = path.read_bytes()
    lines = data.splitlines(keepends=True)
    if all(line.endswith(b"\n") and _is_record(line) for line in lines):
        return None
    kept, torn = [], []
    for line in lines:
        if line.endswith(b"\n") and _is_record(line):
            kept.append(line)
            continue
        prefix, record = salvage(line)
        torn.append(prefix)
        if record:
            kept.append(record)
    with atomic_open(path, "wb", fsync=True) as f:
        f.write(b"".join(kept))
    return _set_aside(path, torn, f"{len(torn)} partial record(s), a worker killed mid-write")


def repair_tail(path: str | Path) -> Path | None:
    """Set aside a partial last line (call under the journal's lock); the side file or None."""
    path = Path(path)
    # in place (readers keep byte offsets into the journal), under its lock: not a rename
    with translate(path, "repairing", APPEND_NOTE), path.open("rb+") as f:
        size = f.seek(0, os.SEEK_END)
        if size == 0:
            return None
        f.seek(max(0, size - TAIL_CHUNK))
        tail = f.read()
        if tail.endswith(b"\n"):
            cut = tail.rstrip(b"\n").rfind(b"\n") + 1
            if cut == 0 and size > len(tail):
                return None  # a last line longer than the chunk: leave it to the open-time scan
            if _is_record(tail[cut:]):
                return None
        else:
            cut = tail.rfind(b"\n") + 1
            if cut == 0 and size > len(tail):
                return None
        last = tail[cut:]
        prefix, record = salvage(last) if last.endswith(b"\n") else (last, b"")
        f.truncate(size - len(tail) + cut)
        f.seek(0, os.SEEK_END)
        f.write(record)
        f.flush()
        os.fsync(f.fileno())
    return _set_aside(path, [prefix], "a partial last record, a worker killed mid-write")


class RepairingJournalFileBackend(JournalFileBackend):
    """:class:`JournalFileBackend` that sets torn records aside (see the module docstring)."""

    def __init__(self, file_path: str) -> None:
        super().__init__(file_path)
        with get_lock_file(self._lock):
            repair_file(self._file_path)

    def append_logs(self, logs: list[dict[str, Any]]) -> None:
        with get_lock_file(self._lock):
            repair_tail(self._file_path)
            text = "\n".join([json.dumps(log, separators=(",", ":")) for log in logs]) + "\n"
            with appending(self._file_path, "ab") as f:  # a failed append is cut back off
                f.write(text.encode("utf-8"))
                f.flush()
                os.fsync(f.fileno())
