"""``crowdexp analyze reward-model | study | sweep | tuning | validation``: the analyses, from
their own inputs."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import pandas as pd

from crowdexp.analysis.figures import study_figures, sweep_top5_bars, tuning_files
from crowdexp.analysis.pedestrian.validation import figures_from_tables
from crowdexp.analysis.reward_model import (
    HEADLINE_KEYS,
    RewardModelParams,
    figure_data,
    headline,
    make_figures,
    write_data,
    write_json,
)
from crowdexp.analysis.runs.table import STUDY_FINAL, from_study, from_sweep
from crowdexp.errors import ConfigError, check_choice
from crowdexp.experiments.sweep import campaign_report
from crowdexp.experiments.sweep.report import collect, summary_markdown
from crowdexp.fileio import write_text
from crowdexp.params import check_name, param


@dataclass
class RewardModelOptions(RewardModelParams):
    """Options of ``crowdexp analyze reward-model``: the model's parameters and what to print."""

    json: bool = param(False, "print reward_model.json (also: --json)")
    figures: bool = param(True, "write the PNG figures (--no-figures: false)")


FLAGS = {"--json": "json=true", "--no-figures": "figures=false"}


def reward_model_main(args: list[str]) -> int:
    """`crowdexp analyze reward-model [key=value ...] [--json] [--no-figures]`.

    Always writes reward_model.json and the CSV curves; the PNG figures unless --no-figures.
    """
    from crowdexp.command_options import parse_command
    from crowdexp.paths import check_writable_dir

    args = [FLAGS.get(a, a) for a in args]
    p = parse_command(RewardModelOptions, args, "analyze reward-model")
    check_writable_dir("out_dir", p.out_dir)
    head = headline(p)
    data = figure_data(p)
    csvs = write_data(p, data)
    figs = make_figures(p, data) if p.figures else []
    path, text = write_json(p, head, csvs)
    if p.json:
        print(text)
    else:
        nums = ", ".join(f"{k}={head[k]:.4g}" for k in HEADLINE_KEYS)
        print(
            f"reward model: {nums}; wrote {path}, {len(csvs)} CSV files and {len(figs)} figures "
            f"to {p.out_dir}"
        )
    return 0


@dataclass
class StudyFiguresOptions:
    """Options of ``crowdexp analyze study``."""

    results: str = param("results/study_small", "the preset's tables (final.csv, curves.parquet)")
    out: str = param("", "figures and findings.md go here; empty: <results>/figures")
    compare: str = param("", "another study's results folder: its answer beside this one, per cell")


def study_main(args: list[str]) -> int:
    """``crowdexp analyze study [results=...] [out=<results>/figures] [compare=...]``."""
    from crowdexp.command_options import parse_command

    opts = parse_command(StudyFiguresOptions, args, "analyze study")
    results = Path(opts.results)
    out = Path(opts.out) if opts.out else results / "figures"
    other = None
    if opts.compare:
        compare = Path(opts.compare)
        if not (compare / STUDY_FINAL).exists():
            raise ConfigError(f"compare={compare}: no final.csv there (a study's results folder)")
        other = (compare.name, *from_study(compare))
    runs, curves = from_study(results)
    for path in study_figures(results.name, runs, curves, out, other):
        print(f"wrote {path}")
    return 0


@dataclass
class TuningOptions:
    """Options of ``crowdexp analyze tuning``."""

    fixed: str = param("results/study_circle12", "the fixed-hyperparameter study's tables")
    tuned: str = param(
        "results/study_circle12_tuned",
        "the tuned study's tables (final.csv, curves.parquet); none yet: no tuned runs",
    )
    hparams: str = param(
        "results/sweep_circle12_r4",
        "the sweep whose best/*.yaml the tuned study trained (reference: true: fixed runs reused)",
    )
    frame: str = param("egocentric", "the frame of the pairs-grid cells compared")
    out: str = param(
        "", "tuning.png, comparison.csv, pairwise.csv and findings.md; empty: <tuned>/figures"
    )

    def validate(self) -> None:
        from crowdexp.config import group_names

        check_choice("frame", self.frame, group_names("frame"))
        if not (Path(self.fixed) / STUDY_FINAL).is_file():
            raise ConfigError(f"fixed={self.fixed}: no final.csv there; allowed: a study's "
                              "results folder (final.csv, curves.parquet)")  # fmt: skip
        if Path(self.tuned).exists() and not Path(self.tuned).is_dir():
            raise ConfigError(f"tuned={self.tuned} is a file; allowed: a study's results folder "
                              "(final.csv, curves.parquet), or one not written yet")  # fmt: skip
        if not (Path(self.hparams) / "best").is_dir():
            raise ConfigError(f"hparams={self.hparams}: no best/ there; allowed: a sweep "
                              "directory with best/*.yaml (analyze sweep writes it)")  # fmt: skip


