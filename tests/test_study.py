"""Study presets: grid expansion, best hyperparameters, joblib/Dask runs, skip on rerun."""

import csv
import dataclasses
import os
import re
import shutil
from pathlib import Path

import pandas as pd
import pytest
from omegaconf import OmegaConf

from crowdexp.cli import main
from crowdexp.commands.run import read_study
from crowdexp.compose import group_options
from crowdexp.errors import ConfigError
from crowdexp.experiments.study import expand, load_preset, runs_root

TINY = ["ppo.iterations=1", "ppo.epochs=1", "max_steps=10", "ppo.num_envs=1", "eval_episodes=1",
        "ppo.minibatch_size=512"]  # fmt: skip
SMALL_GRID = ["scenario=circle6", "perception=agents", "frame=egocentric",
              "dynamics=polar_vel,cart_vel", "seeds=1"]  # fmt: skip


def runs_of(
    name: str, *args: str, hparams: str = "reference", grids=None, out_root: str = "", **opts
):
    preset = load_preset(name)
    study = read_study(preset, name, list(args), grids=grids, hparams=hparams)
    return expand(study, out_root=runs_root(preset, out_root), **opts)


@pytest.mark.slow  # composes every run of every preset (~900 configs)
def test_presets_expand_to_the_spec_grids(tmp_path):
    assert group_options("experiment") == ["all_scenarios", "circle12_tuned", "collision",
                                           "exponent", "mean_vs_sampling", "ring",
                                           "study_circle12", "study_small"]  # fmt: skip
    runs = runs_of("all_scenarios", out_root=str(tmp_path))
    assert len(runs) == 4 * 3 * 4 * 3 * 8  # scenarios x perceptions x dynamics x frames x seeds
    assert len({r.run_dir for r in runs}) == len(runs)
    assert {dict(r.cell)["scenario"] for r in runs} == {"circle12", "crossway50", "corridor50",
                                                        "random20"}  # fmt: skip
    assert runs[0].run_dir == str(
        tmp_path / "all_scenarios/all/circle12/agents/cart_vel/absolute/seed0"
    )
    exponent = runs_of("exponent")
    c_e = sorted({float(dict(r.cell)["reward.c_e"]) for r in exponent})
    assert c_e == pytest.approx([1.0 + 0.1 * k for k in range(11)]) and len(exponent) == 2 * 11 * 8
    assert {dict(r.cell)["grid"] for r in exponent} == {"circle30", "crossway50"}
    collision = runs_of("collision")
    by_grid: dict[str, set] = {"circle12": set(), "crossway50": set()}
    for r in collision:
        by_grid[dict(r.cell)["grid"]].add(float(dict(r.cell)["reward.c_c"]))
    by_grid = {g: sorted(v) for g, v in by_grid.items()}
    assert by_grid["circle12"] == [0, 0.001, 0.005, 0.01, 0.05, 0.1, 0.2]
    assert by_grid["crossway50"][-1] == 20 and len(collision) == (7 + 13) * 8
    cfg = [r for r in collision if r.name == "crossway50/reward.c_c=20/seed3"][0].config()
    assert (cfg.scenario.name, cfg.frame.kind, cfg.dynamics.kind) == ("crossway50", "egocentric",
                                                                      "polar_vel")  # fmt: skip
    assert cfg.reward.c_c == 20 and cfg.seed == 3 and cfg.resume


def test_the_circle12_campaign_is_42_runs_at_the_reference_budget(tmp_path):
    from crowdexp.compose import compose_run

    runs = runs_of("study_circle12", out_root=str(tmp_path))
    assert len(runs) == 42 and len({r.run_dir for r in runs}) == 42
    cells = {tuple(kv for kv in r.cell if kv[0] != "seed") for r in runs}
    assert len(cells) == 14  # 12 (dynamics, frame) pairs with agents, rays and hybrid
    reference = compose_run([]).ppo
    for r in (runs[0], runs[-1]):
        cfg = r.config()
        assert cfg.scenario.name == "circle12" and cfg.scenario.radius == 6
        assert cfg.ppo == dataclasses.replace(reference, iterations=1000)
        assert cfg.eval_episodes == 8 and cfg.threads == 1
    rays = [r for r in runs if r.name == "perception/rays/seed1"][0].config()
    assert (rays.perception.kind, rays.frame.kind, rays.dynamics.kind) == ("rays", "egocentric",
                                                                         "polar_vel")  # fmt: skip
    # the campaign's order: seeds 0 and 1 of every cell (28 runs), then seed 2 (run_train sorts
    # the runs to train by seed, stably)
    order = sorted(runs, key=lambda r: int(dict(r.cell)["seed"]))
    assert {dict(r.cell)["seed"] for r in order[:28]} == {"0", "1"}
    assert {dict(r.cell)["seed"] for r in order[28:]} == {"2"}


