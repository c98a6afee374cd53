"""Tuned against fixed hyperparameters: the ``circle12_tuned`` preset (a sweep's best retrained
on study_circle12's cells; reference-best pairs reused, pairs without a best refused) and
``crowdexp analyze tuning`` (the tuned cells beside the fixed ones, from their tables)."""

import math
import shutil
from pathlib import Path

import numpy as np
import pandas as pd
import pytest
import torch
from omegaconf import OmegaConf
from scipy import stats

from crowdexp.analysis.runs.table import from_study
from crowdexp.analysis.study.tuning import compare, render
from crowdexp.cli import main
from crowdexp.commands.run import read_study
from crowdexp.errors import ConfigError
from crowdexp.experiments.study import expand, load_preset, runs_root
from crowdexp.runs.policies import check_shipped, load_weights, read_meta
from crowdexp.runs.rundir import load_run_config

ROOT = Path(__file__).resolve().parents[1]
FIXED = ROOT / "results" / "study_circle12"
DYNAMICS = ["cart_vel", "cart_acc", "polar_vel", "polar_acc"]
TINY = ["ppo.iterations=1", "ppo.epochs=1", "max_steps=10", "ppo.num_envs=1", "eval_episodes=1",
        "ppo.minibatch_size=512"]  # fmt: skip


def sweep_dir(root: Path, best: dict[str, bool]) -> Path:
    """A sweep directory with ``best/<dynamics>-egocentric.yaml`` for each of ``best``
    (dynamics -> is its best the reference trial)."""
    (root / "best").mkdir(parents=True)
    for dynamics, reference in best.items():
        tuned = [] if reference else ["ppo.lr=0.00042", "model.activation=relu"]
        record = {"pair": f"{dynamics}-egocentric", "trial": 0 if reference else 7,
                  "reference": reference, "reward": 1.0, "energy": 30.0,
                  "overrides": tuned}  # fmt: skip
        OmegaConf.save(OmegaConf.create(record), root / "best" / f"{dynamics}-egocentric.yaml")
    return root


def runs_of(name: str, *args: str, hparams: str, out_root: Path, grids=None):
    preset = load_preset(name)
    study = read_study(preset, name, list(args), grids=grids, hparams=hparams)
    return expand(study, out_root=runs_root(preset, str(out_root)))


# ------------------------------------------------------------------------------- the preset
def test_the_preset_trains_the_fixed_studys_egocentric_cells_with_each_pairs_best(tmp_path):
    sweep = sweep_dir(tmp_path / "sweep", dict.fromkeys(DYNAMICS, False))
    runs = runs_of("circle12_tuned", hparams=str(sweep), out_root=tmp_path)
    fixed = runs_of("study_circle12", "frame=egocentric", grids=["pairs"], hparams="reference",
                    out_root=tmp_path)  # fmt: skip
    # the same cells, names and directory layout below the preset as study_circle12's pairs
    assert [r.name for r in runs] == [r.name for r in fixed]
    assert len(runs) == 4 * 3 and runs[0].name == "pairs/cart_vel/egocentric/seed0"
    assert {r.cell for r in runs} == {r.cell for r in fixed}
    assert runs[-1].run_dir == str(tmp_path / "circle12_tuned/pairs/polar_acc/egocentric/seed2")
    for r in runs:
        cfg = r.config()
        assert (cfg.scenario.name, cfg.scenario.radius, cfg.perception.kind, cfg.frame.kind) == (
            "circle12", 6, "agents", "egocentric")  # fmt: skip
        assert cfg.ppo.iterations == 1000 and cfg.eval_episodes == 8 and cfg.threads == 1
        assert cfg.ppo.lr == 0.00042 and cfg.model.activation == "relu"  # the sweep's best
        assert r.overrides[0] == "ppo.lr=0.00042"
    # the fixed study's runs of the same cells differ in their hyperparameters only
    assert fixed[0].config().ppo.lr != runs[0].config().ppo.lr


