"""The run table and the curves table: one schema, whatever the source.

**The run table** has one row per run, in the columns of :data:`RUN_COLUMNS`, always all of
them: a column its source cannot provide is there, NaN (or None).

- identity (:data:`IDENTITY`): ``run`` (its name: a run directory's path, a study's run name,
  ``<sweep>/<pair>/trial_<n>`` for a sweep's trial), ``source`` (``train`` | ``sweep``),
  ``run_dir`` (the directory read, crawled runs only), ``sweep`` (the sweep folder, or the label
  of a sweep's tables), ``grid`` (a study's grid), ``trial`` (a sweep trial's number),
  ``state`` (a sweep trial's Optuna state: ``COMPLETE``, ``PRUNED``, ``FAIL``, ``RUNNING``),
  ``pruned`` (a trial its pruner stopped early);
- choices (:data:`DESIGN`): the design choices :data:`CHOICES` (``scenario``, ``perception``,
  ``frame``, ``dynamics``), ``seed``, ``n_agents``, and every key of the reward, PPO and model
  configs as ``reward.<key>``, ``ppo.<key>``, ``model.<key>`` (lists as text, ``[64, 64]``);
- budget and time (:data:`BUDGET`): ``iterations`` (logged), ``finished`` (evaluated after
  training in full), ``train_time_s``, ``train_cpu_s``;
- final values (:data:`FINAL`, :mod:`crowdexp.analysis.runs.final_values`): ``mean_action.<m>``
  and ``sampled.<m>``, the final evaluation on unseen seeds in both action modes, and
  ``tail.<m>``, the tail of the training curve, for every metric ``m`` of
  :data:`crowdexp.runs.train.METRICS` (a user's own reward term's ``<value>.total_<name>``
  follows them); ``tail_se.<m>`` (:data:`SPREAD`): the standard error of the tail, where a
  sweep recorded it.

**The curves table** has one row per (run, iteration): :data:`CURVE_COLUMNS`, ``run`` then
``iteration``, ``reward``, ``energy``, ``efficiency``, ``success_rate``, ``contacts_per_agent``.

Three readers give both tables, ``(runs, curves)``:

- :func:`from_run_dirs`: every run directory under some roots (``crowdexp figures``). A run
  directory is any folder holding ``metrics.csv`` and ``config.yaml``
  (:mod:`crowdexp.runs.train`); a sweep trial is one named ``trial_<n>``, in its sweep folder
  or in a ``<dynamics>-<frame>`` folder of it (:mod:`crowdexp.experiments.sweep`). A sweep
  folder's exported tables (``trials.csv``, else ``top5.csv``) stand for its trials of the
  pairs they list. :func:`collect` is the crawl's per-iteration table (every ``metrics.csv``
  column), :func:`final_table` its run table;
- :func:`from_study`: a study preset's committed ``final.csv`` and ``curves.parquet``
  (:mod:`crowdexp.analysis.study.tables`);
- :func:`from_sweep`: a sweep's committed ``trials.csv`` (a campaign,
  :mod:`crowdexp.experiments.sweep.campaign`, with ``intermediate.parquet`` for its curves: the
  running objective that its pruner saw, as ``reward``), the ``<label>_trials.csv`` of sweeps
  side by side (``crowdexp analyze sweep sweeps=...``), or an exported sweep folder. A trial's
  choices are its pair's ``dynamics`` and ``frame``, its searched hyperparameters its
  ``ppo.*``/``model.*`` columns (through the search space, :mod:`crowdexp.experiments.sweep.space`),
  its objective its ``tail.reward`` (with ``tail.energy``, ``tail.success_rate`` and their
  ``tail_se.*`` over the objective's window), its final evaluation ``mean_action.*``/``sampled.*``.

Study membership is a matter of grouping: :func:`main_study` finds the main study's runs,
:func:`study_runs` those of the exponent study (``reward.c_e`` varied at fixed other choices)
or of the collision study (``reward.c_c``); :func:`top_trials` a sweep's best trials.
"""

from __future__ import annotations

import math
import re
from collections.abc import Iterable
from dataclasses import asdict, fields
from pathlib import Path

