"""The run table and the curves table: one schema, whatever the source (run directories, a
study's committed tables, a sweep's committed trials), and the committed tables read whole."""

from __future__ import annotations

import csv
import json
from pathlib import Path

import numpy as np
import pandas as pd
import pytest
from omegaconf import OmegaConf

from crowdexp.analysis.runs.table import (
    CURVE_COLUMNS,
    KINDS,
    RUN_COLUMNS,
    from_run_dirs,
    from_study,
    from_sweep,
    top_trials,
)
from crowdexp.config import RunConfig, flat_choices

ROOT = Path(__file__).resolve().parents[1]
RESULTS = ROOT / "results"
# the rows of the committed tables, counted from the files (header line left out)
STUDY_SMALL_RUNS, STUDY_CIRCLE12_RUNS = 68, 42  # both studies are complete
CAMPAIGN_TRIALS_AT_LEAST = 25  # the tuning campaign is running: it only adds trials


def kind(dtype) -> str:
    """The class of a column's dtype: ``flag``, ``integer``, ``number`` or ``text``."""
    if pd.api.types.is_bool_dtype(dtype):
        return "flag"
    if pd.api.types.is_integer_dtype(dtype):
        return "integer"
    if pd.api.types.is_float_dtype(dtype):
        return "number"
    assert pd.api.types.is_string_dtype(dtype), dtype
    return "text"


def write_run(run_dir: Path, iterations: int = 10) -> Path:
    """A finished run directory: config.yaml, metrics.csv (reward = iteration) and a summary."""
    cfg = RunConfig()
    cfg.ppo.iterations = iterations
    run_dir.mkdir(parents=True)
    OmegaConf.save(OmegaConf.structured(cfg), run_dir / "config.yaml")
    it = np.arange(iterations)
    pd.DataFrame({"iteration": it, "reward": it * 1.0, "energy": 50.0 - it, "efficiency": 1.1,
                  "success_rate": 1.0, "contacts_per_agent": 0.5}).to_csv(
        run_dir / "metrics.csv", index=False)  # fmt: skip
    evaluation = {"reward": 2.0, "energy": 40.0}
    summary = {"run_dir": str(run_dir), "choices": flat_choices(cfg), "iterations": iterations,
               "train_time_s": 3.0, "train_cpu_s": 4.0, "mean_action": evaluation,
               "sampled": evaluation}  # fmt: skip
    (run_dir / "summary.json").write_text(json.dumps(summary))
    return run_dir


def csv_rows(path: Path) -> int:
    with path.open(newline="") as f:
        return sum(1 for _ in csv.DictReader(f))


@pytest.fixture(scope="module")
def readers(tmp_path_factory) -> dict[str, tuple[pd.DataFrame, pd.DataFrame]]:
    root = tmp_path_factory.mktemp("runs")
    write_run(root / "runs" / "seed0")
    return {
        "run directories": from_run_dirs([root]),
        "study": from_study(RESULTS / "study_small"),
        "campaign": from_sweep(RESULTS / "sweep_circle12_r4"),
        "sweeps side by side": from_sweep(RESULTS / "sweep_demo"),
    }


def test_every_reader_gives_the_same_columns_of_the_same_kinds(readers):
    assert len(RUN_COLUMNS) == len(set(RUN_COLUMNS))
    for source, (runs, curves) in readers.items():
        assert list(runs.columns) == list(RUN_COLUMNS), source
        kinds = {c: kind(runs[c].dtype) for c in runs.columns}
        assert kinds == KINDS, source
        assert list(curves.columns) == list(CURVE_COLUMNS), source
        assert kind(curves["run"].dtype) == "text" and kind(curves["iteration"].dtype) == "integer"
        assert all(kind(curves[c].dtype) == "number" for c in CURVE_COLUMNS[2:]), source
        assert runs["run"].is_unique and runs["run"].notna().all(), source
        assert set(curves["run"]) <= set(runs["run"]), source


def test_the_committed_tables_are_read_whole():
    counted = {
        "study_small": csv_rows(RESULTS / "study_small" / "final.csv"),
        "study_circle12": csv_rows(RESULTS / "study_circle12" / "final.csv"),
        "sweep_circle12_r4": csv_rows(RESULTS / "sweep_circle12_r4" / "trials.csv"),
    }
    assert counted["study_small"] == STUDY_SMALL_RUNS
    assert counted["study_circle12"] == STUDY_CIRCLE12_RUNS
    assert counted["sweep_circle12_r4"] >= CAMPAIGN_TRIALS_AT_LEAST
    for name in ("study_small", "study_circle12"):
        runs, curves = from_study(RESULTS / name)
        assert len(runs) == counted[name]
        committed = pd.read_parquet(RESULTS / name / "curves.parquet")
        assert len(curves) == len(committed) and set(curves["run"]) == set(runs["run"])
        assert (runs["source"] == "train").all() and runs["grid"].notna().all()
    runs, curves = from_sweep(RESULTS / "sweep_circle12_r4")
    assert len(runs) == counted["sweep_circle12_r4"]
    assert len(curves) == len(
        pd.read_parquet(RESULTS / "sweep_circle12_r4" / "intermediate.parquet")
    )


def test_a_sweep_trial_is_its_pair_its_hyperparameters_and_its_objective():
    trials = pd.read_csv(RESULTS / "sweep_circle12_r4" / "trials.csv")
    runs, _ = from_sweep(RESULTS / "sweep_circle12_r4")
    assert (runs["dynamics"].tolist(), runs["frame"].tolist()) == (
        trials["dynamics"].tolist(), trials["frame"].tolist())  # fmt: skip
    assert np.allclose(runs["tail.reward"], trials["reward"], equal_nan=True)
    assert np.allclose(runs["tail_se.energy"], trials["energy_se"], equal_nan=True)
    assert np.allclose(runs["mean_action.reward"], trials["eval_mean_reward"], equal_nan=True)
    assert np.allclose(runs["sampled.energy"], trials["eval_sampled_energy"], equal_nan=True)
    assert np.allclose(runs["ppo.gamma"], 1 - trials["param.one_minus_gamma"])
    assert np.allclose(runs["ppo.lr"], trials["param.lr"])
    assert runs.loc[0, "model.common_layers"] == "[128, 128]"  # trial 0: 128x128, as text
    assert (runs["pruned"] == (trials["state"] == "PRUNED")).all()
    assert runs["scenario"].isna().all()  # not in a sweep's trials: there, NaN
    # the best trials of the run table are the campaign's top5.csv, rank by rank
    top = top_trials(runs)
    committed = pd.read_csv(RESULTS / "sweep_circle12_r4" / "top5.csv")
    assert top[["pair", "rank", "trial"]].values.tolist() == (
        committed[["pair", "rank", "trial"]].values.tolist())  # fmt: skip


def test_sweeps_side_by_side_keep_their_labels_and_a_study_needs_its_table(tmp_path):
    runs, curves = from_sweep(RESULTS / "sweep_demo")
    summary = pd.read_csv(RESULTS / "sweep_demo" / "summary.csv")
    assert list(dict.fromkeys(runs["sweep"])) == list(dict.fromkeys(summary["sweep"]))
    assert len(runs) == sum(csv_rows(p) for p in (RESULTS / "sweep_demo").glob("*_trials.csv"))
    assert curves.empty  # no intermediate values committed for the demo
    with pytest.raises(Exception, match="no final.csv"):
        from_study(tmp_path)
    with pytest.raises(Exception, match="trials.csv"):
        from_sweep(tmp_path)
