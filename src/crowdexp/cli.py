"""crowdexp: train and compare RL crowds. Hydra-style key=value overrides follow each command.

    crowdexp train [dynamics=polar_vel] [scenario=crossway50] [ppo.lr=3e-4] [-m seed=0,1,2]
    crowdexp evaluate RUN_DIR [episodes=8] [trajectory=true]   # or: evaluate policy=orca ...
    crowdexp sweep [pairs=polar_vel:egocentric] [trials=150] [storage=postgresql://...]
    crowdexp run experiment=all_scenarios|exponent|collision|mean_vs_sampling [seeds=2]
    crowdexp figures [roots=outputs] [out=results/figures]
    crowdexp render RUN_DIR
    crowdexp bench [what=sim|ppo|baselines|all] [quick=true]
    crowdexp show scenario=crossway50 [perception=rays agent=0]
    crowdexp analyze reward-model [c_v=0.5 ...] [--json]
    crowdexp analyze study [results=results/study_small]    # figures from committed tables
    crowdexp analyze sweep [sweeps=none:DIR,median:DIR] [results=results/sweep_demo]
    crowdexp validate fd|rimea1|juelich|bottleneck|all policy=orca,social_force,cfsm,RUN_DIR

Config groups: scenario, perception, frame, dynamics, reward, model, ppo (see conf/).
`crowdexp <command> --help` lists the options of a command; a list option is key=[a,b] (quote
it in a shell) or key=a,b.

Bad input exits with status 2 and one line naming the key, the value and what is allowed; a
training run that diverges (non-finite loss or parameters) exits with status 1 and one line.
"""

from __future__ import annotations

import argparse
import os
import sys

from crowdexp.errors import ConfigError, TrainingDiverged
from crowdexp.jsonio import dumps
from crowdexp.runtime import configure

COMMANDS = (
    "train", "evaluate", "bench", "show", "analyze", "sweep", "run", "figures", "render",
    "validate",
)  # fmt: skip
RUN_OVERRIDES = "Every other key=value is a run override (crowdexp train's keys)."
# `crowdexp <command> --help`: command -> (module, options class, positional fields, doc); the
# options class is the one that command's main parses (crowdexp.command_options.parse_command)
OPTIONS = {
    "evaluate": ("crowdexp.commands.evaluate", "EvaluateOptions", ("run_dir",),
                 "Re-evaluate a trained run (or a baseline: policy=orca) as JSON, optionally in "
                 "another crowd (scenario=..., scenario.n_agents=..., max_steps=...). "
                 + RUN_OVERRIDES),
    "bench": ("crowdexp.commands.bench", "BenchOptions", (),
              "Simulator (what=sim), training (ppo) and baseline throughput, as CSV files."),
    "show": ("crowdexp.commands.show", "ShowOptions", (),
             "Reset one environment of a run config and draw it (with agent=: what it "
             "perceives). " + RUN_OVERRIDES),
    "figures": ("crowdexp.commands.figures", "FiguresOptions", (),
                "Tables and every figure that the run directories under roots allow."),
    "render": ("crowdexp.commands.figures", "RenderOptions", ("run_dirs",),
               "trajectory.png and trajectory.gif of each run's evaluation episode."),
    "analyze reward-model": ("crowdexp.commands.analyze", "RewardModelOptions", (),
                             "The one-agent reward model of SPEC section 10 (no simulator): "
                             "figures, CSV curves, reward_model.json. Flags: --json, "
                             "--no-figures."),
    "analyze study": ("crowdexp.commands.analyze", "StudyFiguresOptions", (),
                      "Figures and findings of a study preset from its committed tables."),
    "analyze sweep": ("crowdexp.commands.analyze", "SweepReportOptions", (),
                      "Sweeps side by side (e.g. with and without pruning): their tables and "
                      "the SPEC 9.1 top-5 bars, drawn from the tables."),
    "validate": ("crowdexp.commands.validate", "ValidateOptions", ("check",),
                 "Pedestrian-science checks of baselines and trained runs."),
    "run": ("crowdexp.commands.run", "StudyOptions", (),
            "The study presets of conf/experiment through joblib. An axis key restricts the "
            "preset's grids (dynamics=polar_vel,cart_vel); " + RUN_OVERRIDES.lower()),
}  # fmt: skip