import pandas as pd

from crowdexp.analysis.runs.final_values import VALUES, final_values
from crowdexp.errors import ConfigError
from crowdexp.experiments.sweep.campaign import INTERMEDIATE, TRIALS
from crowdexp.experiments.sweep.export import TOP
from crowdexp.experiments.sweep.space import load_space
from crowdexp.fileio import write_csv, write_parquet
from crowdexp.registry import options
from crowdexp.rl.networks import ModelConfig
from crowdexp.rl.ppo import PPOConfig
from crowdexp.runs.rundir import read_config_dict, read_metrics, read_summary
from crowdexp.runs.train import METRICS
from crowdexp.sim.reward import RewardConfig

# ------------------------------------------------------------------------------------- schema
CHOICES = ("scenario", "perception", "frame", "dynamics")  # the design choices of SPEC 9.2
IDENTITY = ("run", "source", "run_dir", "sweep", "grid", "trial", "state", "pruned")
SECTIONS = {"reward": RewardConfig, "ppo": PPOConfig, "model": ModelConfig}
REWARD_COLUMNS = tuple(f"reward.{f.name}" for f in fields(RewardConfig))
DESIGN = (*CHOICES, "seed", "n_agents",
          *(f"{s}.{f.name}" for s, config in SECTIONS.items() for f in fields(config)))  # fmt: skip
BUDGET = ("iterations", "finished", "train_time_s", "train_cpu_s")
FINAL = tuple(f"{value}.{m}" for value in VALUES for m in METRICS)
SPREAD = tuple(f"tail_se.{m}" for m in ("reward", "energy", "success_rate"))
RUN_COLUMNS = (*IDENTITY, *DESIGN, *BUDGET, *FINAL, *SPREAD)
CURVE_COLUMNS = ("run", "iteration", "reward", "energy", "efficiency", "success_rate",
                 "contacts_per_agent")  # fmt: skip
STUDY_FINAL, STUDY_CURVES = "final.csv", "curves.parquet"  # a study preset's committed tables
_TRIAL = re.compile(r"trial_(\d+)")


def _kinds() -> dict[str, str]:
    """The kind of every run-table column: ``text``, ``integer``, ``number`` or ``flag``."""
    kinds = dict.fromkeys((*IDENTITY, *CHOICES), "text")
    kinds.update(trial="integer", pruned="flag", seed="integer", n_agents="integer")
    for section, config in SECTIONS.items():
        for f in fields(config):
            kind = str(f.type)
            kinds[f"{section}.{f.name}"] = (
                "text" if "list" in kind or "str" in kind else "flag" if kind == "bool"
                else "integer" if kind.startswith("int") else "number"
            )  # fmt: skip
    kinds.update(iterations="integer", finished="flag", train_time_s="number",
                 train_cpu_s="number")  # fmt: skip
    return {**kinds, **dict.fromkeys((*FINAL, *SPREAD), "number")}


KINDS = _kinds()
DTYPES = {"text": "str", "integer": "Int64", "number": "float64", "flag": "boolean"}


def conform(runs: pd.DataFrame) -> pd.DataFrame:
    """``runs`` in the run table's columns (:data:`RUN_COLUMNS`, then the final values of a
    user's own reward terms), each of its kind; a column ``runs`` lacks is NaN. Other columns
    are dropped."""
    extra = [c for c in runs.columns if c not in KINDS and c.split(".")[0] in VALUES]
    out = runs.reindex(columns=[*RUN_COLUMNS, *extra])
    for column, kind in KINDS.items():
        if out[column].dtype != DTYPES[kind]:
            values = out[column]
            if kind == "text":
                values = values.map(lambda v: str(v) if isinstance(v, list | bool) else v)
            out[column] = values.astype(DTYPES[kind])
    return out.astype(dict.fromkeys(extra, "float64"))


def conform_curves(curves: pd.DataFrame) -> pd.DataFrame:
    """``curves`` in the curves table's columns (:data:`CURVE_COLUMNS`): ``run`` text,
    ``iteration`` an integer, the metrics floats (a study's float32 kept)."""
    out = curves.reindex(columns=list(CURVE_COLUMNS))
    floats = {c: "float64" for c in CURVE_COLUMNS[2:] if not pd.api.types.is_float_dtype(out[c])}
    return out.astype({"run": "str", "iteration": "int64", **floats})