def test_progress_line_counts_runs_and_cpu_hours():
    from crowdexp.analysis.study.tables import progress

    final = pd.DataFrame({"train_time_s": [4000.0, 3700.0], "train_cpu_s": [3600.0, float("nan")]})
    # CPU time 3600 s, wall time where CPU time is missing: 3700 s; mean 3650 s for 40 left
    assert progress(final, 42) == ("2/42 runs recorded; 2.0 CPU hours spent, about 40.6 left at "
                                   "61 CPU-min per run")  # fmt: skip
    assert progress(final.iloc[:0], 42) == "0/42 runs recorded"


def test_axis_overrides_restrict_the_grid_and_budget_overrides_reach_every_run():
    runs = runs_of("all_scenarios", "scenario=circle12", "dynamics=polar_vel,cart_vel",
                   "ppo.iterations=3", seeds=2, seed=5)  # fmt: skip
    assert len(runs) == 1 * 3 * 2 * 3 * 2
    assert {dict(r.cell)["seed"] for r in runs} == {"5", "6"}
    assert all("ppo.iterations=3" in r.overrides for r in runs)
    cfg = runs[-1].config()
    assert cfg.ppo.iterations == 3 and cfg.seed == 6 and cfg.scenario.name == "circle12"
    one = runs_of("collision", "reward.c_c=0.0", grids=["circle12"])  # 0.0 is the preset's 0
    assert [r.name for r in one][:1] == ["circle12/reward.c_c=0/seed0"] and len(one) == 8


def test_options_and_axes_take_hydra_lists(tmp_path, capsys):
    # grids=[...] (or grids=a,b) picks grids; an axis takes a sweep a,b or a list [a,b]
    args = ["run", "experiment=collision", "grids=[circle12]", "reward.c_c=[0,0.05]", "seeds=1",
            "hparams=reference", f"out_root={tmp_path}", "dry_run=true"]  # fmt: skip
    assert main(args) == 0
    out = capsys.readouterr().out
    assert "circle12/reward.c_c=0/seed0" in out and "circle12/reward.c_c=0.05/seed0" in out
    assert "[collision] 2 runs" in out and "crossway50" not in out
    args[2:4] = ["grids=circle12", "reward.c_c=0,0.05"]
    assert main(args) == 0
    assert capsys.readouterr().out == out


def test_study_runs_resume(tmp_path):
    # a study's runs are resumable by design: train() returns a finished run as it is
    (run,) = runs_of("collision", "reward.c_c=0", grids=["circle12"], seeds=1)
    assert run.config().resume


def test_best_hyperparameters_of_a_sweep_are_used(tmp_path):
    best = tmp_path / "sweep" / "best"
    best.mkdir(parents=True)
    record = {"overrides": ["ppo.lr=0.00123", "model.activation=relu", "ppo.gamma=0.95"]}
    OmegaConf.save(OmegaConf.create(record), best / "polar_vel-egocentric.yaml")
    runs = runs_of("all_scenarios", "scenario=circle12", "perception=agents",
                   "frame=egocentric", "dynamics=polar_vel,cart_vel", "ppo.gamma=0.9",
                   hparams=str(tmp_path / "sweep"), seeds=1)  # fmt: skip
    polar, cart = (next(r for r in runs if dict(r.cell)["dynamics"] == d).config()
                   for d in ("polar_vel", "cart_vel"))  # fmt: skip
    assert polar.ppo.lr == 0.00123 and polar.model.activation == "relu"
    assert polar.ppo.gamma == 0.9  # a command-line override beats the sweep's value
    assert cart.ppo.lr == 8.75e-5 and cart.model.activation == "tanh"  # reference
    with pytest.raises(ConfigError, match="no best"):
        runs_of("collision", hparams=str(tmp_path / "nowhere"))


