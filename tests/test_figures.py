"""Aggregation table and figures, from a synthetic tree of small run directories and from a real
tiny training run."""

from __future__ import annotations

import itertools
import json
import zlib
from pathlib import Path

import numpy as np
import pandas as pd
import pytest
from omegaconf import OmegaConf

from crowdexp.analysis.figures import make_figures, sweep_table
from crowdexp.analysis.runs.table import (
    REWARD_COLUMNS,
    collect,
    final_table,
    find_runs,
    from_run_dirs,
    main_study,
    study_runs,
    write_tables,
)
from crowdexp.cli import main as cli_main
from crowdexp.config import RunConfig, ScenarioConfig, flat_choices
from crowdexp.runs.train import METRICS

ITERATIONS = 10
SCENARIOS = {"circle12": 12, "crossway50": 50}
MAIN = list(
    itertools.product(SCENARIOS, ("agents", "rays"), ("egocentric", "absolute"),
                      ("polar_vel", "cart_vel"), (0, 1))
)  # fmt: skip
EXPONENT = [(1.5, s) for s in (0, 1)] + [(2.0, s) for s in (0, 1)]  # plus c_e = 1 of the main runs
COLLISION = [(0.0, s) for s in (0, 1)] + [(0.1, s) for s in (0, 1)]  # plus c_c = 0.05
SWEEP_TRIALS = 12  # two (dynamics, frame) pairs, alternating


def write_run(run_dir: Path, scenario="circle12", perception="agents", frame="egocentric",
              dynamics="polar_vel", seed=0, c_e=1.0, c_c=0.05, lr=8.75e-5) -> Path:  # fmt: skip
    """A run directory as crowdexp.runs.train writes it, with made-up metrics: reward rises
    linearly from -5 to -5 + 9 * slope, so its final value (last 5% = last iteration) is known."""
    cfg = RunConfig(scenario=ScenarioConfig(name=scenario, n_agents=SCENARIOS.get(scenario, 12)))
    cfg.perception.kind, cfg.frame.kind, cfg.dynamics.kind = perception, frame, dynamics
    cfg.seed = seed
    cfg.reward.c_e, cfg.reward.c_c, cfg.ppo.lr = c_e, c_c, lr
    cfg.ppo.iterations = ITERATIONS  # as planned as logged: a finished run
    run_dir.mkdir(parents=True)
    OmegaConf.save(OmegaConf.structured(cfg), run_dir / "config.yaml")
    rng = np.random.default_rng(zlib.crc32(str(run_dir.relative_to(run_dir.parents[2])).encode()))
    slope = 0.5 + rng.random() + (dynamics == "polar_vel")
    it = np.arange(ITERATIONS)
    metrics = pd.DataFrame({"iteration": it, "samples": 72, "time": 0.1 * (it + 1)})
    for k, m in enumerate(METRICS):
        metrics[m] = rng.random(ITERATIONS) + k
    metrics["reward"] = -5 + slope * it
    metrics["energy"] = 60 - 2 * it * c_e + 10 * c_c + rng.random(ITERATIONS)
    metrics["success_rate"] = np.clip(0.1 * it * slope, 0, 1)
    metrics["contacts_per_agent"] = 3 / (1 + 10 * c_c) + rng.random(ITERATIONS)
    metrics["losses/policy"], metrics["charts/std"] = 0.01, 1.0
    metrics.to_csv(run_dir / "metrics.csv", index=False)
    final = {m: float(metrics[m].iloc[-1]) for m in METRICS}
    summary = {"run_dir": str(run_dir), "choices": flat_choices(cfg), "iterations": ITERATIONS,
               "train_time_s": 1.0, "sampled": final,
               "mean_action": {**final, "reward": 1.0}}  # fmt: skip
    (run_dir / "summary.json").write_text(json.dumps(summary))
    return run_dir


@pytest.fixture(scope="module")
def tree(tmp_path_factory) -> Path:
    root = tmp_path_factory.mktemp("synthetic") / "outputs"
    for sc, p, f, d, s in MAIN:
        write_run(root / "runs" / sc / f"{p}-{f}-{d}" / f"seed{s}", sc, p, f, d, s)
    for c_e, s in EXPONENT:
        write_run(root / "exponent" / f"ce{c_e}" / f"seed{s}", "crossway50", seed=s, c_e=c_e)
    for c_c, s in COLLISION:
        write_run(root / "collision" / f"cc{c_c}" / f"seed{s}", "circle12", seed=s, c_c=c_c)
    for n in range(
        SWEEP_TRIALS
    ):  # the layout of crowdexp.experiments.sweep: <sweep>/<pair>/trial_<n>
        dyn = ("polar_vel", "cart_acc")[n % 2]
        write_run(root / "sweeps" / "s1" / f"{dyn}-egocentric" / f"trial_{n // 2}", "circle12_r4",
                  dynamics=dyn, lr=10.0 ** -(1 + n))  # fmt: skip
    # s1 exported polar_vel only: its top5.csv rows replace those trials, cart_acc comes from
    # the trial directories; s2 has a top5.csv only, with the pair as its one pair column
    top5 = {"pair": "polar_vel-egocentric", "dynamics": "polar_vel", "frame": "egocentric",
            "rank": range(1, 6), "trial": range(5), "reward": [105.0, 104, 103, 102, 101],
            "energy": 40.0, "param.lr": 1e-3}  # fmt: skip
    pd.DataFrame(top5).to_csv(root / "sweeps" / "s1" / "top5.csv", index=False)
    s2 = root / "sweeps" / "s2"
    s2.mkdir(parents=True)
    top5 = {"pair": "polar_acc-relative", "rank": range(1, 6), "trial": range(5),
            "reward": [5.0, 4, 3, 2, 1], "energy": 40.0, "lr": 1e-3}  # fmt: skip
    pd.DataFrame(top5).to_csv(s2 / "top5.csv", index=False)
    return root