def pair_dirs() -> set[str]:
    """Names of the pair folders of a sweep: ``<sweep>/<dynamics>-<frame>/trial_<n>``."""
    return {f"{d}-{f}" for d in options("dynamics") for f in options("frame")}


# ----------------------------------------------------------------------------------- finding
def as_paths(roots: str | Path | Iterable[str | Path]) -> list[Path]:
    if isinstance(roots, str | Path):
        roots = [roots]
    return [Path(r) for r in roots]


def find_runs(roots: str | Path | Iterable[str | Path] = ("outputs",)) -> list[Path]:
    """Run directories (``metrics.csv`` + ``config.yaml``) anywhere under ``roots``, sorted.
    Roots that do not exist are skipped."""
    found = set()
    for root in as_paths(roots):
        if root.is_dir():
            found.update(p.parent for p in root.rglob("metrics.csv"))
    return sorted(d for d in found if (d / "config.yaml").is_file())


def sweep_folder(trial_dir: Path) -> Path:
    """The sweep folder of a ``trial_<n>`` run directory (above its pair folder, if any)."""
    parent = trial_dir.parent
    return parent.parent if parent.name in pair_dirs() else parent


def find_sweeps(roots: str | Path | Iterable[str | Path] = ("outputs",)) -> list[Path]:
    """Sweep folders under ``roots``: those of ``trial_<n>`` run directories, or folders
    holding ``top5.csv``."""
    found = {sweep_folder(d) for d in find_runs(roots) if _TRIAL.fullmatch(d.name)}
    for root in as_paths(roots):
        if root.is_dir():
            found.update(p.parent for p in root.rglob("top5.csv"))
    return sorted(found)


# -------------------------------------------------------------------------- run directories
def _flat(prefix: str, section: dict | None) -> dict:
    """``{prefix.key: value}`` for the scalar keys of one config section; lists become text."""
    out = {}
    for k, v in (section or {}).items():
        if isinstance(v, list):
            v = str(v)
        if not isinstance(v, dict):
            out[f"{prefix}.{k}"] = v
    return out


def run_choices(run_dir: str | Path) -> dict:
    """Identity and configuration columns of one run directory (from its ``config.yaml``)."""
    run_dir = Path(run_dir)
    cfg = read_config_dict(run_dir / "config.yaml")  # checked: one line naming any damage
    scenario = cfg.get("scenario") or {}
    trial = _TRIAL.fullmatch(run_dir.name)
    out = {
        "run_dir": str(run_dir),
        "source": "sweep" if trial else "train",
        "sweep": str(sweep_folder(run_dir)) if trial else None,
        "trial": int(trial.group(1)) if trial else None,
        "pruned": (run_dir / "pruned.json").is_file(),  # a sweep trial its pruner stopped
        "scenario": scenario.get("name") or scenario.get("kind"),  # the preset's label
        "perception": _kind(cfg.get("perception")),
        "frame": _kind(cfg.get("frame")),
        "dynamics": _kind(cfg.get("dynamics")),
        "seed": cfg.get("seed"),
        "n_agents": scenario.get("n_agents"),
    }
    reward = {**asdict(RewardConfig()), **(cfg.get("reward") or {})}  # defaults for old configs
    out.update(_flat("reward", reward))
    out.update(_flat("ppo", cfg.get("ppo")))
    out.update(_flat("model", cfg.get("model")))
    return out


def _kind(section: dict | None) -> str | None:
    """The option a config section names: ``kind`` (run directories before the registry of
    choices named frame and dynamics by ``name``)."""
    section = section or {}
    return section.get("kind") or section.get("name")


def load_run(run_dir: str | Path) -> pd.DataFrame:
    """One run as rows = iterations: its configuration columns, then every metrics.csv column.
    A run without logged iterations gives an empty frame."""
    run_dir = Path(run_dir)
    metrics = read_metrics(run_dir / "metrics.csv")  # checked; empty file: no iterations
    choices = run_choices(run_dir)
    config = pd.DataFrame({k: [v] * len(metrics) for k, v in choices.items()})
    return pd.concat([config, metrics.reset_index(drop=True)], axis=1)