@pytest.mark.parametrize(
    "args, words",
    [
        (["experiment=nope"], ["experiment", "all_scenarios", "mean_vs_sampling"]),
        ([], ["experiment=", "collision"]),
        (["experiment=collision", "grids=circle99"], ["grids", "crossway50"]),
        (["experiment=collision", "backend=spark"], ["backend", "dask"]),
        (["experiment=collision", "ppo.lrr=1"], ["ppo.lrr"]),
        (["experiment=collision", "reward.c_c=-1"], ["c_c"]),
        (["experiment=mean_vs_sampling", "ppo.lr=1"], ["filters", "scenario"]),
        (["experiment=collision", "grids=[circle12,circle99]"], ["grids", "circle99"]),
        (["experiment=collision", "reward.c_c=[0,x]"], ["reward.c_c"]),
        (["experiment=collision", "seeds=[1,2]"], ["seeds", "one value"]),
    ],
)
def test_bad_input_is_one_line(args, words, tmp_path, capsys):
    assert main(["run", f"out_root={tmp_path}", "hparams=reference", *args]) == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith("error:") and "\n" not in err and "Traceback" not in err
    for w in words:
        assert w in err


@pytest.mark.slow
def test_tiny_grid_through_a_dask_cluster_skips_finished_runs(tmp_path, capsys):
    distributed = pytest.importorskip("distributed")
    args = ["run", "experiment=all_scenarios", *SMALL_GRID, *TINY, f"out_root={tmp_path}",
            "hparams=reference", "backend=dask"]  # fmt: skip
    with distributed.LocalCluster(n_workers=2, threads_per_worker=1, processes=True,
                                  dashboard_address=None) as cluster:  # fmt: skip
        args.append(f"scheduler={cluster.scheduler_address}")
        assert main(args) == 0
        summaries = sorted((tmp_path / "all_scenarios").rglob("summary.json"))
        assert len(summaries) == 2
        assert all((s.parent / "config.yaml").exists() for s in summaries)
        stamps = {s: os.stat(s).st_mtime_ns for s in summaries}
        capsys.readouterr()
        assert main(args) == 0  # rerun: nothing to do
        assert "2 finished already, 0 to run" in capsys.readouterr().out
        assert {s: os.stat(s).st_mtime_ns for s in summaries} == stamps
        summaries[0].unlink()  # an interrupted grid: only the missing run trains again
        assert main(args) == 0
        assert "1 finished already, 1 to run" in capsys.readouterr().out
        assert os.stat(summaries[1]).st_mtime_ns == stamps[summaries[1]]
    with (tmp_path / "all_scenarios" / "runs.csv").open() as f:
        rows = list(csv.DictReader(f))
    assert {r["dynamics"] for r in rows} == {"polar_vel", "cart_vel"}
    assert all(r["sampled.energy"] and r["mean_action.energy"] for r in rows)

    # mean action versus sampling on the runs just trained (local processes)
    evaluate = ["run", "experiment=mean_vs_sampling", f"out_root={tmp_path}", "episodes=1",
                "n_jobs=2"]  # fmt: skip
    assert main(evaluate) == 0
    table = tmp_path / "mean_vs_sampling" / "mean_vs_sampling.csv"
    with table.open() as f:
        rows = list(csv.DictReader(f))
    assert sorted((r["dynamics"], r["mode"]) for r in rows) == [
        ("cart_vel", "mean_action"), ("cart_vel", "sampled"),
        ("polar_vel", "mean_action"), ("polar_vel", "sampled"),
    ]  # fmt: skip
    assert all(r["energy"] and r["success_rate"] for r in rows)
    capsys.readouterr()
    assert main([*evaluate, "dynamics=polar_vel"]) == 0
    out = capsys.readouterr().out
    assert "1 runs: 1 finished already, 0 to run" in out
    assert Path(table).exists()


