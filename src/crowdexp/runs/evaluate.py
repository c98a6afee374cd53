"""``crowdexp evaluate``: re-evaluate a trained run, or a classical baseline, as JSON.

A trained run can be evaluated in another scenario than it was trained in (the Deep Sets
policy does not depend on N): ``crowdexp evaluate RUN_DIR scenario=circle30`` or
``scenario.n_agents=20``; the run's perception, frame, dynamics and reward are kept.
"""

from __future__ import annotations

from pathlib import Path

from crowdexp.config import RunConfig, build_env, flat_choices
from crowdexp.errors import ConfigError
from crowdexp.runs.lock import RunLock
from crowdexp.runs.rundir import load_run_config, save_npz
from crowdexp.runs.train import evaluate_model, load_model, model_policy, record_trajectory

BASELINES = ("orca", "social_force", "cfsm")


def _other_scenario(cfg: RunConfig, overrides: list[str]) -> RunConfig:
    """The run's config with its scenario (and max_steps) replaced as the overrides say."""
    from dataclasses import replace

    from crowdexp.compose import compose_run, group_options

    bad = [o for o in overrides if not o.lstrip("+").startswith(("scenario", "max_steps"))]
    if bad:
        raise ConfigError(
            f"evaluate RUN_DIR: {bad[0]!r} cannot change; allowed keys: scenario, "
            "scenario.*, max_steps"
        )
    named = any(o.lstrip("+").startswith("scenario=") for o in overrides)
    base = []
    if not named and cfg.scenario.label() in group_options("scenario"):
        base = [f"scenario={cfg.scenario.label()}"]  # dotted keys change the run's own scenario
    other = compose_run([*base, *overrides])
    steps = other.max_steps if any(o.startswith("max_steps") for o in overrides) else None
    ppo = replace(cfg.ppo, num_envs=other.ppo.num_envs) if named else cfg.ppo  # preset's envs
    return replace(cfg, scenario=other.scenario, max_steps=steps or cfg.max_steps, ppo=ppo)


def evaluate_run(
    run_dir: Path, episodes: int, trajectory: bool, overrides: list[str] | None = None
) -> dict:
    if not (run_dir / "config.yaml").is_file() or not (run_dir / "checkpoint.pt").is_file():
        raise ConfigError(f"{run_dir} is not a run directory (needs config.yaml, checkpoint.pt)")
    cfg = load_run_config(run_dir)
    trained_in = cfg.scenario.label()
    if overrides:
        cfg = _other_scenario(cfg, overrides)
    env = build_env(cfg)
    model = load_model(run_dir, cfg, env)
    out = {
        "run_dir": str(run_dir),
        "choices": {**flat_choices(cfg), "trained_in": trained_in},
        **evaluate_model(env, model, episodes),
    }
    if trajectory:
        path = run_dir / "trajectory.npz"
        with RunLock(run_dir, "recording a trajectory into"):
            save_npz(path, record_trajectory(env, model_policy(model, "mean")))
        out["trajectory"] = str(path)
    return out
