"""Every file the package writes goes through here (a test greps for writes that do not).

A whole file is written to a temporary file in the same directory and renamed over the target
(``os.replace``), so a reader sees the old file or the new one, never half of one; the
temporary file is removed when anything goes wrong (an exception, KeyboardInterrupt). An
``OSError`` of the write (disk full, quota, read-only file system, no permission, a directory
where the file should be, ...) becomes one :class:`~crowdexp.errors.WriteFailed` naming the
path: ``no space left on device writing runs/x/checkpoint.pt; ...``.

Appends (``metrics.csv``, the sweep journal) cannot go through a rename: :func:`appending`
translates their errors the same way and cuts the file back to its length before the failed
append, where it can; a reader of an appended file tolerates a torn last line anyway
(:func:`crowdexp.runs.rundir.read_metrics_rows` drops it, the journal sets it aside).

Standard output: :func:`guard_stdout` (taken by the CLI) makes a closed stdout
(``crowdexp evaluate RUN | head -1``) harmless: the first write that meets EPIPE points
stdout at ``/dev/null``, so training keeps going and writes its files, and the CLI exits
quietly with status 141 (128 + SIGPIPE, what a shell reports for a tool killed by SIGPIPE)
once the command is done.
"""

from __future__ import annotations

import contextlib
import errno
import io
import os
import secrets
import sys
from collections.abc import Iterator
from pathlib import Path
from typing import IO, Any

from crowdexp.errors import WriteFailed

# errno -> what happened, as the one line says it
WHAT = {
    errno.ENOSPC: "no space left on device",
    errno.EDQUOT: "disk quota exceeded",
    errno.EROFS: "read-only file system",
    errno.EACCES: "permission denied",
    errno.EPERM: "operation not permitted",
    errno.EISDIR: "a directory is in the way",
    errno.ENOTDIR: "a part of the path is a file, not a directory",
    errno.ENAMETOOLONG: "file name too long",
    errno.EEXIST: "a file is in the way of a directory",
}
ATOMIC_NOTE = "the previous file, if any, is unchanged"
APPEND_NOTE = "the file keeps its earlier lines"


def write_error(
    e: OSError, path: str | Path, action: str = "writing", note: str = ""
) -> WriteFailed:
    """The one-line error of ``e`` (any OSError) met while ``action`` ``path``."""
    what = WHAT.get(e.errno) or (e.strerror or type(e).__name__).lower()
    return WriteFailed(f"{what} {action} {path}" + (f"; {note}" if note else ""))


@contextlib.contextmanager
def translate(path: str | Path, action: str = "writing", note: str = "") -> Iterator[None]:
    """OSError inside the block -> :class:`WriteFailed` naming ``path`` (one line)."""
    try:
        yield
    except WriteFailed:
        raise
    except OSError as e:
        raise write_error(e, path, action, note) from None


def _make_parent(path: Path) -> None:
    with translate(path.parent, "creating the folder of", f"nothing was written to {path.name}"):
        path.parent.mkdir(parents=True, exist_ok=True)


def _prepare(path: Path) -> None:
    _make_parent(path)
    if path.is_dir():
        raise WriteFailed(f"{WHAT[errno.EISDIR]} writing {path} (it is a directory); remove it "
                          "or write elsewhere")  # fmt: skip


def temporary_name(path: Path, keep_suffix: bool = False) -> Path:
    """``.<name>.<pid>-<random>.tmp`` next to ``path`` (``keep_suffix``: ``...tmp.<suffix>``,
    for writers that pick the format from the file name)."""
    tag = f"{os.getpid()}-{secrets.token_hex(3)}"
    if keep_suffix:
        return path.with_name(f".{path.stem}.{tag}.tmp{path.suffix}")
    return path.with_name(f".{path.name}.{tag}.tmp")