def command_help(command: str) -> str:
    """The ``--help`` text of a command of :data:`OPTIONS` (its options with their defaults)."""
    import importlib
    import textwrap

    from crowdexp.compose import options_help

    module, cls, positional, doc = OPTIONS[command]
    schema = getattr(importlib.import_module(module), cls)
    return options_help(schema, command, textwrap.fill(doc, 96), positional)


def _helps(command: str, rest: list[str]) -> list[str]:
    """The commands of :data:`OPTIONS` whose help ``crowdexp <command> ... --help`` asks for."""
    if not {"-h", "--help"} & set(rest):
        return []
    if command == "analyze":
        named = f"analyze {rest[0]}"
        return [named] if named in OPTIONS else [k for k in OPTIONS if k.startswith("analyze ")]
    return [command] if command in OPTIONS else []


def cmd_train(args: list[str]) -> int:
    from crowdexp.app import train_main

    return train_main(args)


def cmd_evaluate(args: list[str]) -> int:
    from crowdexp.commands.evaluate import evaluate_main

    print(dumps(evaluate_main(args), indent=2, default=str))
    return 0


def cmd_bench(args: list[str]) -> int:
    from crowdexp.commands.bench import bench_main

    return bench_main(args)


def cmd_show(args: list[str]) -> int:
    from crowdexp.commands.show import show_main

    return show_main(args)


def cmd_analyze(args: list[str]) -> int:
    if not args or args[0] not in ("reward-model", "study", "sweep"):
        raise ConfigError("analyze: unknown analysis; allowed values: reward-model, study, sweep")
    if args[0] == "sweep":
        from crowdexp.commands.analyze import report_main

        return report_main(args[1:])
    if args[0] == "study":
        from crowdexp.commands.analyze import study_main

        return study_main(args[1:])
    from crowdexp.commands.analyze import reward_model_main as main

    return main(args[1:])


def cmd_figures(args: list[str]) -> int:
    from crowdexp.commands.figures import figures_main

    return figures_main(args)


def cmd_render(args: list[str]) -> int:
    from crowdexp.commands.figures import render_main

    return render_main(args)


def cmd_validate(args: list[str]) -> int:
    from crowdexp.commands.validate import validate_main

    return validate_main(args)


def cmd_sweep(args: list[str]) -> int:
    from crowdexp.commands.sweep import sweep_main

    return sweep_main(args)


def cmd_run(args: list[str]) -> int:
    from crowdexp.commands.run import run_main

    return run_main(args)


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    parser = argparse.ArgumentParser(
        prog="crowdexp", description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("command", choices=COMMANDS)
    parser.add_argument("args", nargs=argparse.REMAINDER)
    if not argv or argv[0] in ("-h", "--help"):
        parser.print_help()
        return 0
    if argv[0] not in COMMANDS:
        print(f"error: unknown command {argv[0]!r}; allowed values: {', '.join(COMMANDS)}",
              file=sys.stderr)  # fmt: skip
        return 2
    command, rest = argv[0], argv[1:]
    # train (Hydra's --help) and sweep (crowdexp.commands.sweep.sweep_main prints its options
    # below its hand-laid HELP text) answer --help themselves: they are not in OPTIONS
    if helps := _helps(command, rest):
        print("\n\n".join(command_help(c) for c in helps))
        return 0
    handler = globals().get(f"cmd_{command}")
    configure()  # one thread unless the command's own `threads=` says otherwise
    try:
        if handler is None:
            raise ConfigError(f"command {command!r} is not available in this version")
        return handler(rest)
    except ConfigError as e:
        print(f"error: {_one_line(e)}", file=sys.stderr)
        return 2
    except TrainingDiverged as e:
        print(f"error: {_one_line(e)}", file=sys.stderr)
        return 1
    except KeyboardInterrupt:
        print("interrupted: finished work is kept; rerun with resume=true", file=sys.stderr)
        return 130
    except Exception as e:  # safety net: one line, never a traceback (unless asked for)
        if os.environ.get("CROWDEXP_TRACEBACK"):
            raise
        print(f"error: unexpected {type(e).__name__}: {_one_line(e)} (a bug; "
              "CROWDEXP_TRACEBACK=1 shows the traceback)", file=sys.stderr)  # fmt: skip
        return 1


def _one_line(e: BaseException) -> str:
    text = " ".join(s.strip() for s in str(e).splitlines() if s.strip())
    return text or type(e).__name__


if __name__ == "__main__":
    sys.exit(main())
