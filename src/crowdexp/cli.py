"""crowdexp: train and compare RL crowds. Hydra-style key=value overrides follow each command.

    crowdexp train [dynamics=polar_vel] [scenario=crossway50] [ppo.lr=3e-4] [-m seed=0,1,2]
    crowdexp evaluate RUN_DIR [episodes=8] [trajectory=true]   # or: evaluate policy=orca ...
    crowdexp evaluate circle6_demo          # a shipped policy (results/policies/), by name or path
    crowdexp export RUN_DIR name=NAME [out=results/policies]  # a run as a shipped policy
    crowdexp sweep [pairs=polar_vel:egocentric] [trials=150] [storage=postgresql://...]
    crowdexp run experiment=all_scenarios|exponent|collision|mean_vs_sampling [seeds=2]
    crowdexp figures [roots=outputs] [out=outputs/figures]
    crowdexp render RUN_DIR                 # or a shipped policy: render circle6_demo
    crowdexp bench [what=sim|ppo|baselines|all] [quick=true]
    crowdexp show scenario=crossway50 [perception=rays agent=0]    # or: show overview=true
    crowdexp analyze reward-model [c_v=0.5 ...] [--json]
    crowdexp analyze study [results=results/study_small]    # figures from committed tables
    crowdexp analyze sweep [sweeps=none:DIR,median:DIR] [results=results/sweep_demo]
    crowdexp analyze tuning [fixed=results/study_circle12] [tuned=results/study_circle12_tuned]
    crowdexp analyze validation [results=results/validation]  # figures from its tables
    crowdexp validate fd|rimea1|juelich|bottleneck|all policy=orca,social_force,cfsm,RUN_DIR

Config groups: scenario, perception, frame, dynamics, reward, model, ppo (see conf/).
`crowdexp <command> --help` lists the options of a command; a list option is key=[a,b] (quote
it in a shell) or key=a,b.

Bad input exits with status 2 and one line naming the key, the value and what is allowed; a
training run that diverges (non-finite loss or parameters) or a file that cannot be written
(disk full, read-only, ...) exits with status 1 and one line. A closed stdout (| head -1) exits
quietly with status 141 once the command is done.
"""

from __future__ import annotations

import importlib
import os
import sys
import textwrap
from dataclasses import dataclass

import yaml

from crowdexp.errors import ConfigError, TrainingDiverged, WriteFailed
from crowdexp.fileio import guard_stdout
from crowdexp.jsonio import dumps
from crowdexp.runtime import configure

RUN_OVERRIDES = "Every other key=value is a run override (crowdexp train's keys)."


@dataclass(frozen=True)
class Command:
    """One command: its name (``analyze sweep`` for a sub-command), the entry point
    ``module.function(args) -> int`` (or a dict, printed as JSON), the options dataclass that
    entry point parses (``--help`` lists its fields; None: the command answers ``--help`` itself,
    as ``train`` does through Hydra), the fields filled by leading bare arguments, and its doc."""

    name: str
    module: str
    function: str
    options: str | None = None
    positional: tuple[str, ...] = ()
    doc: str = ""

    def schema(self) -> type:
        return getattr(importlib.import_module(self.module), self.options)

    def help(self) -> str:
        """``crowdexp <name> --help``: the doc (a command without one: its module's ``HELP``
        text, laid out by hand), then every option with its default and rule."""
        from crowdexp.compose import options_help

        module = importlib.import_module(self.module)
        doc = textwrap.fill(self.doc, 96) if self.doc else module.HELP
        schema = self.schema()
        text = options_help(schema, self.name, doc, self.positional)
        extra = getattr(schema, "extra_help", None)  # options that are no field: policy.<param>=
        return f"{text}\n\n{extra()}" if extra else text

    def run(self, args: list[str]) -> int:
        result = getattr(importlib.import_module(self.module), self.function)(args)
        if isinstance(result, dict):
            print(dumps(result, indent=2, default=str))
            return 0
        return result