@contextlib.contextmanager
def atomic_path(path: str | Path, fsync: bool = False, keep_suffix: bool = False) -> Iterator[Path]:
    """A temporary path for a writer that takes a file name (``torch.save``, pandas, pillow);
    renamed over ``path`` when the block ends, removed if it raises."""
    path = Path(path)
    _prepare(path)
    tmp = temporary_name(path, keep_suffix)
    try:
        with translate(path, note=ATOMIC_NOTE):
            yield tmp
            if fsync:
                fd = os.open(tmp, os.O_RDONLY)
                try:
                    os.fsync(fd)
                finally:
                    os.close(fd)
            os.replace(tmp, path)
    except BaseException:
        with contextlib.suppress(OSError):
            tmp.unlink()
        raise


@contextlib.contextmanager
def atomic_directory(path: str | Path) -> Iterator[Path]:
    """A directory written whole (a shipped policy): the block writes into a temporary sibling
    directory, which replaces ``path`` when the block ends (an old ``path`` is moved aside, then
    removed); on any failure the temporary directory goes and ``path`` is left as it was."""
    import shutil

    path = Path(path)
    _make_parent(path)  # a directory may stand at path: it is the one replaced
    tmp = temporary_name(path)
    old = path.with_name(f".{path.name}.old")
    try:
        with translate(path, "creating", note="the previous directory, if any, is unchanged"):
            tmp.mkdir()
            yield tmp
            if path.exists():
                shutil.rmtree(old, ignore_errors=True)
                os.replace(path, old)
            os.replace(tmp, path)
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
        shutil.rmtree(old, ignore_errors=True)


@contextlib.contextmanager
def atomic_open(path: str | Path, mode: str = "w", fsync: bool = False, **kwargs) -> Iterator[IO]:
    """``open(tmp, mode, **kwargs)``, renamed over ``path`` when the block ends (``mode``: "w"
    or "wb"; text is UTF-8 unless ``encoding=`` says otherwise)."""
    if mode not in ("w", "wb"):
        raise ValueError(f"atomic_open: mode {mode!r}; allowed: 'w', 'wb'")
    if mode == "w":
        kwargs.setdefault("encoding", "utf-8")
    with (
        atomic_path(path) as tmp,
        translate(path, note=ATOMIC_NOTE),
        open(tmp, mode, **kwargs) as f,
    ):
        yield f
        if fsync:
            f.flush()
            os.fsync(f.fileno())


def write_text(path: str | Path, text: str, fsync: bool = False) -> Path:
    with atomic_open(path, "w", fsync=fsync) as f:
        f.write(text)
    return Path(path)


def write_bytes(path: str | Path, data: bytes, fsync: bool = False) -> Path:
    with atomic_open(path, "wb", fsync=fsync) as f:
        f.write(data)
    return Path(path)


def write_json(path: str | Path, obj: Any, newline: bool = True, **kwargs) -> Path:
    """Strict JSON (:func:`crowdexp.jsonio.dumps`; ``kwargs`` as json's)."""
    from crowdexp.jsonio import dumps

    return write_text(path, dumps(obj, **kwargs) + ("\n" if newline else ""))


def write_yaml(path: str | Path, config) -> Path:
    """An OmegaConf config (or a plain mapping) as YAML, as ``OmegaConf.save`` writes it."""
    from omegaconf import OmegaConf

    if not OmegaConf.is_config(config):
        config = OmegaConf.create(config)
    return write_text(path, OmegaConf.to_yaml(config))


def save_torch(path: str | Path, obj: Any, fsync: bool = True) -> Path:
    """``torch.save`` (fsync'ed by default: a checkpoint is what a run resumes from). Serialised
    in memory first: torch's own file writer reports a full disk as a RuntimeError of its C++
    stream ("unexpected pos ..."), not as an OSError with an errno."""
    import torch

    buffer = io.BytesIO()
    torch.save(obj, buffer)
    return write_bytes(path, buffer.getbuffer(), fsync=fsync)


def save_npz(path: str | Path, arrays: dict, compressed: bool = True) -> Path:
    import numpy as np

    with atomic_open(path, "wb") as f:
        (np.savez_compressed if compressed else np.savez)(f, **arrays)
    return Path(path)