def test_study_small_end_to_end_tables_figures_and_skip(tmp_path, capsys):
    # the reduced study on a tiny budget: two cells of two grids, then its figures
    results, out = tmp_path / "results", tmp_path / "out"
    args = ["experiment=study_small", f"results={results}", f"out_root={out}", "seeds=1",
            "grids=pairs,collision", "dynamics=polar_vel", "frame=egocentric,absolute",
            "reward.c_c=0,0.05", "n_jobs=1", *TINY]  # fmt: skip
    assert main(["run", *args]) == 0
    # each trained run printed its progress line (at its first and every 100th iteration)
    lines = re.findall(r"^\[circle12\S*/agents-\w+-polar_vel seed 0\] it 1/1 reward .* ETA",
                       capsys.readouterr().out, re.M)  # fmt: skip
    assert len(lines) == 3, lines
    # how a run prints is no part of what it trains; a training override is, and is reported
    assert main(["run", *args, "progress=false"]) == 0
    assert "other overrides" not in capsys.readouterr().out
    assert main(["run", *args, "ppo.lr=0.002"]) == 0  # the preset has 1e-3
    assert "note: 3 finished runs were trained with other overrides" in capsys.readouterr().out
    final = pd.read_csv(results / "final.csv")
    # pairs: 2 frames; collision: 2 values, of which c_c=0.05 is the pairs' egocentric run
    assert sorted(final["run"]) == [
        "collision/reward.c_c=0.05/seed0",
        "collision/reward.c_c=0/seed0",
        "pairs/polar_vel/absolute/seed0",
        "pairs/polar_vel/egocentric/seed0",
    ]
    for mode in ("mean_action", "sampled"):
        for m in ("reward", "energy", "efficiency", "success_rate", "contacts_per_agent"):
            assert final[f"{mode}.{m}"].notna().all()
    assert (final["train_cpu_s"] > 0).all()
    assert final["tail.reward"].notna().all()  # the training curve's tail, its own column
    trained = list(out.rglob("summary.json"))
    assert len(trained) == 3  # the shared run was trained once
    curves = pd.read_parquet(results / "curves.parquet")
    assert set(curves["run"]) == set(final["run"]) and len(curves) == 4  # 1 iteration each
    # a fresh machine: no outputs/, the committed table says the runs are done
    shutil.rmtree(out)
    capsys.readouterr()
    assert main(["run", *args]) == 0
    out_text = capsys.readouterr().out
    assert "4 finished already, 0 to run" in out_text
    assert "4/4 runs recorded" in out_text
    assert not out.exists() or not list(out.rglob("summary.json"))
    # figures and findings from the tables alone
    figs = tmp_path / "figs"
    assert main(["analyze", "study", f"results={results}", f"out={figs}"]) == 0
    for name in ("pairs.png", "collision.png", "mean_vs_sampling.png", "curves_pairs.png",
                 "curves_collision.png", "findings.md"):  # fmt: skip
        assert (figs / name).stat().st_size > 0, name
    text = (figs / "findings.md").read_text()
    assert "| polar_vel | egocentric |" in text and "reward.c_c" in text


@pytest.mark.parametrize(
    "line, named",
    [
        ("colour: red", "unknown keys ['colour']"),
        ("kind: plot", "kind='plot'"),
        ("tuned: 1", "tuned=1"),
        ("ship_policies: 'yes'", "ship_policies='yes'"),
        ("seeds: 1", "cannot be read"),
        ("grids: [", "cannot be read"),
    ],
)
def test_a_bad_preset_key_is_refused_in_one_line_naming_it(tmp_path, monkeypatch, line, named):
    # every class of bad preset key: unknown, an unknown kind, a switch that is not a boolean,
    # a key given twice (seeds:), a file that is not YAML
    from crowdexp.paths import conf_dir

    conf = tmp_path / "conf"
    shutil.copytree(conf_dir(), conf)
    text = (conf / "experiment" / "study_small.yaml").read_text()
    if line.startswith("kind:"):  # replaces the preset's own
        text = text.replace("kind: train", "")
    (conf / "experiment" / "broken.yaml").write_text(f"{text}\n{line}\n")
    monkeypatch.setenv("CROWDEXP_CONF", str(conf))
    with pytest.raises(ConfigError) as e:
        load_preset("broken")
    assert "\n" not in str(e.value) and named in str(e.value) and "preset broken" in str(e.value)
    if "unknown" in named:
        assert "ship_policies" in str(e.value)  # the allowed keys are listed
    elif named.startswith(("tuned", "ship")):
        assert "allowed values: true, false" in str(e.value)


def test_the_ring_preset_trains_the_main_jobs_choices_in_the_ring_and_ships_them(tmp_path):
    # issue 43: 3 seeds of `crowdexp train scenario=ring` (the main job's choices) at 250
    # iterations, recorded in results/study_ring with their policies shipped there
    from crowdexp.compose import compose_run
    from crowdexp.runs.identity import fingerprint

    preset = load_preset("ring")
    assert preset["ship_policies"] is True and preset["results"] == "results/study_ring"
    runs = runs_of("ring", out_root=str(tmp_path))
    assert [r.name for r in runs] == ["ring/seed0", "ring/seed1", "ring/seed2"]
    plain = compose_run(["scenario=ring", "ppo.iterations=250"])
    for k, r in enumerate(runs):
        cfg = r.config()
        assert (cfg.scenario.kind, cfg.perception.kind, cfg.frame.kind, cfg.dynamics.kind) == (
            "ring", "agents", "egocentric", "polar_vel")  # fmt: skip
        assert (cfg.seed, cfg.ppo.iterations, cfg.ppo.num_envs) == (k, 250, 1)
        assert fingerprint(cfg) == fingerprint(plain)  # what a plain crowdexp train trains