def collect(roots: str | Path | Iterable[str | Path] = ("outputs",)) -> pd.DataFrame:
    """Every run directory under ``roots`` in one table, one row per (run, iteration): the
    identity and configuration columns of :func:`run_choices`, then every ``metrics.csv``
    column (``iteration``, ``reward``, ..., ``losses/*``, ``charts/*``); an empty frame with
    the identity columns when there is none."""
    frames = [f for f in (load_run(d) for d in find_runs(roots)) if len(f)]
    if not frames:
        identity = ("run_dir", "source", "sweep", "trial", "pruned", *CHOICES, "seed", "n_agents")
        return pd.DataFrame(columns=[*identity, *REWARD_COLUMNS, "iteration", *METRICS])
    df = pd.concat(frames, ignore_index=True)
    df["trial"] = df["trial"].astype("Int64")
    return df


def _summary(run_dir: str, logged: int, planned: int | None) -> dict | None:
    """A run's checked ``summary.json`` (its final evaluation), None when it has none or when
    the run files disagree: a summary is the run's only when it evaluated as many iterations as
    ``metrics.csv`` logs (``logged``) and its config plans (``planned``, ``ppo.iterations``). An
    extension of a finished run (``resume=true`` with a larger ``ppo.iterations``) that was
    interrupted leaves the shorter run's summary behind: that run is not finished."""
    path = Path(run_dir) / "summary.json"
    if not path.is_file():
        return None
    summary = read_summary(path)  # checked: one line naming damage
    done = summary.get("iterations")
    if done != logged or (planned is not None and done != planned):
        return None
    return summary


def final_table(df: pd.DataFrame) -> pd.DataFrame:
    """The run table of :func:`collect`'s table ``df``: one row per run directory, ``run`` its
    path, ``finished`` when it has a summary that agrees with the other run files
    (:func:`_summary`; ``train_time_s``, ``train_cpu_s`` and the evaluation are NaN without
    one), ``tail.*`` from its ``metrics.csv``."""
    sections = tuple(SECTIONS)
    config = [c for c in df.columns if c in IDENTITY or c in DESIGN or c.split(".")[0] in sections]
    rows = []
    for run_dir, run in df.groupby("run_dir", sort=True):
        row = run.iloc[0][config].to_dict()
        row["run"] = run_dir
        planned = row.get("ppo.iterations")
        planned = None if planned is None or pd.isna(planned) else int(planned)
        summary = _summary(str(run_dir), len(run), planned)
        row["iterations"] = len(run)
        row["finished"] = summary is not None
        for key in ("train_time_s", "train_cpu_s"):
            value = (summary or {}).get(key)
            row[key] = math.nan if value is None else float(value)
        row.update(final_values(run, summary))
        rows.append(row)
    return conform(pd.DataFrame(rows))


def from_run_dirs(roots: str | Path | Iterable[str | Path] = ("outputs",),
                  df: pd.DataFrame | None = None) -> tuple[pd.DataFrame, pd.DataFrame]:  # fmt: skip
    """The run and curves tables of every run directory under ``roots`` (``df``: their
    :func:`collect` table, when already read), with the exported trials of every sweep folder
    there in place of its trial directories of the same pairs."""
    df = collect(roots) if df is None else df
    runs = final_table(df)
    curves = conform_curves(df.rename(columns={"run_dir": "run"}))
    for folder in find_sweeps(roots):
        if not any((folder / name).is_file() for name in (TRIALS, "top5.csv")):
            continue
        exported, _ = from_sweep(folder)
        pairs = set(exported["dynamics"] + "-" + exported["frame"])
        mine = (runs["sweep"] == str(folder)) & (runs["dynamics"] + "-" + runs["frame"]).isin(pairs)
        runs = pd.concat([runs[~mine.fillna(False)], exported], ignore_index=True)
    return runs, curves