def test_a_reference_best_cell_is_skipped_with_a_note(tmp_path, capsys):
    sweep = sweep_dir(tmp_path / "sweep", {**dict.fromkeys(DYNAMICS, False), "cart_acc": True})
    runs = runs_of("circle12_tuned", hparams=str(sweep), out_root=tmp_path)
    assert len(runs) == 9 and not any("/cart_acc/" in r.name for r in runs)
    (note,) = [line for line in capsys.readouterr().out.splitlines() if "cart_acc" in line]
    assert note.startswith("note: ") and "reference trial" in note and "not trained" in note


def test_a_pair_without_a_best_is_refused_and_an_axis_restriction_runs_the_ready_ones(
    tmp_path, capsys
):
    sweep = sweep_dir(tmp_path / "sweep", {"cart_vel": False, "cart_acc": True})
    with pytest.raises(ConfigError) as e:
        runs_of("circle12_tuned", hparams=str(sweep), out_root=tmp_path)
    message = str(e.value)
    assert "\n" not in message
    for words in ("polar_acc-egocentric", "polar_vel-egocentric", "reference hyperparameters",
                  "allowed", "dynamics=cart_vel,cart_acc"):  # fmt: skip
        assert words in message, (words, message)
    ready = runs_of("circle12_tuned", "dynamics=cart_vel,cart_acc", hparams=str(sweep),
                    out_root=tmp_path)  # fmt: skip
    assert [r.name for r in ready] == [f"pairs/cart_vel/egocentric/seed{k}" for k in range(3)]
    # on the command line: status 2, one line, nothing trained
    assert main(["run", "experiment=circle12_tuned", f"hparams={sweep}", f"out_root={tmp_path}",
                 "dry_run=true"]) == 2  # fmt: skip
    err = capsys.readouterr().err.strip()
    assert err.startswith("error:") and "\n" not in err and "polar_vel-egocentric" in err
    assert main(["run", "experiment=circle12_tuned", "hparams=reference",
                 f"out_root={tmp_path}", "dry_run=true"]) == 2  # fmt: skip
    assert "hparams=<a sweep directory" in capsys.readouterr().err


# --------------------------------------------------------------------------- the comparison
# reward, energy / bound and contacts of each cell's three seeds (success 1.0 everywhere)
FIXED_VALUES = {
    "cart_vel": ([10.0, 11.0, 12.0], [1.10, 1.12, 1.14], [30.0, 32.0, 34.0]),
    "cart_acc": ([14.0, 15.0, 16.0], [1.05, 1.06, 1.07], [20.0, 21.0, 22.0]),
    "polar_vel": ([5.0, 6.0, 7.0], [1.08, 1.09, 1.10], [10.0, 11.0, 12.0]),
    "polar_acc": ([1.0, 2.0, 3.0], [1.20, 1.22, 1.24], [40.0, 41.0, 42.0]),
}
TUNED_VALUES = {  # cart_acc: its best is the reference trial; polar_acc: no best file yet
    "cart_vel": ([20.0, 21.0, 22.0], [1.11, 1.13, 1.15], [30.0, 31.0, 35.0]),
    "polar_vel": ([5.5, 6.5, 7.5], [1.08, 1.09, 1.10], [9.0, 11.0, 13.0]),
}
MOVING = "pairs/polar_vel/egocentric/seed2"  # the one tuned run whose curve still climbs


