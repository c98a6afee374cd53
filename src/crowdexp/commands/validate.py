"""``crowdexp validate``: the pedestrian-science checks of baselines and trained runs."""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path

import torch

from crowdexp.analysis.pedestrian.validation import (
    CHECKS,
    FD_MEASURE,
    FD_RULE,
    FD_WARMUP,
    bottleneck,
    bottleneck_fit,
    check_policy,
    fd_summary,
    figure_from_table,
    fundamental_diagram,
    juelich,
    rimea1,
    write_table,
)
from crowdexp.baselines.evaluate import policy_names
from crowdexp.errors import ConfigError, check_choice
from crowdexp.params import N_JOBS, SEED_MAX, param
from crowdexp.sim.validation_scenarios import MAX_RING_DENSITY


# ---------------------------------------------------------------------------------------- CLI
@dataclass
class ValidateOptions:
    """Options of ``crowdexp validate``."""

    check: str = param("", "fd | rimea1 | juelich | bottleneck | all (positional)")
    policy: list[str] = param(
        factory=lambda: [*policy_names()],
        doc="baselines, run directories, shipped policies (by name or path)",
    )
    densities: list[float] = param(
        factory=lambda: [0.5, 1, 2, 3, 4], doc="fd [1/m^2]", gt=0, le=MAX_RING_DENSITY
    )
    widths: list[float] = param(
        factory=lambda: [0.8, 1.0, 1.2, 1.6, 2.0, 2.4], doc="[m]", gt=0.4, lt=19.0
    )
    n_agents: int = param(100, "bottleneck: agents in the room", ge=2)
    speed_sd: float = param(
        0.0, "fd, bottleneck: sd of the baselines' desired speeds [m/s]", ge=0, lt=1
    )
    seeds: int = param(3, "fd: ring runs per density, with seeds seed, seed + 1, ...", ge=1, le=100)
    warmup: float = param(
        FD_WARMUP, "fd: seconds before the measurement (the rule needs >= 30)", ge=0, le=3600
    )
    measure: float = param(FD_MEASURE, "fd: seconds measured (the rule needs >= 50)", ge=1, le=3600)
    seed: int = param(0, "layout seed (fd: the first of its seeds)", ge=0, le=SEED_MAX - 100)
    out: str = param("outputs/validation", "CSV files and figures go here")
    threads: int = param(1, "torch threads", ge=1, le=1024)
    n_jobs: int = param(
        1,
        "fd, bottleneck: runs at a time (worker processes, one thread each; -1: cores)",
        **N_JOBS,
    )

    def validate(self) -> None:
        from crowdexp.command_options import check_list
        from crowdexp.paths import check_writable_dir

        check_choice("validate: check", self.check, CHECKS)
        allowed = (f"{', '.join(policy_names())}, run directories or shipped policies, e.g. "
                   "policy=[orca,RUN_DIR,circle6_demo]")  # fmt: skip
        check_list("policy", self.policy, allowed)
        check_list("densities", self.densities, "densities, e.g. densities=[0.5,1,2]")
        check_list("widths", self.widths, "widths, e.g. widths=[0.8,1.2]")
        if self.check in ("bottleneck", "all") and len(set(self.widths)) < 2:
            raise ConfigError(
                f"widths={self.widths}: the bottleneck check fits a line of flow against width; "
                "allowed: at least 2 distinct widths, e.g. widths=[0.8,1.2]"
            )
        for spec in self.policy:
            check_policy(spec)
        check_writable_dir("out", self.out)

    @staticmethod
    def extra_help() -> str:
        from crowdexp.command_options import policy_params_help

        return policy_params_help()


def policy_specs(opts: ValidateOptions, params: list[str]) -> list:
    """The policies to validate: each baseline's config with the ``policy.<param>=value``
    arguments ``params`` (:func:`crowdexp.command_options.baseline_configs`), run directories as
    they are. RiMEA 1 and Juelich prescribe the walker's speed: ``policy.desired_speed`` is
    refused there."""
    from crowdexp.command_options import baseline_configs

    if opts.check in ("rimea1", "juelich", "all") and any(
        p.startswith("policy.desired_speed=") for p in params
    ):
        raise ConfigError(
            f"validate {opts.check}: policy.desired_speed is set by RiMEA 1 (1.33 m/s) and "
            "Juelich (1 m/s); allowed with fd and bottleneck"
        )
    from crowdexp.analysis.pedestrian.validation import check_policy

    configs = baseline_configs(opts.policy, params, "validate")
    # a trained policy as its directory: a shipped policy's name resolves to its path
    return [configs[spec] if spec in configs else check_policy(spec) for spec in opts.policy]