def write_tables(df: pd.DataFrame, out: str | Path = "outputs/tables") -> list[Path]:
    """Write ``runs.parquet`` (:func:`collect`'s table; ``runs.csv`` when Parquet is not
    available) and ``final.csv`` (its run table)."""
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    runs = out / "runs.parquet"
    try:
        write_parquet(runs, df, index=False)
    except (ImportError, ValueError, TypeError):  # no pyarrow/fastparquet, or mixed types
        runs.unlink(missing_ok=True)
        runs = out / "runs.csv"
        write_csv(runs, df, index=False)
    final = out / "final.csv"
    write_csv(final, final_table(df), index=False)
    return [runs, final]


# ------------------------------------------------------------------------------------ a study
def from_study(results: str | Path) -> tuple[pd.DataFrame, pd.DataFrame]:
    """The run and curves tables of a study preset's committed ``final.csv`` and
    ``curves.parquet`` under ``results`` (one row per recorded run; ``run`` its name)."""
    results = Path(results)
    path = results / STUDY_FINAL
    final = pd.read_csv(path) if path.exists() else pd.DataFrame()
    if final.empty:
        raise ConfigError(f"results={results}: no {STUDY_FINAL} with finished runs there")
    curves = results / STUDY_CURVES
    curves = pd.read_parquet(curves) if curves.exists() else pd.DataFrame(columns=CURVE_COLUMNS)
    return conform(final.assign(source="train", finished=True)), conform_curves(curves)


# ------------------------------------------------------------------------------------ a sweep
def sweep_tables(results: Path) -> dict[str, Path]:
    """The trial tables under ``results``, by the sweep each holds: the ``<label>_trials.csv``
    of sweeps side by side (labels in ``summary.csv``'s order), else a campaign's or an
    exported sweep's ``trials.csv``, else its ``top5.csv``; none: ``{}``."""
    if (results / "summary.csv").is_file():
        labels = list(dict.fromkeys(pd.read_csv(results / "summary.csv")["sweep"]))
    else:
        labels = sorted(p.name.removesuffix("_trials.csv") for p in results.glob("*_trials.csv"))
    if labels:
        return {label: results / f"{label}_trials.csv" for label in labels}
    for name in (TRIALS, "top5.csv"):
        if (results / name).is_file():
            return {str(results): results / name}
    return {}


def from_sweep(results: str | Path) -> tuple[pd.DataFrame, pd.DataFrame]:
    """The run and curves tables of the sweep trials under ``results`` (:func:`sweep_tables`),
    one row per trial."""
    results = Path(results)
    tables = sweep_tables(results)
    if not tables:
        raise ConfigError(f"results={results}: no trials.csv, <label>_trials.csv or top5.csv "
                          "there (the tables of a sweep)")  # fmt: skip
    runs = conform(pd.concat([_trial_rows(pd.read_csv(p), s) for s, p in tables.items()],
                             ignore_index=True))  # fmt: skip
    steps = results / INTERMEDIATE  # a campaign's: the pruner's running objective
    if not steps.is_file() or len(tables) != 1:
        return runs, conform_curves(pd.DataFrame(columns=CURVE_COLUMNS))
    steps = pd.read_parquet(steps)
    run = str(results) + "/" + steps["pair"].astype(str) + "/trial_" + steps["trial"].astype(str)
    curves = pd.DataFrame({"run": run, "iteration": steps["step"], "reward": steps["value"]})
    return runs, conform_curves(curves)


