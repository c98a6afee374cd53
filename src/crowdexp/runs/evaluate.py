"""``crowdexp evaluate``: re-evaluate a trained run, or a classical baseline, as JSON.

A trained run can be evaluated in another scenario than it was trained in (the Deep Sets
policy does not depend on N): ``crowdexp evaluate RUN_DIR scenario=circle30`` or
``scenario.n_agents=20``; the run's perception, frame, dynamics and reward are kept. The command
line (:mod:`crowdexp.commands.evaluate`) reads those overrides into typed values.
"""

from __future__ import annotations

from collections.abc import Mapping
from pathlib import Path
from typing import Any

from crowdexp.config import RunConfig, build_env, flat_choices, with_values
from crowdexp.errors import ConfigError
from crowdexp.runs.lock import RunLock
from crowdexp.runs.policies import is_shipped, read_meta, shipped_help
from crowdexp.runs.rundir import load_run_config, save_npz
from crowdexp.runs.train import evaluate_model, load_model, model_policy, record_trajectory

CHANGEABLE = ("scenario", "max_steps")  # what an evaluation may change of a trained run


def in_other_scenario(cfg: RunConfig, changes: Mapping[str, Any]) -> RunConfig:
    """The run's config with its scenario (and max_steps) changed: ``changes`` are typed values
    of :func:`crowdexp.config.with_values` (``{"scenario": "circle30"}``: that preset, with its
    reference number of environments; ``{"scenario.n_agents": 20, "max_steps": 300}``: the
    run's own scenario with 20 agents); any other key is a one-line ConfigError."""
    bad = [key for key in changes if key.split(".")[0] not in CHANGEABLE]
    if bad:
        raise ConfigError(
            f"evaluate RUN_DIR: {bad[0]!r} cannot change; allowed keys: scenario, "
            "scenario.*, max_steps"
        )
    if "scenario" in changes:  # a named scenario brings its reference number of environments
        changes = {"ppo.num_envs": None, **changes}
    return with_values(cfg, changes)


def evaluate_run(run_dir: Path, episodes: int, trajectory: bool = False,
                 changes: Mapping[str, Any] | None = None) -> dict:  # fmt: skip
    """Evaluate the trained run in ``run_dir`` (or a shipped policy's directory,
    :mod:`crowdexp.runs.policies`) for ``episodes`` per action mode (in the
    scenario ``changes`` give it: :func:`in_other_scenario`); ``trajectory``: also record one
    mean-action episode into ``run_dir/trajectory.npz``.

    With ``trajectory``, the run's lock is held from before its checkpoint is read until the
    trajectory is written: a training of the same run (``resume=true``) cannot run meanwhile,
    so the trajectory is always the policy of the checkpoint on disk; RunLocked (one line,
    nothing written) when another process holds it."""
    shipped = is_shipped(run_dir)  # a shipped policy: weights.pt instead of checkpoint.pt
    if shipped:
        read_meta(run_dir)
    elif not (run_dir / "config.yaml").is_file() or not (run_dir / "checkpoint.pt").is_file():
        raise ConfigError(
            f"{run_dir} is not a run directory (needs config.yaml, checkpoint.pt) nor a shipped "
            f"policy ({shipped_help()})"
        )
    if trajectory and shipped:
        raise ConfigError(
            f"trajectory=true records into the run directory; {run_dir} is a shipped policy "
            "(read-only): crowdexp render NAME out=DIR records and draws one elsewhere"
        )
    if not trajectory:
        return _evaluate(run_dir, episodes, False, changes)
    with RunLock(run_dir, "recording a trajectory into"):
        return _evaluate(run_dir, episodes, True, changes)


def _evaluate(run_dir: Path, episodes: int, trajectory: bool,
              changes: Mapping[str, Any] | None) -> dict:  # fmt: skip
    own = cfg = load_run_config(run_dir)
    trained_in = cfg.scenario.label()
    if changes:
        cfg = in_other_scenario(cfg, changes)
    env = build_env(cfg)
    model = load_model(run_dir, cfg, env, trained_as=own)
    out = {
        "run_dir": str(run_dir),
        "choices": {**flat_choices(cfg), "trained_in": trained_in},
        **evaluate_model(env, model, episodes),
    }
    if trajectory:
        path = run_dir / "trajectory.npz"
        save_npz(path, record_trajectory(env, model_policy(model, "mean")))
        out["trajectory"] = str(path)
    return out