def validate_main(args: list[str]) -> int:
    """``crowdexp validate CHECK [policy=[...]] [policy.<param>=value] [densities=[...]] ...``
    (module docstring)."""
    from crowdexp.command_options import parse_command, split_policy_params

    params, args = split_policy_params(args)
    opts = parse_command(ValidateOptions, args, "validate", ("check",))
    policies = policy_specs(opts, params)
    seed, speed_sd, out = opts.seed, opts.speed_sd, Path(opts.out)
    torch.set_num_threads(opts.threads)
    chosen = ("fd", "rimea1", "juelich", "bottleneck") if opts.check == "all" else (opts.check,)

    def log(line: str) -> None:
        print(f"  {line}", flush=True)

    for name in chosen:
        if name == "fd":
            print(f"fd rule (fixed in advance): {FD_RULE}")
            seeds = list(range(seed, seed + opts.seeds))
            table = fundamental_diagram(policies, opts.densities, seeds, log, speed_sd,
                                        opts.warmup, opts.measure, opts.n_jobs,
                                        out / "fd_partial.csv")  # fmt: skip
            (out / "fd_partial.csv").unlink()
            full = opts.warmup >= FD_WARMUP and opts.measure >= FD_MEASURE
            summary = fd_summary(table, full)
            fd_csv = write_table(table, out / "fd.csv")
            written = f"{fd_csv}, {write_table(summary, out / 'fd_summary.csv')}"
            plot = figure_from_table(out / "fd.csv")
            print(f"wrote {written} and {plot}")
            for r in table[~table["stationary"]].itertuples():
                print(f"fd NON-STATIONARY: {r.policy} rho={r.set_density:g} seed={r.seed}: "
                      f"{r.speed_first_half:.3f} -> {r.speed_second_half:.3f} m/s")  # fmt: skip
            for r in summary.itertuples():
                note = "" if full else " (runs shorter than the rule asks)"
                print(f"fd: {r.policy}: RMSE to Weidmann {r.rmse_mean:.3f} +- {r.rmse_sd:.3f} m/s "
                      f"over {r.seeds} seeds (Voronoi {r.voronoi_rmse_mean:.3f} +- "
                      f"{r.voronoi_rmse_sd:.3f}), stationary: {r.all_stationary}, contacts "
                      f"{r.contacts_per_agent_s:.3g} and reward {r.reward_per_agent_s:.3g} per "
                      f"agent and second: {r.verdict}{note}")  # fmt: skip
        elif name in ("rimea1", "juelich"):
            table = (rimea1 if name == "rimea1" else juelich)(policies, seed, log)
            print(f"wrote {write_table(table, out / f'{name}.csv')}")
            for p, part in table.groupby("policy", sort=False):
                times = ", ".join(f"{t:.2f} s" for t in part["travel_time_s"])
                verdict = "pass" if part["passed"].all() else "FAIL"
                print(f"{name}: {p}: {times}: {verdict}")
        else:
            table = bottleneck(policies, opts.widths, opts.n_agents, seed, log, speed_sd,
                               opts.n_jobs)  # fmt: skip
            written = write_table(table, out / "bottleneck.csv")
            print(f"wrote {written} and {figure_from_table(written)}")
            for p, f in bottleneck_fit(table).items():
                verdict = "pass" if f["passed"] else "FAIL"
                if math.isnan(f["slope"]):  # fewer than 2 widths with a measured flow
                    print(f"bottleneck: {p}: no fit (a flow was measured at fewer than 2 "
                          f"widths: too few got through): {verdict}")  # fmt: skip
                    continue
                print(f"bottleneck: {p}: flow = {f['slope']:.2f} w + {f['intercept']:.2f} "
                      f"(R^2 {f['r2']:.2f}): {verdict}")  # fmt: skip
    return 0