def write_study(root: Path, values: dict, moving: str = "", detour: float = 0.0) -> Path:
    """``final.csv`` and ``curves.parquet`` of a study of egocentric pairs cells, 3 seeds each:
    20 iterations per curve, flat with alternating noise (converged), or a straight climb for
    the run ``moving``; seed k walks 12 + 0.1 k + ``detour`` m in 9 + 0.1 k + ``detour`` s."""
    rows, curves = [], []
    for dynamics, (reward, efficiency, contacts) in values.items():
        for seed in range(3):
            run = f"pairs/{dynamics}/egocentric/seed{seed}"
            row = {"run": run, "grid": "pairs", "scenario": "circle12", "perception": "agents",
                   "frame": "egocentric", "dynamics": dynamics, "reward.c_c": 0.05,
                   "reward.c_e": 1.0, "seed": seed, "iterations": 20, "train_time_s": 1.0,
                   "train_cpu_s": 1.0}  # fmt: skip
            for mode in ("mean_action", "sampled"):
                row.update({f"{mode}.reward": reward[seed], f"{mode}.efficiency": efficiency[seed],
                            f"{mode}.success_rate": 1.0,
                            f"{mode}.contacts_per_agent": contacts[seed],
                            f"{mode}.energy": 40.0 * efficiency[seed],
                            f"{mode}.mean_speed": 1.2,
                            f"{mode}.path_length": 12.0 + 0.1 * seed + detour,
                            f"{mode}.time_to_goal": 9.0 + 0.1 * seed + detour})  # fmt: skip
            rows.append(row)
            it = np.arange(20)
            wiggle = np.where(it % 2 == 0, 0.1, -0.1)
            trend = it * 1.0 if run == moving else wiggle
            curve = {
                "run": run,
                "iteration": it,
                "reward": trend,
                "energy": 40.0 + trend,
                "efficiency": 1.1,
                "success_rate": 1.0,
                "contacts_per_agent": 1.0,
            }
            curves.append(pd.DataFrame(curve))
    root.mkdir(parents=True)
    pd.DataFrame(rows).to_csv(root / "final.csv", index=False)
    pd.concat(curves, ignore_index=True).to_parquet(root / "curves.parquet", index=False)
    return root


@pytest.fixture
def comparison(tmp_path):
    fixed = write_study(tmp_path / "fixed", FIXED_VALUES)
    tuned = write_study(tmp_path / "tuned", TUNED_VALUES, moving=MOVING, detour=0.5)
    c = compare(("fixed", *from_study(fixed)), ("tuned", *from_study(tuned)),
                best={"cart_vel-egocentric", "cart_acc-egocentric", "polar_vel-egocentric"},
                reference={"cart_acc-egocentric"}, sweep="the/sweep")  # fmt: skip
    return c, c.table.set_index(["dynamics", "metric"])


def test_cells_are_compared_by_hand_worked_means_and_welch(comparison, tmp_path):
    c, t = comparison
    assert list(c.table["dynamics"].drop_duplicates()) == DYNAMICS  # the registry's order
    r = t.loc[("cart_vel", "reward")]
    assert r["status"] == "tuned" and (r["fixed_n"], r["tuned_n"]) == (3, 3)
    assert r["fixed_mean"] == pytest.approx(11.0) and r["tuned_mean"] == pytest.approx(21.0)
    assert r["fixed_se"] == pytest.approx(1 / math.sqrt(3)) == r["tuned_se"]
    assert r["difference"] == pytest.approx(10.0) and r["se"] == pytest.approx(math.sqrt(2 / 3))
    # Welch by hand: t = 10 / sqrt(2/3), df = (2/3)^2 / (2 (1/3)^2 / 2) = 4; and scipy's
    assert r["p"] == pytest.approx(2 * stats.t.sf(10 / math.sqrt(2 / 3), 4))
    assert r["p"] == pytest.approx(stats.ttest_ind([20, 21, 22], [10, 11, 12],
                                                   equal_var=False).pvalue)  # fmt: skip
    assert t.loc[("cart_vel", "efficiency"), "p"] > 0.05  # +0.01 against a 0.02 spread
    assert t.loc[("cart_vel", "success_rate"), "note"] == "no spread"
    # how the crowd walks: 0.5 m (s) longer on spreads of 0.1, t = 0.5 / sqrt(0.02/3), df = 4
    for m in ("path_length", "time_to_goal"):
        walk = t.loc[("polar_vel", m)]
        assert walk["difference"] == pytest.approx(0.5)
        assert walk["p"] == pytest.approx(2 * stats.t.sf(0.5 / math.sqrt(0.02 / 3), 4))
    # the reference-best cell: its fixed runs stand as its tuned runs, untested
    ref = t.loc[("cart_acc", "reward")]
    assert ref["status"] == "reference" and ref["tuned_n"] == 3
    assert ref["tuned_mean"] == ref["fixed_mean"] == pytest.approx(15.0)
    assert math.isnan(ref["p"]) and "same runs" in ref["note"]
    missing = t.loc[("polar_acc", "reward")]
    assert missing["status"] == "no best yet" and missing["tuned_n"] == 0
    assert math.isnan(missing["tuned_mean"])
    # convergence against each run's own noise: the climbing run is still moving
    assert t.loc[("polar_vel", "reward"), "tuned_converged_own"] == "2/3"
    assert t.loc[("polar_vel", "reward"), "fixed_converged_own"] == "3/3"
    assert t.loc[("polar_acc", "reward"), "tuned_converged_own"] == "-"
    # a fixed study without pairs cells in the frame asked for: one line
    fixed = write_study(tmp_path / "fixed2", FIXED_VALUES)
    with pytest.raises(ConfigError, match="no runs of a pairs grid in frame=absolute"):
        compare(("fixed", *from_study(fixed)), ("tuned", pd.DataFrame(), pd.DataFrame()),
                best=set(), reference=set(), frame="absolute")  # fmt: skip


