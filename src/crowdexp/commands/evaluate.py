"""``crowdexp evaluate``: re-evaluate a trained run, or a baseline, as JSON."""

from __future__ import annotations

from dataclasses import dataclass

from crowdexp.baselines.evaluate import policy_names
from crowdexp.errors import ConfigError, check_choice
from crowdexp.params import param
from crowdexp.runs.evaluate import evaluate_run


@dataclass
class EvaluateOptions:
    """Options of ``crowdexp evaluate``; ``policy.<param>=`` sets a baseline's parameter, every
    other ``key=value`` is a run override."""

    run_dir: str = param(
        "",
        "trained run directory (config.yaml, checkpoint.pt), or a shipped policy's name or "
        "path (results/policies/NAME); or policy=",
    )
    policy: str = param("", "a baseline instead of a trained run: " + " | ".join(policy_names()))
    episodes: int = param(
        4, "evaluation episodes per action mode (sampled, mean action)", ge=1, le=10_000
    )
    trajectory: bool = param(False, "record one mean-action episode into RUN_DIR/trajectory.npz")

    def validate(self) -> None:
        if self.policy:
            check_choice("policy", self.policy, policy_names())
        if bool(self.policy) == bool(self.run_dir):
            raise ConfigError(
                "evaluate: allowed: one run directory with episodes=N trajectory=true|false "
                f"[scenario=... max_steps=...], or policy={'|'.join(policy_names())} with "
                "policy.<param>=value and run overrides"
            )

    @staticmethod
    def extra_help() -> str:
        from crowdexp.command_options import policy_params_help

        return policy_params_help()


def evaluate_main(args: list[str]) -> dict:
    """``crowdexp evaluate RUN_DIR [episodes=4] [trajectory=false] [scenario=... max_steps=...]``
    (RUN_DIR: a run directory, or a shipped policy's name or path) or ``crowdexp evaluate
    policy=orca|social_force|cfsm [policy.<param>=value ...] [episodes=4] [run overrides]``."""
    from crowdexp.command_options import (
        baseline_configs,
        parse_command,
        split_policy_params,
        split_run_overrides,
    )

    params, args = split_policy_params(args)
    own, overrides = split_run_overrides(EvaluateOptions, args)
    opts = parse_command(EvaluateOptions, own, "evaluate", ("run_dir",))
    if opts.policy:
        from crowdexp.baselines.evaluate import evaluate_baseline
        from crowdexp.compose import compose_run

        cfg = baseline_configs([opts.policy], params, "evaluate")[opts.policy]
        # the crowd it walks in; the baselines drive cart_vel, so another dynamics= is refused
        run = compose_run(["dynamics=cart_vel", *overrides])
        return evaluate_baseline(cfg, run, opts.episodes)
    if params:
        raise ConfigError(
            f"evaluate RUN_DIR: {params[0]!r} sets a baseline's parameter; allowed with "
            f"policy={'|'.join(policy_names())} instead of a run directory"
        )
    from crowdexp.compose import settings
    from crowdexp.config import values_of
    from crowdexp.runs.policies import resolve

    changes = values_of(settings(overrides))  # the scenario and max_steps to evaluate in
    return evaluate_run(resolve(opts.run_dir), opts.episodes, opts.trajectory, changes)
