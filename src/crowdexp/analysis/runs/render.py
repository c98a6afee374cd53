"""A run's trajectory pictures (``crowdexp render RUN_DIR``): its evaluation episode, recorded
in ``trajectory.npz``, drawn as ``trajectory.png`` and ``trajectory.gif``
(:mod:`crowdexp.viz.scene`)."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from crowdexp.errors import ConfigError


def load_trajectory(run_dir: str | Path) -> dict[str, np.ndarray]:
    """A run's ``trajectory.npz`` (written by :func:`crowdexp.sim.record.record_episode`)."""
    from crowdexp.runs.rundir import load_npz

    return load_npz(Path(run_dir) / "trajectory.npz")


def render_run(run_dir: str | Path, episodes: int = 1, rebuild: bool = False,
               fps: int = 12, stride: int = 2, out: Path | None = None) -> list[Path]:  # fmt: skip
    """Write ``trajectory.png`` and ``trajectory.gif`` into ``run_dir`` from its
    ``trajectory.npz``, recorded again from ``checkpoint.pt`` when missing (or ``rebuild``).
    ``out``: a shipped policy's directory instead (:mod:`crowdexp.runs.policies`, read-only):
    its episode is recorded into ``out/trajectory.npz`` and drawn there."""
    from crowdexp.runs.lock import RunLock
    from crowdexp.viz.scene import save_trajectory_gif, save_trajectory_png

    run_dir = Path(run_dir)
    if out is not None:
        from crowdexp.runs.policies import record_policy

        out = Path(out)
        if rebuild or not (out / "trajectory.npz").is_file():
            record_policy(run_dir, out / "trajectory.npz")
        traj = load_trajectory(out)
        return [
            save_trajectory_png(traj, out / "trajectory.png"),
            save_trajectory_gif(traj, out / "trajectory.gif", fps=fps, stride=stride),
        ]
    if not (run_dir / "config.yaml").is_file():
        raise ConfigError(f"{run_dir} is not a run directory (no config.yaml)")
    with RunLock(run_dir, "rendering"):  # it writes into the run: not while it trains
        if rebuild or not (run_dir / "trajectory.npz").is_file():
            if not (run_dir / "checkpoint.pt").is_file():
                raise ConfigError(
                    f"{run_dir} has no trajectory.npz and no checkpoint.pt to record one"
                )
            from crowdexp.runs.evaluate import evaluate_run

            evaluate_run(run_dir, episodes=episodes, trajectory=True)
        traj = load_trajectory(run_dir)
        return [
            save_trajectory_png(traj, run_dir / "trajectory.png"),
            save_trajectory_gif(traj, run_dir / "trajectory.gif", fps=fps, stride=stride),
        ]
