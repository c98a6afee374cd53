"""A run's final values, one definition for ``crowdexp figures`` and a study's ``final.csv``:
hand-worked evaluation and tail values from a written run directory, NaN evaluation columns of
a run without one, a reward term's metric flowing through by name, the committed tables (no
tail columns) still read, and the figures command drawing each value."""

from __future__ import annotations

import json
import math
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pandas as pd
import pytest
from omegaconf import OmegaConf

import crowdexp.analysis.figures as figures
from crowdexp.analysis.runs.final_values import (
    MODES,
    as_metrics,
    final_values,
    metric_names,
    tail_rows,
)
from crowdexp.analysis.runs.table import collect, final_table, from_run_dirs
from crowdexp.analysis.study.tables import StudyTables
from crowdexp.cli import main
from crowdexp.config import RunConfig, flat_choices
from crowdexp.runs.train import METRICS
from crowdexp.sim.reward import TERMS

ROOT = Path(__file__).resolve().parents[1]
ITERATIONS = 30  # the tail: ceil(0.05 * 30) = ceil(1.5) = 2 iterations, 28 and 29
EVALUATED = {"reward": -3.5, "energy": 41.0, "success_rate": 1.0, "time_to_goal": None}


def write_run(run_dir: Path, evaluated: bool = True, extra: str | None = None) -> Path:
    """A run directory as crowdexp.runs.train writes it: reward = iteration, energy = 100 -
    iteration, time_to_goal NaN in the last iteration; its summary's evaluation is
    :data:`EVALUATED` (sampled: reward - 1). ``extra``: a reward term of the user's own, logged
    and evaluated as ``total_<extra>`` = 2 x iteration (evaluated: 7.0)."""
    cfg = RunConfig()
    cfg.ppo.iterations = ITERATIONS  # planned as logged and evaluated: a finished run
    run_dir.mkdir(parents=True)
    OmegaConf.save(OmegaConf.structured(cfg), run_dir / "config.yaml")
    it = np.arange(ITERATIONS, dtype=float)
    last = it == ITERATIONS - 1
    metrics = pd.DataFrame({"iteration": it.astype(int), "samples": 72, "reward": it,
                            "energy": 100.0 - it, "efficiency": 1.2, "success_rate": 0.5,
                            "contacts_per_agent": 0.0,
                            "time_to_goal": np.where(last, np.nan, it)})  # fmt: skip
    if extra:
        metrics[f"total_{extra}"] = 2.0 * it
    metrics.to_csv(run_dir / "metrics.csv", index=False)
    if evaluated:
        mean = dict(EVALUATED) | ({f"total_{extra}": 7.0} if extra else {})
        sampled = mean | {"reward": EVALUATED["reward"] - 1.0}
        summary = {"run_dir": str(run_dir), "choices": flat_choices(cfg),
                   "iterations": ITERATIONS, "train_time_s": 12.0, "train_cpu_s": 20.0,
                   "mean_action": mean, "sampled": sampled}  # fmt: skip
        (run_dir / "summary.json").write_text(json.dumps(summary))
    return run_dir


def spec_of(run_dir: Path, name: str = "pairs/polar_vel/egocentric/seed0"):
    """What StudyTables.record reads of a crowdexp.experiments.study.RunSpec."""
    return SimpleNamespace(name=name, cell={"grid": "pairs"}, run_dir=str(run_dir))


def check_hand_worked(row) -> None:
    assert row["mean_action.reward"] == -3.5 and row["sampled.reward"] == -4.5
    assert row["mean_action.energy"] == 41.0 and row["sampled.success_rate"] == 1.0
    assert math.isnan(row["mean_action.time_to_goal"])  # null in the summary
    assert math.isnan(row["mean_action.mean_speed"])  # not in the summary
    assert row["tail.reward"] == pytest.approx((28 + 29) / 2)
    assert row["tail.energy"] == pytest.approx((72 + 71) / 2)
    assert row["tail.time_to_goal"] == pytest.approx(28.0)  # the NaN of iteration 29 left out
    assert math.isnan(row["tail.mean_speed"])  # not logged


# ------------------------------------------------------------------------------------ tests
def test_tail_rows_hand_worked():
    assert [tail_rows(n) for n in (0, 1, 10, 20, 21, 30, 120, 1000)] == [1, 1, 1, 1, 2, 2, 6, 50]