def test_a_ranking_that_flips_with_tuning_is_said_and_one_that_holds_too(comparison):
    c, _ = comparison
    ranks = {(r["side"], r["metric"]): r for r in c.rankings}
    assert ranks[("fixed", "reward")]["order"] == ["cart_acc", "cart_vel", "polar_vel",
                                                   "polar_acc"]  # fmt: skip
    assert ranks[("tuned", "reward")]["order"] == ["cart_vel", "cart_acc", "polar_vel"]
    assert ranks[("tuned", "efficiency")]["order"] == ["cart_acc", "polar_vel", "cart_vel"]
    text = render(c)
    summary = text.split("## Summary", 1)[1].split("\n## ", 1)[0]
    by_reward = next(s for s in summary.splitlines() if s.startswith("- By reward"))
    # the swapped pair, cart_acc [14, 15, 16] against cart_vel [10, 11, 12] fixed (t = 4 /
    # sqrt(2/3), df = 4) and against the tuned cart_vel [20, 21, 22] (t = 6 / sqrt(2/3))
    p_fixed, p_tuned = (2 * stats.t.sf(d / math.sqrt(2 / 3), 4) for d in (4.0, 6.0))
    assert f"{p_fixed:.2g}" == "0.008" and f"{p_tuned:.2g}" == "0.0018"
    assert "Tuning changed the order (cart_acc > cart_vel > polar_vel → cart_vel > cart_acc > " \
           "polar_vel), beyond noise (cart_acc against cart_vel: p = 0.008 fixed, p = 0.0018 " \
           "tuned); the top is cart_vel with tuning, cart_acc without" in by_reward  # fmt: skip
    assert "3 dynamics both rank" in by_reward
    by_energy = next(s for s in summary.splitlines() if s.startswith("- By energy / bound"))
    assert "Tuning did not change the order" in by_energy
    answers = next(s for s in summary.splitlines() if s.startswith("- Tuning changed:"))
    assert "the ranking by reward" in answers.split("It did not")[0]
    assert "; reward of cart_vel; path length [m] of cart_vel, polar_vel; time to goal [s] of " \
           "cart_vel, polar_vel." in answers.split("It did not")[0]  # fmt: skip
    kept = answers.split("It did not")[1]
    assert (
        "the ranking by energy / bound" in kept and "energy / bound of cart_vel, polar_vel" in kept
    )
    assert "every answer of cart_acc (best = the reference trial)" in kept
    assert "Not answered yet: polar_acc" in answers
    assert "no best file yet in the/sweep: polar_acc. polar_acc is missing from tuned" in summary
    assert "cart_acc: its best is the reference trial" in summary
    assert "polar_vel 3/3 fixed, 2/3 tuned" in summary


