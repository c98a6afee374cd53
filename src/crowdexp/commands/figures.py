"""``crowdexp figures`` (tables and every figure the runs allow) and ``crowdexp render`` (a
run's trajectory pictures)."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

from crowdexp.analysis.figures import make_figures
from crowdexp.analysis.runs.final_values import PRIMARY, VALUES
from crowdexp.analysis.runs.render import render_run
from crowdexp.analysis.runs.table import as_paths, collect, from_run_dirs, write_tables
from crowdexp.errors import ConfigError, check_choice
from crowdexp.params import param


@dataclass
class FiguresOptions:
    """Options of ``crowdexp figures``."""

    roots: list[str] | None = param(None, "run directories are searched under these; null: outputs")
    out: str = param("outputs/figures", "figures go here")
    tables: str = param("outputs/tables", "runs.parquet and final.csv go here")
    value: str = param(
        PRIMARY, "the final value plotted: mean_action | sampled (evaluation) | tail"
    )

    def validate(self) -> None:
        from crowdexp.paths import check_writable_dir

        check_choice("value", self.value, VALUES)
        for root in self.roots or ():  # the default outputs/ may not exist yet
            if not Path(root).is_dir():
                raise ConfigError(
                    f"roots: {root!r} is not a directory; allowed: existing directories"
                )
        check_writable_dir("out", self.out)
        check_writable_dir("tables", self.tables)


def figures_main(args: list[str]) -> int:
    """``crowdexp figures [roots=[outputs,more]] [out=outputs/figures] [tables=outputs/tables]
    [value=mean_action]``: write the tables and every figure of ``value`` (mean_action, sampled,
    tail); one line per figure (its files, or why it is skipped). ``make run-figures`` runs it.
    Its input, run directories under ``outputs/``, is not committed, so neither is its output:
    ``make figures`` redraws the committed results from committed tables instead."""
    from crowdexp.command_options import parse_command

    opts = parse_command(FiguresOptions, args, "figures")
    roots = opts.roots or ["outputs"]
    out = Path(opts.out)
    df = collect(roots)
    tables = write_tables(df, Path(opts.tables))
    print(f"tables: {', '.join(map(str, tables))} ({len(df)} rows)")
    runs, curves = from_run_dirs(roots, df)
    where = ", ".join(str(r) for r in as_paths(roots))
    for name, result in make_figures(runs, curves, out, opts.value, where).items():
        text = f"skipped: {result}" if isinstance(result, str) else ", ".join(map(str, result))
        print(f"{name}: {text}")
    return 0


@dataclass
class RenderOptions:
    """Options of ``crowdexp render``."""

    run_dirs: list[str] = param(
        factory=list, doc="run directories, or shipped policies by name or path (positional)"
    )
    episodes: int = param(
        1, "evaluation episodes when trajectory.npz is recorded again", ge=1, le=10_000
    )
    rebuild: bool = param(False, "record trajectory.npz again from checkpoint.pt")
    fps: int = param(12, "frames per second of the GIF", ge=1, le=100)
    stride: int = param(2, "every stride-th decision is a GIF frame", ge=1, le=10_000)
    out: str = param(
        "outputs/policies", "a shipped policy's pictures go to OUT/NAME (a run's: into it)"
    )

    def validate(self) -> None:
        from crowdexp.paths import check_writable_dir
        from crowdexp.runs.policies import resolve, shipped_help

        if not self.run_dirs:
            raise ConfigError("render takes at least one run directory")
        for run_dir in self.run_dirs:
            if not resolve(run_dir).is_dir():
                raise ConfigError(
                    f"{run_dir} is not a run directory (no such directory) nor a shipped "
                    f"policy ({shipped_help()})"
                )
        check_writable_dir("out", self.out)


def render_main(args: list[str]) -> int:
    """``crowdexp render RUN_DIR [RUN_DIR ...] [episodes=1] [rebuild=false] [fps=12]
    [stride=2] [out=outputs/policies]``: trajectory.png and trajectory.gif of each run's
    evaluation episode (of a shipped policy: recorded and drawn into OUT/NAME)."""
    from crowdexp.command_options import parse_command
    from crowdexp.runs.lock import RunLock
    from crowdexp.runs.policies import is_shipped, resolve

    opts = parse_command(RenderOptions, args, "render", ("run_dirs",))
    for spec in opts.run_dirs:
        run_dir = resolve(spec)
        # a shipped policy is read-only: its episode and pictures go to OUT/NAME
        out = Path(opts.out) / run_dir.name if is_shipped(run_dir) else None
        if out is not None:
            out.mkdir(parents=True, exist_ok=True)
        with RunLock(out or run_dir, "rendering"):
            paths = render_run(run_dir, opts.episodes, opts.rebuild, opts.fps, opts.stride, out)
        print(", ".join(map(str, paths)))
    return 0
