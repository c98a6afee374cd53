"""TensorBoard's scalars of a run (``tb/``), written through fileio (crowdexp.runs.events).

TensorBoard's own reader (``EventAccumulator``) must read every scalar of ``metrics.csv`` back;
a resume drops the events of the iterations it trains again; a failed append is one line
naming the file and leaves whole records only.
"""

from __future__ import annotations

import errno
import math

import pandas as pd
import pytest

from crowdexp import fileio
from crowdexp.compose import compose_run
from crowdexp.errors import WriteFailed
from crowdexp.runs.events import EVENT_FILE, EventLog, read_events, tag
from crowdexp.runs.train import train
from test_io_reliability import _FullDisk  # half a write, then the errno

TINY = ["ppo.iterations=3", "ppo.epochs=1", "ppo.minibatch_size=512", "max_steps=12",
        "eval_episodes=1", "scenario=circle6", "ppo.num_envs=1", "progress=false"]  # fmt: skip


def _accumulated(tb_dir):
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    acc = EventAccumulator(str(tb_dir), size_guidance={"scalars": 0})
    acc.Reload()
    return {t: [(e.step, e.value) for e in acc.Scalars(t)] for t in acc.Tags()["scalars"]}


def test_tensorboard_reads_back_every_scalar_of_metrics_csv(tmp_path):
    run = tmp_path / "run"
    train(compose_run([*TINY, f"run_dir={run}"]))
    assert [p.name for p in (run / "tb").iterdir()] == [EVENT_FILE]
    scalars = _accumulated(run / "tb")
    metrics = pd.read_csv(run / "metrics.csv")
    logged = [c for c in metrics.columns if c not in ("iteration", "samples")]
    assert sorted(scalars) == sorted(tag(c) for c in logged if metrics[c].notna().all())
    for column in logged:
        if metrics[column].notna().all():
            steps, values = zip(*scalars[tag(column)], strict=True)
            assert list(steps) == list(metrics["iteration"])
            assert values == pytest.approx(list(metrics[column]), rel=1e-6, abs=1e-12)


def _steps(path):
    return [e.step for e in read_events(path) if e.HasField("summary")]


def test_a_resume_drops_the_events_it_trains_again_and_folds_older_files_in(tmp_path):
    tb = tmp_path / "tb"
    tb.mkdir()
    log = EventLog(tb)
    for step in range(5):
        log.append(step, {"iteration": step, "reward": float(step), "samples": 7})
    from torch.utils.tensorboard import SummaryWriter  # a run trained before this module

    old = SummaryWriter(str(tb), filename_suffix=".old")
    old.add_scalar("episode/energy", 1.5, 1)
    old.add_scalar("episode/energy", 2.5, 4)
    old.close()
    EventLog(tb, start=3)
    assert [p.name for p in tb.iterdir()] == [EVENT_FILE]
    assert sorted(_steps(tb / EVENT_FILE)) == [0, 1, 1, 2]
    scalars = _accumulated(tb)
    assert scalars["episode/reward"] == [(0, 0.0), (1, 1.0), (2, 2.0)]
    assert scalars["episode/energy"] == [(1, 1.5)]
    assert "episode/samples" not in scalars  # integers are not scalars of TensorBoard's


def test_a_fresh_log_starts_empty(tmp_path):
    tb = tmp_path / "tb"
    tb.mkdir()
    log = EventLog(tb)
    log.append(0, {"reward": 1.0, "energy": math.nan, "losses/policy": math.inf})
    log.append(1, {"reward": 2.0})
    assert _steps(tb / EVENT_FILE) == [0, 1]
    EventLog(tb)  # start 0: a fresh run
    assert _steps(tb / EVENT_FILE) == []


def test_a_failed_append_is_one_line_and_leaves_whole_records(tmp_path, monkeypatch):
    tb = tmp_path / "tb"
    tb.mkdir()
    log = EventLog(tb)
    log.append(0, {"reward": 1.0})
    before = (tb / EVENT_FILE).read_bytes()
    real_open = open
    monkeypatch.setattr(fileio, "open",
                        lambda *a, **k: _FullDisk(real_open(*a, **k), errno.ENOSPC),
                        raising=False)  # fmt: skip
    with pytest.raises(WriteFailed) as info:
        log.append(1, {"reward": 2.0})
    text = str(info.value)
    assert "\n" not in text and text.startswith("no space left on device appending to "), text
    assert str(tb / EVENT_FILE) in text
    assert (tb / EVENT_FILE).read_bytes() == before


def test_a_torn_last_record_is_dropped(tmp_path):
    tb = tmp_path / "tb"
    tb.mkdir()
    log = EventLog(tb)
    log.append(0, {"reward": 1.0})
    log.append(1, {"reward": 2.0})
    path = tb / EVENT_FILE
    path.write_bytes(path.read_bytes()[:-5])  # a kill mid-append
    assert _steps(path) == [0]
    EventLog(tb, start=2)  # a resume keeps the whole records before it
    assert _steps(path) == [0]