N_RUNS = len(MAIN) + len(EXPONENT) + len(COLLISION) + SWEEP_TRIALS


# -------------------------------------------------------------------------------- aggregation
def test_collect_one_row_per_run_and_iteration(tree):
    df = collect([tree])
    assert len(find_runs(tree)) == N_RUNS
    assert len(df) == N_RUNS * ITERATIONS
    assert df.groupby(["run_dir", "iteration"]).size().max() == 1
    expected = {"run_dir", "source", "sweep", "trial", "scenario", "perception", "frame",
                "dynamics", "seed", "n_agents", "ppo.lr", "model.activation", "losses/policy",
                "charts/std", *REWARD_COLUMNS, *METRICS}  # fmt: skip
    assert expected <= set(df.columns)
    assert (df["source"] == "sweep").sum() == SWEEP_TRIALS * ITERATIONS
    sweep = df[df["source"] == "sweep"]
    assert sweep["trial"].notna().all() and (sweep["sweep"] == str(tree / "sweeps" / "s1")).all()
    assert set(df.loc[df["source"] == "train", "scenario"]) == set(SCENARIOS)


def test_final_table_and_studies(tree, tmp_path):
    df = collect(tree)
    final = final_table(df)
    assert len(final) == N_RUNS and final["run_dir"].is_unique
    # 10 iterations: the last 5% is ceil(0.5) = 1 iteration, so the tail reward is the last one
    last = df.sort_values("iteration").groupby("run_dir")["reward"].last()
    assert np.allclose(final.set_index("run_dir")["tail.reward"], last.loc[final["run_dir"]])
    assert {"sampled.energy", "mean_action.reward", "train_time_s"} <= set(final.columns)
    assert (final["mean_action.reward"] == 1.0).all()  # the evaluation, from summary.json
    assert np.allclose(final["sampled.reward"], final["tail.reward"])  # write_run's summary

    main = main_study(final)  # exponent and collision runs have other rewards: left out
    assert len(main) == len(MAIN)
    exponent = study_runs(final, "reward.c_e")
    assert sorted(exponent["reward.c_e"].unique()) == [1.0, 1.5, 2.0] and len(exponent) == 6
    assert set(exponent["combination"]) == {"agents/egocentric/polar_vel"}
    collision = study_runs(final, "reward.c_c")
    assert sorted(collision["reward.c_c"].unique()) == [0.0, 0.05, 0.1] and len(collision) == 6

    runs, _ = from_run_dirs([tree])  # the exported top5.csv rows in place of their trials
    top = sweep_table(runs)
    assert top.groupby(["dynamics", "frame"]).size().to_dict() == {
        ("cart_acc", "egocentric"): 5, ("polar_acc", "relative"): 5, ("polar_vel", "egocentric"): 5,
    }  # fmt: skip
    assert sorted(top.loc[top["dynamics"] == "polar_vel", "reward"]) == [101, 102, 103, 104, 105]
    assert set(top["sweep"].map(lambda p: Path(p).name)) == {"s1", "s2"}
    assert not final["pruned"].any()

    runs, final_csv = write_tables(df, tmp_path / "tables")
    assert runs.name == "runs.parquet" and len(pd.read_parquet(runs)) == len(df)
    assert len(pd.read_csv(final_csv)) == N_RUNS


def test_a_pruned_trial_is_not_among_the_top_trials(tmp_path):
    """A trial its pruner stopped early (pruned.json) is marked and left out of the top-5 bars,
    even when its short training's tail looks best."""
    sweep = tmp_path / "sweeps" / "s"
    dirs = [write_run(sweep / "cart_acc-egocentric" / f"trial_{n}", "circle12_r4",
                      dynamics="cart_acc") for n in range(3)]  # fmt: skip
    metrics = pd.read_csv(dirs[0] / "metrics.csv")
    metrics["reward"] = 1e3  # by far the best tail
    metrics.to_csv(dirs[0] / "metrics.csv", index=False)
    (dirs[0] / "pruned.json").write_text(json.dumps({"iteration": 4, "reason": "median"}))
    final = final_table(collect([tmp_path]))
    assert final.set_index("trial")["pruned"].to_dict() == {0: True, 1: False, 2: False}
    top = sweep_table(from_run_dirs([tmp_path])[0])
    assert sorted(top["trial"].tolist()) == [1, 2] and (top["reward"] < 1e3).all()


