"""A run's TensorBoard scalars, ``<run_dir>/tb/``, written through :mod:`crowdexp.fileio`.

TensorBoard reads any file of ``tb/`` whose name holds ``tfevents``: a sequence of records (a
length, its masked CRC-32C, an ``Event`` protocol buffer, its masked CRC-32C; TensorBoard's own
:class:`~tensorboard.summary.writer.record_writer.RecordWriter` frames them). torch's
``SummaryWriter`` writes them from a thread of its own, where a full disk is a traceback of that
thread and a second one at ``close``. Here each training iteration appends one ``Event`` (every
finite float of the iteration's ``metrics.csv`` row) to ``tb/events.out.tfevents.crowdexp``
through :func:`crowdexp.fileio.appending`, in the training's own thread: a failed append is one
:class:`~crowdexp.errors.WriteFailed` line naming the file, and the file is cut back to its
last whole record.

On resume the file keeps only the events before the resumed iteration (what ``SummaryWriter``'s
``purge_step`` asks of TensorBoard), rewritten whole through :func:`crowdexp.fileio.write_bytes`;
event files of other writers in ``tb/`` (runs trained before this module) are folded into it.
"""

from __future__ import annotations

import io
import math
import time
from pathlib import Path

from crowdexp.fileio import appending, write_bytes

EVENT_FILE = "events.out.tfevents.crowdexp"


def tag(key: str) -> str:
    """The TensorBoard tag of a ``metrics.csv`` column: ``episode/<key>`` unless it has a
    section (``losses/policy``, ``charts/samples_per_s``)."""
    return key if "/" in key else f"episode/{key}"


def scalars(row: dict) -> dict[str, float]:
    """The scalars of one iteration's row: its finite floats, tagged (:func:`tag`); the
    iteration itself and integers (``samples``) are left out."""
    return {
        tag(k): v
        for k, v in row.items()
        if k != "iteration" and isinstance(v, float) and math.isfinite(v)
    }


def _record(event) -> bytes:
    from tensorboard.summary.writer.record_writer import RecordWriter

    buffer = io.BytesIO()
    RecordWriter(buffer).write(event.SerializeToString())
    return buffer.getvalue()


def _version_event():
    from tensorboard.compat.proto.event_pb2 import Event

    return Event(wall_time=time.time(), file_version="brain.Event:2")


def _scalar_event(step: int, values: dict[str, float], wall_time: float):
    from tensorboard.compat.proto.event_pb2 import Event
    from tensorboard.compat.proto.summary_pb2 import Summary

    summary = Summary(value=[Summary.Value(tag=k, simple_value=v) for k, v in values.items()])
    return Event(wall_time=wall_time, step=step, summary=summary)


def read_events(path: Path) -> list:
    """The whole records of one event file as ``Event`` messages, read by TensorBoard's own
    loader, unconverted (a torn last record, left by a kill mid-append, is dropped)."""
    from tensorboard.backend.event_processing.event_file_loader import LegacyEventFileLoader

    return list(LegacyEventFileLoader(str(path)).Load())


class EventLog:
    """``<tb_dir>/events.out.tfevents.crowdexp``: one event per logged iteration (module
    docstring). ``start``: the iteration training starts from; events of the same or later
    steps, left by an interrupted run, are dropped."""

    def __init__(self, tb_dir: Path, start: int = 0):
        self.path = Path(tb_dir) / EVENT_FILE
        kept = [_version_event()]
        others = sorted(p for p in Path(tb_dir).glob("*tfevents*") if p != self.path)
        for file in [*others, self.path] if start else []:
            if file.is_file():
                kept += [e for e in read_events(file) if e.HasField("summary") and e.step < start]
        write_bytes(self.path, b"".join(_record(e) for e in kept))
        for file in others:
            file.unlink(missing_ok=True)

    def append(self, step: int, row: dict) -> None:
        """One iteration's scalars (:func:`scalars` of its ``metrics.csv`` row) at ``step``."""
        values = scalars(row)
        if values:
            with appending(self.path, "ab") as f:
                f.write(_record(_scalar_event(step, values, time.time())))