def test_an_order_that_moves_within_noise_on_both_sides_is_not_a_changed_answer(tmp_path):
    # cart_acc 1 ahead of cart_vel without tuning, cart_vel 1 ahead with: each side's two cells
    # [m - 2, m, m + 2], so t = 1 / sqrt(8/3) with df = 4 on both sides
    fixed = write_study(tmp_path / "fixed", {
        "cart_vel": ([10.0, 12.0, 14.0], [1.10, 1.12, 1.14], [30.0, 32.0, 34.0]),
        "cart_acc": ([11.0, 13.0, 15.0], [1.05, 1.06, 1.07], [20.0, 21.0, 22.0])})  # fmt: skip
    tuned = write_study(tmp_path / "tuned", {
        "cart_vel": ([12.0, 14.0, 16.0], [1.10, 1.12, 1.14], [30.0, 32.0, 34.0]),
        "cart_acc": ([11.0, 13.0, 15.0], [1.05, 1.06, 1.07], [20.0, 21.0, 22.0])})  # fmt: skip
    c = compare(("fixed", *from_study(fixed)), ("tuned", *from_study(tuned)),
                best={"cart_vel-egocentric", "cart_acc-egocentric"}, reference=set())  # fmt: skip
    swaps = next(r for r in c.rankings if (r["side"], r["metric"]) == ("tuned", "reward"))["swaps"]
    p = 2 * stats.t.sf(1 / math.sqrt(8 / 3), 4)
    assert [(s["first"], s["second"]) for s in swaps] == [("cart_acc", "cart_vel")]
    assert swaps[0]["p_fixed"] == pytest.approx(p) and swaps[0]["p_tuned"] == pytest.approx(p)
    summary = render(c).split("## Summary", 1)[1].split("\n## ", 1)[0]
    by_reward = next(s for s in summary.splitlines() if s.startswith("- By reward"))
    assert (f"Tuning changed the order (cart_acc > cart_vel → cart_vel > cart_acc), but within "
            f"noise: no swapped pair differs beyond noise on either side (cart_acc against "
            f"cart_vel: p = {p:.2g} fixed, p = {p:.2g} tuned)") in by_reward  # fmt: skip
    answers = next(s for s in summary.splitlines() if s.startswith("- Tuning changed:"))
    changed, kept = answers.split("It did not")
    assert "ranking" not in changed and "nothing beyond noise" in changed
    assert "the ranking by reward (its order moved, within noise)" in kept
    assert "the ranking by energy / bound;" in kept  # the same order on both sides


def test_analyze_tuning_writes_its_files_and_refuses_bad_input_in_one_line(tmp_path, capsys):
    fixed = write_study(tmp_path / "fixed", FIXED_VALUES)
    sweep = sweep_dir(tmp_path / "sweep", {"cart_vel": False, "cart_acc": True})
    args = ["analyze", "tuning", f"fixed={fixed}", f"tuned={tmp_path / 'none yet'}",
            f"hparams={sweep}", f"out={tmp_path / 'out'}"]  # fmt: skip
    assert main(args) == 0  # no tuned runs yet: every pair said to be missing, nothing fails
    assert "no tuned runs yet" in capsys.readouterr().out
    text = (tmp_path / "out" / "findings.md").read_text()
    assert "cart_vel: not compared (not trained yet)" in text
    assert "cart_acc: its best is the reference trial" in text
    assert "Too few dynamics ranked on both sides (1)" in text
    assert "Not answered yet: cart_vel, polar_vel, polar_acc" in text
    assert (tmp_path / "out" / "tuning.png").stat().st_size > 0
    (tmp_path / "a file").write_text("x")
    bad = [
        (["frame=polar"], ["frame", "absolute", "relative", "egocentric"]),
        ([f"fixed={tmp_path / 'nowhere'}"], ["fixed=", "final.csv", "allowed"]),
        ([f"hparams={tmp_path / 'nowhere'}"], ["hparams=", "best/", "allowed"]),
        ([f"tuned={tmp_path / 'a file'}"], ["tuned=", "allowed"]),
        (["metric=reward"], ["metric"]),
    ]
    for extra, words in bad:
        assert main([*args, *extra]) == 2, extra
        err = capsys.readouterr().err.strip()
        assert err.startswith("error:") and "\n" not in err and "Traceback" not in err
        for w in words:
            assert w in err, (w, err)