def test_a_runs_final_row_is_its_evaluation_and_its_tail_in_both_pipelines(tmp_path):
    run = write_run(tmp_path / "outputs" / "runs" / "a" / "seed0")
    write_run(tmp_path / "outputs" / "runs" / "b" / "seed0", evaluated=False)  # a sweep trial
    final = final_table(collect(tmp_path / "outputs")).set_index("run_dir")
    check_hand_worked(final.loc[str(run)])
    assert final.loc[str(run), "train_cpu_s"] == 20.0
    old = final.loc[str(tmp_path / "outputs" / "runs" / "b" / "seed0")]
    assert all(math.isnan(old[f"{mode}.{m}"]) for mode in MODES for m in METRICS)
    assert math.isnan(old["train_time_s"]) and old["tail.reward"] == pytest.approx(28.5)

    tables = StudyTables(tmp_path / "results")  # the study's final.csv: the same row
    assert tables.record([spec_of(run)]) == 1
    row = pd.read_csv(tables.final_path).iloc[0]
    check_hand_worked(row)
    assert row["run"] == "pairs/polar_vel/egocentric/seed0" and row["grid"] == "pairs"
    assert row["iterations"] == ITERATIONS and row["train_time_s"] == 12.0
    metrics = [c for c in final.columns if c.split(".")[0] in (*MODES, "tail")]
    assert sorted(c for c in row.index if c.split(".")[0] in (*MODES, "tail")) == sorted(metrics)


def test_a_new_reward_terms_metric_flows_through_by_name(tmp_path):
    # train.METRICS names every term of the reward, derived from its TERMS, not by hand
    assert [m for m in METRICS if m.startswith("total_")] == [f"total_{t}" for t in TERMS]
    assert metric_names(["reward", "total_queue", "total_goal"]) == [*METRICS, "total_queue"]
    # a term of the user's own (logged and evaluated as total_queue) needs no list edited
    run = write_run(tmp_path / "outputs" / "seed0", extra="queue")
    (row,) = final_table(collect(tmp_path / "outputs")).to_dict("records")
    assert row["mean_action.total_queue"] == 7.0 and row["sampled.total_queue"] == 7.0
    assert row["tail.total_queue"] == pytest.approx(2 * 28.5)
    tables = StudyTables(tmp_path / "results")
    tables.record([spec_of(run)])
    assert tables.final()["tail.total_queue"].tolist() == [pytest.approx(57.0)]
    assert as_metrics(tables.final(), "tail")["total_queue"].tolist() == [pytest.approx(57.0)]
    values = final_values(pd.read_csv(run / "metrics.csv"), None)  # no evaluation: NaN
    assert math.isnan(values["sampled.total_queue"]) and values["tail.total_queue"] == 57.0


def test_the_committed_tables_without_tail_columns_still_read_and_grow(tmp_path):
    # the committed campaign table's first rows were written by the older code, without the tail
    # (and the reward totals); later rows have them, so those rows, with the columns the older code
    # wrote, are the older file, as it was committed
    committed = pd.read_csv(ROOT / "results" / "study_circle12" / "final.csv")
    older = committed.get("tail.reward", pd.Series(math.nan, index=committed.index)).isna()
    old = committed[older].dropna(axis=1, how="all").reset_index(drop=True)
    assert len(old) >= 6 and not any(c.startswith("tail.") for c in old.columns)
    shown = as_metrics(old)  # the default: the evaluation, mean action
    assert shown["energy"].tolist() == old["mean_action.energy"].tolist()
    assert as_metrics(old, "tail")["energy"].isna().all()  # no tail there: NaN, not an error
    results = tmp_path / "study"
    results.mkdir()
    old.to_csv(results / "final.csv", index=False, float_format="%.6g")
    tables = StudyTables(results)
    assert tables.record([spec_of(write_run(tmp_path / "run"), "pairs/new/seed0")]) == 1
    grown = tables.final()
    assert list(grown.columns[: len(old.columns)]) == list(old.columns)  # old columns first
    pd.testing.assert_frame_equal(grown.iloc[: len(old)][list(old.columns)], old)
    assert grown.iloc[: len(old)]["tail.reward"].isna().all()
    assert grown.iloc[-1]["tail.reward"] == pytest.approx(28.5)


def test_figures_draw_the_chosen_value_and_say_which(tmp_path, monkeypatch, capsys):
    monkeypatch.setattr(figures, "scenario_figure", lambda out: [])  # not what is tested here
    root = tmp_path / "outputs"
    write_run(root / "runs" / "circle12" / "seed0", evaluated=False)  # an old run: no summary
    results = figures.make_figures(*from_run_dirs([root]), tmp_path / "f1")
    message = results["choice_energy_circle12"]
    assert "mean_action.energy" in message and "value=tail" in message, message
    args = ["figures", f"roots={root}", f"out={tmp_path / 'f3'}", f"tables={tmp_path / 't'}"]
    assert main([*args, "value=tail"]) == 0
    assert "choice_energy_circle12: skipped" not in capsys.readouterr().out
    for ext in ("png", "pdf"):
        assert (tmp_path / "f3" / f"choice_energy_circle12.{ext}").stat().st_size > 0
    final = pd.read_csv(tmp_path / "t" / "final.csv")
    assert final["tail.energy"].tolist() == [pytest.approx(71.5)]
    capsys.readouterr()
    assert main([*args, "value=last"]) == 2
    err = capsys.readouterr().err.strip()
    assert "value='last'" in err and "mean_action, sampled, tail" in err and "\n" not in err