# every command, once: dispatch, --help and the command list come from these records
COMMANDS = (
    Command("train", "crowdexp.commands.train", "train_main",
            doc="Train shared-parameter PPO crowds (a Hydra application: --help, --cfg, -m)."),
    Command("evaluate", "crowdexp.commands.evaluate", "evaluate_main", "EvaluateOptions",
            ("run_dir",), "Re-evaluate a trained run or a baseline as JSON (policy=orca), "
            "optionally in another crowd (scenario=..., scenario.n_agents=..., max_steps=...). "
            + RUN_OVERRIDES),
    Command("export", "crowdexp.commands.export", "export_main", "ExportOptions", ("run_dir",),
            "A trained run as a shipped policy: OUT/NAME holds weights.pt (the actor's weights, "
            "read weights-only), config.yaml and meta.json (source run, evaluation)."),
    Command("bench", "crowdexp.commands.bench", "bench_main", "BenchOptions",
            doc="Throughput of the simulator, training and baselines as CSV files (what=sim, ppo, "
            "baselines)."),
    Command("show", "crowdexp.commands.show", "show_main", "ShowOptions",
            doc="Reset one environment of a run config and draw it (with agent=: what it "
            "perceives). " + RUN_OVERRIDES),
    Command("analyze reward-model", "crowdexp.commands.analyze", "reward_model_main",
            "RewardModelOptions", doc="The one-agent reward model of SPEC section 10 (no "
            "simulator): figures, CSV curves, reward_model.json. Flags: --json, --no-figures."),
    Command("analyze study", "crowdexp.commands.analyze", "study_main", "StudyFiguresOptions",
            doc="Figures and findings of a study preset from its committed tables."),
    Command("analyze sweep", "crowdexp.commands.analyze", "report_main", "SweepReportOptions",
            doc="The SPEC 9.1 top-5 bars and tables of sweeps side by side (with and without "
            "pruning, say) or of a sweep campaign (results= holding trials.csv), drawn from "
            "the tables."),
    Command("analyze tuning", "crowdexp.commands.analyze", "tuning_main", "TuningOptions",
            doc="A tuned study (a sweep's best retrained) cell by cell beside the fixed-"
            "hyperparameter study of the same cells, from their committed tables: comparison.csv, "
            "pairwise.csv, tuning.png and findings.md (which answers tuning changed)."),
    Command("analyze validation", "crowdexp.commands.analyze", "validation_main",
            "ValidationFiguresOptions", doc="The figures of crowdexp validate (fundamental "
            "diagram, bottleneck flow) from its CSV tables, without running a simulation."),
    Command("sweep", "crowdexp.commands.sweep", "sweep_main", "SweepOptions",
            doc=""),  # its --help text: crowdexp.commands.sweep.HELP
    Command("run", "crowdexp.commands.run", "run_main", "StudyOptions",
            doc="The study presets of conf/experiment through joblib. An axis key restricts the "
            "preset's grids (dynamics=polar_vel,cart_vel); " + RUN_OVERRIDES.lower()),
    Command("figures", "crowdexp.commands.figures", "figures_main", "FiguresOptions",
            doc="Tables and every figure that the run directories under roots allow."),
    Command("render", "crowdexp.commands.figures", "render_main", "RenderOptions", ("run_dirs",),
            "trajectory.png and trajectory.gif of each run's evaluation episode."),
    Command("validate", "crowdexp.commands.validate", "validate_main", "ValidateOptions",
            ("check",), "Pedestrian-science checks of baselines and trained runs."),
)  # fmt: skip
BY_NAME = {c.name: c for c in COMMANDS}
NAMES = tuple(dict.fromkeys(c.name.split()[0] for c in COMMANDS))  # first words, in order
OPTIONS = {c.name: c for c in COMMANDS if c.options}  # the commands whose --help we print


def command_help(command: str) -> str:
    """The ``--help`` text of a command with options (its options with their defaults)."""
    return BY_NAME[command].help()


def _resolve(argv: list[str]) -> tuple[Command, list[str]]:
    """The command of a command line (``analyze sweep ...`` a sub-command) and its arguments."""
    first, rest = argv[0], argv[1:]
    subs = [c for c in COMMANDS if c.name.startswith(f"{first} ")]
    if not subs:
        return BY_NAME[first], rest
    named = f"{first} {rest[0]}" if rest else ""
    if named in BY_NAME:
        return BY_NAME[named], rest[1:]
    allowed = ", ".join(c.name.split(" ", 1)[1] for c in subs)
    raise ConfigError(f"{first}: unknown {first} command; allowed values: {allowed}")


def _helps(command: str, rest: list[str]) -> list[str]:
    """The commands whose help ``crowdexp <command> ... --help`` asks for (train: Hydra's)."""
    if not {"-h", "--help"} & set(rest):
        return []
    subs = [c.name for c in COMMANDS if c.name.startswith(f"{command} ")]
    if subs:
        named = f"{command} {rest[0]}"
        return [named] if named in OPTIONS else subs
    return [command] if command in OPTIONS else []


def top_help() -> str:
    """``crowdexp --help``: the examples above, then every command of :data:`COMMANDS`."""
    width = max(len(c.name) for c in COMMANDS)
    lines = [f"usage: crowdexp {{{','.join(NAMES)}}} [args ...]", "", __doc__.strip(), "",
             "commands (crowdexp <command> --help lists its options):"]  # fmt: skip
    for c in COMMANDS:
        doc = c.doc or importlib.import_module(c.module).HELP
        first = doc.split(": ")[0].split(". ")[0].split(" (")[0].rstrip(".")
        lines.append(f"  {c.name:<{width}}  {textwrap.shorten(first, 96 - width)}")
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    if not argv or argv[0] in ("-h", "--help"):
        print(top_help())
        return 0
    if argv[0] not in NAMES:
        print(f"error: unknown command {argv[0]!r}; allowed values: {', '.join(NAMES)}",
              file=sys.stderr)  # fmt: skip
        return 2
    if helps := _helps(argv[0], argv[1:]):
        print("\n\n".join(command_help(c) for c in helps))
        return 0
    configure()  # one thread unless the command's own `threads=` says otherwise
    with guard_stdout() as out:  # a closed stdout (| head -1): the work goes on, exit 141
        code = _main(argv)
    return 141 if out.closed_reader and code == 0 else code


def _main(argv: list[str]) -> int:
    try:
        command, rest = _resolve(argv)
        return command.run(rest)
    except ConfigError as e:
        print(f"error: {_one_line(e)}", file=sys.stderr)
        return 2
    except (TrainingDiverged, WriteFailed) as e:
        print(f"error: {_one_line(e)}", file=sys.stderr)
        return 1
    except yaml.YAMLError as e:  # a preset, --config-dir, experiment or sweep file of the user's
        print(f"error: a YAML file cannot be read: {_one_line(e)}; allowed: valid YAML",
              file=sys.stderr)  # fmt: skip
        return 2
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