def test_the_preset_end_to_end_on_a_tiny_budget_then_the_comparison(tmp_path, capsys):
    sweep = sweep_dir(tmp_path / "sweep", {"cart_vel": False, "cart_acc": True})
    results, out = tmp_path / "results", tmp_path / "out"
    args = ["run", "experiment=circle12_tuned", f"hparams={sweep}", "dynamics=cart_vel,cart_acc",
            f"results={results}", f"out_root={out}", "seeds=2", "n_jobs=1", *TINY]  # fmt: skip
    assert main(args) == 0
    printed = capsys.readouterr().out
    assert "reference trial" in printed and "2/2 runs recorded" in printed
    final = pd.read_csv(results / "final.csv")
    assert sorted(final["run"]) == ["pairs/cart_vel/egocentric/seed0",
                                    "pairs/cart_vel/egocentric/seed1"]  # fmt: skip
    # every finished run's policy is shipped beside the tables (ship_policies: true), and is
    # the run's own network: its evaluation from the shipped files is the run's own
    policies = results / "policies"
    assert sorted(p.name for p in policies.iterdir()) == [
        "pairs-cart_vel-egocentric-seed0",
        "pairs-cart_vel-egocentric-seed1",
    ]
    assert printed.count("shipped pairs/cart_vel/egocentric/seed") == 2
    for seed in (0, 1):
        shipped = policies / f"pairs-cart_vel-egocentric-seed{seed}"
        check_shipped(shipped)
        run_dir = out / "circle12_tuned" / "pairs" / "cart_vel" / "egocentric" / f"seed{seed}"
        assert read_meta(shipped)["source"]["seed"] == seed
        assert (load_weights(shipped)["log_std"]
                == torch.load(run_dir / "checkpoint.pt", weights_only=False)["model"]["log_std"]
                ).all()  # fmt: skip
        assert load_run_config(shipped).ppo.lr == pytest.approx(0.00042)  # the pair's best
    assert main(["evaluate", str(policies / "pairs-cart_vel-egocentric-seed0"), "episodes=1"]) == 0
    # a rerun ships nothing again; a fresh machine (no outputs/) keeps the committed policies
    stamp = {p: p.stat().st_mtime_ns for p in policies.rglob("*")}
    capsys.readouterr()
    assert main(args) == 0
    shutil.rmtree(out)
    assert main(args) == 0
    assert "shipped" not in capsys.readouterr().out
    assert {p: p.stat().st_mtime_ns for p in policies.rglob("*")} == stamp
    figs = tmp_path / "figs"
    assert main(["analyze", "tuning", f"fixed={FIXED}", f"tuned={results}", f"hparams={sweep}",
                 f"out={figs}"]) == 0  # fmt: skip
    table = pd.read_csv(figs / "comparison.csv").drop_duplicates("dynamics").set_index("dynamics")
    assert table["status"].to_dict() == {"cart_vel": "tuned", "cart_acc": "reference",
                                         "polar_vel": "no best yet",
                                         "polar_acc": "no best yet"}  # fmt: skip
    assert table.loc["cart_vel", "tuned_n"] == 2 and table.loc["cart_acc", "tuned_n"] == 3
    pairwise = pd.read_csv(figs / "pairwise.csv")  # every two dynamics of a side, per criterion
    assert len(pairwise[pairwise["side"] == "fixed"]) == 2 * 6  # 4 dynamics: 6 pairs
    assert set(pairwise.loc[pairwise["side"] == "tuned", "ahead"]) <= {"cart_vel", "cart_acc"}
    text = (figs / "findings.md").read_text()
    assert "polar_vel, polar_acc are missing from results" in text
    assert (figs / "tuning.png").stat().st_size > 0