# -------------------------------------------------------------------------------------- figures
def test_figures_from_synthetic_runs(tree, tmp_path, capsys):
    out, tables = tmp_path / "figures", tmp_path / "tables"
    assert cli_main(["figures", f"roots={tree}", f"out={out}", f"tables={tables}"]) == 0
    printed = capsys.readouterr().out
    assert "skipped" not in printed, printed
    names = ["sweep_top5", "exponent_study", "collision_study", "scenarios"]
    for sc in SCENARIOS:
        names += [f"choice_energy_{sc}", f"training_curves_{sc}", f"training_curves_{sc}_zoom"]
    for name in names:
        for ext in ("png", "pdf"):
            path = out / f"{name}.{ext}"
            assert path.is_file() and path.stat().st_size > 1000, path
    assert (tables / "runs.parquet").stat().st_size > 0 and (tables / "final.csv").is_file()


def test_missing_data_is_named(tmp_path):
    root = tmp_path / "outputs"
    write_run(root / "runs" / "circle12" / "a" / "seed0")  # one training run, nothing else
    results = make_figures(*from_run_dirs([root]), tmp_path / "figures", where=str(root))
    assert "no sweep results" in results["sweep_top5"] and str(root) in results["sweep_top5"]
    assert "reward.c_e" in results["exponent_study"]
    assert "reward.c_c" in results["collision_study"]
    assert all(p.stat().st_size > 0 for p in results["choice_energy_circle12"])

    empty = make_figures(*from_run_dirs([tmp_path / "nothing"]), tmp_path / "figures2")
    assert "no training runs" in empty["training_curves"]
    assert all(isinstance(v, str) for k, v in empty.items() if k != "scenarios")


# ---------------------------------------------------------------------------- real tiny run
def test_real_tiny_run_aggregates_and_renders(tmp_path):
    args = ["train", "scenario=circle6", "ppo.iterations=2", "ppo.epochs=1", "max_steps=12",
            "eval_episodes=1", "ppo.num_envs=1", "progress=false",
            f"out_root={tmp_path}"]  # fmt: skip
    assert cli_main(args) == 0
    (run_dir,) = find_runs(tmp_path)
    df = collect(tmp_path)
    assert len(df) == 2 and set(df["iteration"]) == {0, 1}
    assert df["scenario"].iloc[0] == "circle6" and (df["source"] == "train").all()
    final = final_table(df)
    assert len(final) == 1 and np.isfinite(final["sampled.energy"]).all()
    assert np.isfinite(final["tail.energy"]).all()

    assert cli_main(["render", str(run_dir)]) == 0
    for name in ("trajectory.png", "trajectory.gif"):
        assert (run_dir / name).stat().st_size > 0
    (run_dir / "trajectory.npz").unlink()  # rebuilt from the checkpoint
    (run_dir / "trajectory.gif").unlink()
    assert cli_main(["render", str(run_dir), "episodes=1", "stride=4"]) == 0
    assert (run_dir / "trajectory.npz").is_file()
    assert (run_dir / "trajectory.gif").stat().st_size > 0

    results = make_figures(*from_run_dirs([tmp_path]), tmp_path / "figures")
    expected = ["choice_energy_circle6", "training_curves_circle6", "training_curves_circle6_zoom"]
    for name in expected:
        assert all(p.stat().st_size > 0 for p in results[name]), results[name]


def test_render_rejects_a_non_run(tmp_path, capsys):
    assert cli_main(["render", str(tmp_path)]) == 2
    assert "not a run directory" in capsys.readouterr().err


def test_a_reward_terms_total_is_aggregated_without_a_list_to_edit(tmp_path):
    # METRICS comes from the reward's terms; a user's own term's total_<name> column is kept too
    assert [m for m in METRICS if m.startswith("total_")] == [
        "total_goal", "total_progress", "total_comfort", "total_collision", "total_urgency",
        "total_energy",
    ]  # fmt: skip
    run = write_run(tmp_path / "runs" / "circle12" / "seed0")
    metrics = pd.read_csv(run / "metrics.csv")
    metrics["total_queue"] = np.arange(len(metrics), dtype=float)
    metrics.to_csv(run / "metrics.csv", index=False)
    final = final_table(collect(tmp_path / "runs"))
    assert final["tail.total_queue"].tolist() == [ITERATIONS - 1]  # the last 5 %: the last one
    assert final["mean_action.total_queue"].isna().all()  # not in its evaluation: NaN
