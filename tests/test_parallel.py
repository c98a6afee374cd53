"""Seeded results do not depend on how runs are spread over processes: the same grid trained one
run at a time or two at a time (joblib's loky processes) gives the same metrics and weights, bit
for bit, and so do the seeded copies of ``crowdexp train``; the combination that would break
this, runs side by side in threads of one process (``backend=threading``, Hydra's joblib
launcher in threads), is refused in one line before anything runs."""

from __future__ import annotations

import hashlib
from pathlib import Path

import pandas as pd
import pytest
import torch

from crowdexp.cli import main

TINY = ["ppo.iterations=2", "max_steps=12", "scenario=circle6", "ppo.num_envs=1",
        "progress=false"]  # fmt: skip
CLOCKS = ["time", "cpu_time", "charts/samples_per_s", "charts/rollout_s", "charts/update_s"]


def numbers(root: Path) -> dict[str, tuple[str, str]]:
    """``{run: (hash of metrics.csv less its clock columns, hash of the final weights)}``."""
    out = {}
    for metrics in sorted(root.rglob("metrics.csv")):
        table = pd.read_csv(metrics).drop(columns=CLOCKS)
        weights = torch.load(metrics.parent / "checkpoint.pt", weights_only=False)["model"]
        blob = b"".join(v.numpy().tobytes() for _, v in sorted(weights.items()))
        out[str(metrics.parent.relative_to(root))] = (
            hashlib.sha256(table.to_csv().encode()).hexdigest(),
            hashlib.sha256(blob).hexdigest(),
        )
    return out


def test_a_grid_gives_the_same_numbers_one_or_two_runs_at_a_time(tmp_path, capsys):
    grid = ["run", "experiment=study_small", "grids=pairs", "dynamics=polar_vel",
            "frame=egocentric,absolute", "seeds=2", "hparams=reference", *TINY]  # fmt: skip
    for jobs in (1, 2):
        root = tmp_path / f"jobs{jobs}"
        args = [f"out_root={root}", f"results={tmp_path / f'tables{jobs}'}", f"n_jobs={jobs}"]
        assert main([*grid, *args]) == 0, capsys.readouterr().err
    one, two = numbers(tmp_path / "jobs1"), numbers(tmp_path / "jobs2")
    assert len(one) == 4 and one == two


def test_seeded_copies_give_the_same_numbers_one_or_two_at_a_time(tmp_path, capsys):
    for jobs in (1, 2):
        args = ["train", "seeds=2", f"n_jobs={jobs}", f"out_root={tmp_path / f'jobs{jobs}'}"]
        assert main([*args, *TINY]) == 0, capsys.readouterr().err
    one, two = numbers(tmp_path / "jobs1"), numbers(tmp_path / "jobs2")
    assert len(one) == 2 and one == two


@pytest.mark.parametrize("argv", [
    ["run", "experiment=study_small", "backend=threading", "n_jobs=2", "dry_run=true"],
    ["run", "experiment=study_small", "backend=threading", "dry_run=true"],  # n_jobs=-1: cores
    ["train", "-m", "seed=0,1", "hydra.launcher.backend=threading", "n_jobs=2", *TINY],
    ["train", "seeds=2", "hydra.launcher.prefer=threads", *TINY],
])  # fmt: skip
def test_runs_in_threads_side_by_side_are_refused(argv, tmp_path, capsys, monkeypatch):
    monkeypatch.chdir(tmp_path)
    assert main(argv) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "share torch's random generator" in err, err
    assert "allowed:" in err and "n_jobs=1" in err
    assert list(tmp_path.iterdir()) == []


def test_threads_one_run_at_a_time_are_allowed(tmp_path, capsys, monkeypatch):
    monkeypatch.chdir(tmp_path)
    argv = ["run", "experiment=study_small", "backend=threading", "n_jobs=1", "dry_run=true"]
    assert main(argv) == 0, capsys.readouterr().err