def test_every_two_dynamics_are_tested_and_the_gaps_tuning_moved_are_named(tmp_path):
    # each cell [m - 1, m, m + 1]: two cells d apart give t = d / sqrt(2/3) with df = 4, so
    # d = 1 is within noise (p = 0.29) and d >= 3 beyond it (p <= 0.021)
    def cells(means: dict) -> dict:
        return {d: ([m - 1.0, m, m + 1.0],
                    [1.05, 1.06, 1.07] if d == "cart_vel" else [1.10, 1.11, 1.12],
                    [1.0, 2.0, 3.0]) for d, m in means.items()}  # fmt: skip

    fixed = write_study(
        tmp_path / "fixed",
        cells({"cart_vel": 11.0, "cart_acc": 15.0, "polar_vel": 14.0, "polar_acc": 20.0}),
    )
    tuned = write_study(
        tmp_path / "tuned",
        cells({"cart_vel": 14.0, "cart_acc": 15.0, "polar_vel": 19.0, "polar_acc": 5.0}),
    )
    c = compare(("fixed", *from_study(fixed)), ("tuned", *from_study(tuned)),
                best={f"{d}-egocentric" for d in DYNAMICS}, reference=set())  # fmt: skip
    p_of = {d: 2 * stats.t.sf(d / math.sqrt(2 / 3), 4) for d in (1, 4)}
    assert p_of[1] > 0.05 > p_of[4]
    gaps = {(r["side"], r["metric"]): r["gaps"] for r in c.rankings}
    fixed_reward = {(g["ahead"], g["behind"]): g for g in gaps[("fixed", "reward")]}
    assert list(fixed_reward) == [
        ("polar_acc", "cart_acc"),
        ("polar_acc", "polar_vel"),
        ("polar_acc", "cart_vel"),
        ("cart_acc", "polar_vel"),
        ("cart_acc", "cart_vel"),
        ("polar_vel", "cart_vel"),
    ]
    g = fixed_reward[("cart_acc", "cart_vel")]
    assert (g["ahead_mean"], g["behind_mean"]) == (pytest.approx(15.0), pytest.approx(11.0))
    assert g["lead"] == pytest.approx(4.0) and g["se"] == pytest.approx(math.sqrt(2 / 3))
    assert g["p"] == pytest.approx(p_of[4])
    assert fixed_reward[("cart_acc", "polar_vel")]["p"] == pytest.approx(p_of[1])
    # energy / bound is better low: cart_vel leads every other cell by +0.05
    energy = gaps[("tuned", "efficiency")]
    assert [(g["ahead"], g["behind"]) for g in energy][:3] == [
        ("cart_vel", d) for d in ("cart_acc", "polar_vel", "polar_acc")
    ]
    assert all(g["lead"] == pytest.approx(0.05) for g in energy[:3])
    summary = render(c).split("## Summary", 1)[1].split("\n## ", 1)[0]
    by_reward = next(s for s in summary.splitlines()
                     if s.startswith("- Every two dynamics by reward"))  # fmt: skip
    # cart_acc over cart_vel: d 4 -> 1 (removed); polar_vel over cart_acc: 1 behind -> 4 ahead
    # (brought, named as it points with tuning); polar_vel over cart_vel: 3 -> 5 (kept);
    # polar_acc: first by 5, 6 and 9 without tuning, last by 10, 14 and 9 with (reversed)
    assert by_reward.endswith(
        "Of these gaps tuning removed cart_acc over cart_vel; brought polar_vel over cart_acc; "
        "kept polar_vel over cart_vel; reversed polar_acc over cart_acc, polar_acc over polar_vel "
        "and polar_acc over cart_vel.")  # fmt: skip
    assert f"cart_acc ahead of cart_vel (p = {p_of[4]:.2g})" in by_reward.split("tuned:")[0]
    by_energy = next(s for s in summary.splitlines()
                     if s.startswith("- Every two dynamics by energy / bound"))  # fmt: skip
    assert "Of these gaps tuning kept cart_vel over cart_acc, cart_vel over polar_vel and " \
           "cart_vel over polar_acc." in by_energy  # fmt: skip
    table = render(c).split("## Every two dynamics", 1)[1]
    assert f"| reward | fixed | cart_acc | cart_vel | 4 ± 0.82 | {p_of[4]:.2g} | yes |" in table
    assert f"| reward | fixed | cart_acc | polar_vel | 1 ± 0.82 | {p_of[1]:.2g} | no |" in table