def tuning_main(args: list[str]) -> int:
    """``crowdexp analyze tuning [fixed=...] [tuned=...] [hparams=...] [out=<tuned>/figures]``:
    the tuned study cell by cell beside the fixed one, from their committed tables."""
    from crowdexp.analysis.study.tuning import compare
    from crowdexp.command_options import parse_command
    from crowdexp.experiments.sweep.export import read_best, reference_pairs
    from crowdexp.paths import check_writable_dir

    opts = parse_command(TuningOptions, args, "analyze tuning")
    fixed, tuned, sweep = Path(opts.fixed), Path(opts.tuned), Path(opts.hparams)
    out = Path(opts.out) if opts.out else tuned / "figures"
    check_writable_dir("out", out)
    if (tuned / STUDY_FINAL).is_file():
        tuned_tables = from_study(tuned)
    else:
        print(f"note: no final.csv in {tuned}: no tuned runs yet")
        tuned_tables = (pd.DataFrame(), pd.DataFrame())
    records = read_best(sweep)
    c = compare((fixed.name, *from_study(fixed)), (tuned.name, *tuned_tables),
                best=set(records), reference=reference_pairs(records), frame=opts.frame,
                sweep=str(opts.hparams))  # fmt: skip
    for path in tuning_files(c, out):
        print(f"wrote {path}")
    return 0


@dataclass
class SweepReportOptions:
    """Options of ``crowdexp analyze sweep``."""

    sweeps: list[str] = param(factory=list, doc="[label:sweep_dir,...]; empty: tables only")
    results: str = param("results/sweep_demo", "tables are written (sweeps=) and read here")
    out: str = param("", "figures and summary.md; empty: <results>/figures")
    trials: int = param(
        20,
        "a campaign's trial cap per pair (results= holding trials.csv): the CPU hours left",
        ge=1,
        le=1_000_000,
    )

    def labelled(self) -> list[tuple[str, Path]]:
        out = []
        for item in self.sweeps:
            label, sep, where = str(item).partition(":")
            if not sep or not where:
                raise ConfigError(
                    f"sweeps item {item!r} is not label:dir; allowed: e.g. "
                    "none:outputs/sweeps/demo-none"
                )
            check_name("sweeps label", label)
            path = Path(where)
            for name in ("trials.csv", "top5.csv"):
                if not (path / name).is_file():
                    raise ConfigError(
                        f"sweeps item {item!r}: no {name} in {path}; allowed: a sweep directory "
                        "(crowdexp sweep ... export_only=true writes it)"
                    )
            out.append((label, path))
        if len({label for label, _ in out}) < len(out):
            raise ConfigError(f"sweeps={self.sweeps}: a label repeats; allowed: distinct labels")
        return out


def report_main(args: list[str]) -> int:
    """``crowdexp analyze sweep [sweeps=label:dir,...] [results=...] [out=...]``."""
    from crowdexp.command_options import parse_command

    opts = parse_command(SweepReportOptions, args, "analyze sweep")
    results = Path(opts.results)
    out = Path(opts.out) if opts.out else results / "figures"
    if not opts.sweeps and campaign_report.is_campaign(results):
        for path in campaign_report.report(results, out, opts.trials):
            print(f"wrote {path}")
        return 0
    written = collect(opts.labelled(), results) if opts.sweeps else []
    if not (results / "summary.csv").is_file():
        raise ConfigError(f"results={results}: no summary.csv there; allowed: a directory that "
                          "crowdexp analyze sweep sweeps=... wrote")  # fmt: skip
    written += sweep_top5_bars(from_sweep(results)[0], out)
    out.mkdir(parents=True, exist_ok=True)
    write_text(out / "summary.md", summary_markdown(results))
    for path in [*written, out / "summary.md"]:
        print(f"wrote {path}")
    return 0


@dataclass
class ValidationFiguresOptions:
    """Options of ``crowdexp analyze validation``."""

    results: str = param("results/validation", "the tables of crowdexp validate (fd.csv, ...)")
    out: str = param("", "the figures go here; empty: results")


def validation_main(args: list[str]) -> int:
    """``crowdexp analyze validation [results=results/validation] [out=<results>]``: fd.png and
    bottleneck.png from the fd.csv and bottleneck.csv that ``crowdexp validate`` wrote, without
    running a simulation (``validate`` draws them the same way: the same bytes)."""
    from crowdexp.command_options import parse_command
    from crowdexp.paths import check_writable_dir

    opts = parse_command(ValidationFiguresOptions, args, "analyze validation")
    results = Path(opts.results)
    out = Path(opts.out) if opts.out else results
    check_writable_dir("out", out)
    for path in figures_from_tables(results, out):
        print(f"wrote {path}")
    return 0