def write_csv(path: str | Path, frame, **kwargs) -> Path:
    """``frame.to_csv(path, **kwargs)`` of a pandas DataFrame (no compression)."""
    with atomic_open(path, "w", newline="") as f:
        frame.to_csv(f, **kwargs)
    return Path(path)


def write_parquet(path: str | Path, frame, **kwargs) -> Path:
    """``frame.to_parquet`` (serialised in memory first, as :func:`save_torch`: pyarrow's
    writer does not always give the errno)."""
    buffer = io.BytesIO()
    frame.to_parquet(buffer, **kwargs)
    return write_bytes(path, buffer.getbuffer())


def save_figure(fig, path: str | Path, **kwargs) -> Path:
    """``fig.savefig`` through a temporary file (the format from ``path``'s suffix unless
    ``format=`` is given); see :func:`crowdexp.viz.files.save_figure` for the stamp-free one."""
    path = Path(path)
    kwargs.setdefault("format", path.suffix.lstrip(".") or None)
    with atomic_path(path) as tmp:
        fig.savefig(tmp, **kwargs)
    return path


@contextlib.contextmanager
def appending(path: str | Path, mode: str = "a", **kwargs) -> Iterator[IO]:
    """``open(path, mode)`` for appending ("a" or "ab"): an OSError becomes
    :class:`WriteFailed`, and the file is cut back to its length before this append where it
    can be (a torn last line left by a kill is the reader's to drop)."""
    path = Path(path)
    if mode not in ("a", "ab"):
        raise ValueError(f"appending: mode {mode!r}; allowed: 'a', 'ab'")
    if mode == "a":
        kwargs.setdefault("encoding", "utf-8")
    with translate(path, "appending to", APPEND_NOTE):
        size = path.stat().st_size if path.is_file() else None
        try:
            with open(path, mode, **kwargs) as f:
                yield f
        except BaseException:
            if size is not None:
                with contextlib.suppress(OSError):
                    os.truncate(path, size)
            raise


# ------------------------------------------------------------------------------------ stdout
class _Guarded:
    """A stand-in for ``sys.stdout``: writes and flushes that meet a closed reader (EPIPE)
    point file descriptor 1 at ``/dev/null`` and are dropped from then on."""

    def __init__(self, stream):
        self._stream = stream
        self.closed_reader = False

    def _closed(self) -> None:
        self.closed_reader = True
        with contextlib.suppress(OSError, ValueError, AttributeError):
            devnull = os.open(os.devnull, os.O_WRONLY)
            os.dup2(devnull, self._stream.fileno())
            os.close(devnull)

    def _guard(self, call, *args):
        if self.closed_reader:
            with contextlib.suppress(OSError, ValueError):
                return call(*args)  # into /dev/null now: the buffer empties there
            return None
        try:
            return call(*args)
        except BrokenPipeError:
            self._closed()
        except OSError as e:
            if e.errno != errno.EPIPE:
                raise
            self._closed()
        with contextlib.suppress(OSError, ValueError):
            self._stream.flush()  # what the buffer held goes to /dev/null
        return len(args[0]) if args else None

    def write(self, text):
        return self._guard(self._stream.write, text)

    def flush(self):
        return self._guard(self._stream.flush)

    def __getattr__(self, name):
        return getattr(self._stream, name)


_STATE: dict[str, _Guarded | None] = {"guard": None}


@contextlib.contextmanager
def guard_stdout() -> Iterator[_Guarded]:
    """Within the block ``sys.stdout`` survives a closed reader (:class:`_Guarded`); the
    guard's ``closed_reader`` says whether that happened. The stream is flushed at the end."""
    if isinstance(sys.stdout, _Guarded):
        yield sys.stdout
        return
    saved = sys.stdout
    guard = _Guarded(saved)
    sys.stdout, _STATE["guard"] = guard, guard
    try:
        yield guard
    finally:
        guard.flush()
        sys.stdout, _STATE["guard"] = saved, None


def stdout_closed() -> bool:
    """Whether the reader of stdout went away during :func:`guard_stdout`."""
    guard = _STATE["guard"]
    return bool(guard and guard.closed_reader)