def _trial_rows(trials: pd.DataFrame, sweep: str) -> pd.DataFrame:
    """Run-table rows of a sweep's trials (``trials.csv`` or ``top5.csv`` rows)."""
    pair = trials["pair"].astype(str)
    names = pair.str.rpartition("-")  # <dynamics>-<frame>: a registered name holds no "-"
    out = pd.DataFrame({
        "run": sweep + "/" + pair + "/trial_" + trials["trial"].astype(str),
        "source": "sweep", "sweep": sweep, "trial": trials["trial"],
        "state": trials.get("state", "COMPLETE"),  # top5.csv lists COMPLETE trials only
        "dynamics": trials.get("dynamics", names[0]),
        "frame": trials.get("frame", names[2]),
    }, index=trials.index)  # fmt: skip
    out["pruned"] = out["state"] == "PRUNED"
    out["finished"] = out["state"] == "COMPLETE"
    for key in ("iterations", "train_time_s", "train_cpu_s"):
        out[key] = trials.get(key)
    for m in ("reward", "energy", "success_rate"):  # the objective and its window's spread
        out[f"tail.{m}"] = trials.get(m)
        out[f"tail_se.{m}"] = trials.get(f"{m}_se")
    evals = {"eval_mean_": "mean_action.", "eval_sampled_": "sampled.", "eval_": "sampled."}
    for column in trials.columns:  # an older export's eval_<m>: the sampled actions'
        prefix = next((p for p in evals if column.startswith(p)), None)
        key = None if prefix is None else evals[prefix] + column.removeprefix(prefix)
        if key is not None and key not in out:
            out[key] = trials[column]
    space = load_space()
    for column in trials.columns:
        p = space.get(column.removeprefix("param.")) if column.startswith("param.") else None
        if p is not None:
            out[p.key] = [None if pd.isna(v) else _text(p.value(v)) for v in trials[column]]
    return out


def _text(value):
    return str(value) if isinstance(value, list) else value


def top_trials(runs: pd.DataFrame, n: int = TOP) -> pd.DataFrame:
    """The ``n`` best finished trials of every sweep and pair of ``runs`` by their objective
    (``tail.reward``; ties: the lower trial number, as a sweep's ``top5.csv``), with ``pair``
    and ``rank``; sweeps and pairs in the table's order."""
    runs = runs[runs["source"] == "sweep"]
    runs = runs.assign(pair=runs["dynamics"] + "-" + runs["frame"])
    done = runs[runs["state"] == "COMPLETE"]
    done = done.sort_values(["tail.reward", "trial"], ascending=[False, True], kind="stable")
    parts = []
    for sweep, pair in dict.fromkeys(zip(runs["sweep"], runs["pair"], strict=True)):
        part = done[(done["sweep"] == sweep) & (done["pair"] == pair)].head(n)
        parts.append(part.assign(rank=range(1, len(part) + 1)))
    return pd.concat(parts, ignore_index=True) if parts else done.assign(rank=0)


# ----------------------------------------------------------------------------------- studies
def main_study(final: pd.DataFrame) -> pd.DataFrame:
    """Training runs of the main study (SPEC 9.2): per scenario, the runs with that scenario's
    most common reward configuration, the default one among equally common ones (so exponent
    and collision runs stay out)."""
    train = final[final["source"] == "train"]
    reward = [c for c in REWARD_COLUMNS if c in train.columns]
    default = "|".join(str(asdict(RewardConfig())[c.split(".", 1)[1]]) for c in reward)
    keep = []
    for _, runs in train.groupby("scenario", sort=True):
        key = runs[reward].astype(str).agg("|".join, axis=1)
        counts = key.value_counts()
        common = counts.index[counts == counts.max()]
        keep.append(runs[key == (default if default in common else common[0])])
    return pd.concat(keep) if keep else train.iloc[:0]


def study_runs(final: pd.DataFrame, column: str) -> pd.DataFrame:
    """Training runs of groups that vary ``column`` (e.g. ``reward.c_e``) while every other
    choice (scenario, perception, frame, dynamics, n_agents, other reward coefficients) is fixed;
    only groups with at least two values of ``column``. Adds ``combination``
    (``perception/frame/dynamics``)."""
    train = final[final["source"] == "train"]
    fixed = [*CHOICES, "n_agents", *(c for c in REWARD_COLUMNS if c != column)]
    fixed = [c for c in fixed if c in train.columns]
    groups = [
        runs
        for _, runs in train.groupby(fixed, sort=True, dropna=False)
        if runs[column].nunique() >= 2
    ]
    if not groups:
        return train.iloc[:0].assign(combination=pd.Series(dtype=str))
    out = pd.concat(groups)
    return out.assign(combination=combination(out))


def combination(runs: pd.DataFrame) -> pd.Series:
    """``perception/frame/dynamics`` of each row."""
    return runs["perception"] + "/" + runs["frame"] + "/" + runs["dynamics"]
