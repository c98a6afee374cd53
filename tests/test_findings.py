"""The study analysis on small synthetic tables with hand-worked numbers: a known slope, a known
Welch and a known paired test, distinct runs counted once, convergence marks, cells of one run,
two studies matched by their choices; and the committed study_small findings as generated."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pandas as pd
import pytest
from scipy import stats

from crowdexp.analysis.runs.final_values import MODES
from crowdexp.analysis.study import cells as sc
from crowdexp.analysis.study.contrasts import paired, welch
from crowdexp.analysis.study.convergence import run_convergence, tail_trend
from crowdexp.analysis.study.findings import analyse, render, summary_lines
from crowdexp.cli import main

ROOT = Path(__file__).resolve().parents[1]
# the evaluation columns of the committed final.csv files (their writer had no tail.* columns)
METRICS = ("reward", "energy", "efficiency", "success_rate", "contacts_per_agent", "time_to_goal",
           "energy_lower_bound", "mean_speed")  # fmt: skip
BASE = {"scenario": "circle12", "perception": "agents", "frame": "egocentric",
        "dynamics": "polar_vel", "reward.c_c": 0.05, "reward.c_e": 1.0}  # fmt: skip


def row(run: str, grid: str, seed: int, eff: float = 1.1, reward: float = -10.0,
        success: float = 1.0, sampled_eff: float | None = None, **choices) -> dict:  # fmt: skip
    r = {"run": run, "grid": grid, **BASE, **choices, "seed": seed, "iterations": 20,
         "train_time_s": 1.0, "train_cpu_s": 1.0}  # fmt: skip
    for mode in MODES:
        for m in METRICS:
            r[f"{mode}.{m}"] = 1.0
        r[f"{mode}.efficiency"] = (
            eff if mode == "mean_action" or sampled_eff is None else sampled_eff
        )
        r[f"{mode}.reward"] = reward
        r[f"{mode}.success_rate"] = success
    return r


def curve(run: str, slope: float = 0.0, n: int = 20, level: float = 0.0) -> pd.DataFrame:
    it = np.arange(n)
    wiggle = 0.01 * np.where(it % 2 == 0, 1.0, -1.0)  # flat curves have a little noise
    return pd.DataFrame({"run": run, "iteration": it, "reward": level + slope * it + wiggle,
                         "energy": 50.0 + wiggle, "efficiency": 1.0, "success_rate": 1.0,
                         "contacts_per_agent": 0.0})  # fmt: skip


def write_study(root: Path, rows: list[dict], curves: list[pd.DataFrame]) -> Path:
    root.mkdir(parents=True)
    pd.DataFrame(rows).to_csv(root / "final.csv", index=False)
    pd.concat(curves, ignore_index=True).to_parquet(root / "curves.parquet", index=False)
    return root


# ------------------------------------------------------------------------------- the tests
def test_tail_trend_of_a_straight_line():
    # y = 3 i over 20 iterations: the tail is the last max(ceil(0.2 * 20), 5) = 5 points;
    # slope 3, drift 3 * 5 = 15; tenths of 2: mean(54, 57) - mean(48, 51) = 6
    it = np.arange(20)
    t = tail_trend(it, 3.0 * it)
    assert t["slope"] == pytest.approx(3.0)
    assert t["drift"] == pytest.approx(15.0)
    assert t["step"] == pytest.approx(6.0)
    assert t["tail_mean"] == pytest.approx(3.0 * 17)  # mean of 15..19 times 3
    assert t["noise"] == pytest.approx(0.0, abs=1e-9)


def test_welch_hand_worked():
    # a = 1, 2, 3 (mean 2, var 1); b = 4, 6, 8 (mean 6, var 4)
    r = welch([1, 2, 3], [4, 6, 8])
    se = math.sqrt(1 / 3 + 4 / 3)
    df = (5 / 3) ** 2 / ((1 / 3) ** 2 / 2 + (4 / 3) ** 2 / 2)  # = 50 / 17
    assert r["difference"] == 4.0 and r["se"] == pytest.approx(se)
    assert r["t"] == pytest.approx(4 / se) and r["df"] == pytest.approx(50 / 17)
    assert df == pytest.approx(50 / 17)
    assert r["p"] == pytest.approx(2 * stats.t.sf(4 / se, 50 / 17))
    assert r["d"] == pytest.approx(4 / math.sqrt(2.5))
    one = welch([1.0], [2.0, 3.0])  # a group of one run: the difference, no test
    assert one["difference"] == 1.5 and math.isnan(one["p"]) and one["note"] == "n = 1: no spread"
    flat = welch([1.0, 1.0], [1.0, 1.0])
    assert flat["se"] == 0.0 and math.isnan(flat["p"]) and flat["note"] == "no spread"


def test_paired_hand_worked():
    # differences 1, 2, 0, 3: mean 1.5, sd sqrt(5/3), se sd / 2, t = 1.5 / se, 3 dof
    r = paired([1, 2, 3, 4], [2, 4, 3, 7])
    sd = math.sqrt(5 / 3)
    assert r["n"] == 4 and r["difference"] == pytest.approx(1.5)
    assert r["se"] == pytest.approx(sd / 2) and r["t"] == pytest.approx(3 / sd)
    assert r["p"] == pytest.approx(2 * stats.t.sf(3 / sd, 3))
    assert r["d"] == pytest.approx(1.5 / sd) and r["b_lower"] == 0


def test_convergence_against_the_seed_spread():
    runs = pd.DataFrame([row("a/seed0", "g", 0), row("a/seed1", "g", 1), row("b/seed0", "g", 0,
                         frame="absolute")])  # fmt: skip
    curves = pd.concat([curve("a/seed0"), curve("a/seed1", slope=1.0), curve("b/seed0")])
    t = run_convergence(curves, runs, sc.CELL).set_index("run")
    # the cell's tail means: 0 +- noise and mean(15..19) = 17: tolerance = their std = ~12.02
    assert t.loc["a/seed0", "reward.tolerance"] == pytest.approx(17 / math.sqrt(2), abs=0.02)
    # seed1 drifts 1 x 5 = 5 < 12: not moving despite a significant slope
    assert t.loc["a/seed1", "reward.slope_p"] < 0.05 and not t.loc["a/seed1", "reward.moving"]
    # b is alone: its own noise (0.01-ish) is the tolerance; flat, so converged
    assert t.loc["b/seed0", "reward.tolerance_from"] == "own noise (n = 1)"
    assert t["converged"].all()
    # two seeds rising together: drift 5 against a spread of 0 -> moving, not converged
    curves = pd.concat([curve("a/seed0", slope=1.0), curve("a/seed1", slope=1.0, level=0.5),
                        curve("b/seed0")])  # fmt: skip
    t = run_convergence(curves, runs, sc.CELL).set_index("run")
    assert not t.loc["a/seed0", "converged"] and not t.loc["a/seed1", "converged"]
    assert t.loc["b/seed0", "converged"]
    # a curve too short to test: converged is missing, not False
    t = run_convergence(curve("a/seed0", n=3), runs, sc.CELL).set_index("run")
    assert t["converged"].isna().all()


def _shared_study():
    """pairs: 2 frames x 2 seeds; collision: c_c 0 and the pairs' egocentric cell (shared)."""
    rows, curves = [], []
    for seed in (0, 1):
        rows.append(row(f"pairs/polar_vel/egocentric/seed{seed}", "pairs", seed, eff=1.0 + seed,
                        reward=-5.0, sampled_eff=1.5 + seed))  # fmt: skip
        rows.append(row(f"pairs/polar_vel/absolute/seed{seed}", "pairs", seed, eff=2.0 + seed,
                        reward=-20.0, sampled_eff=2.0 + seed, frame="absolute"))  # fmt: skip
        rows.append(row(f"collision/reward.c_c=0.05/seed{seed}", "collision", seed,
                        eff=1.0 + seed, reward=-5.0, sampled_eff=1.5 + seed))  # fmt: skip
        rows.append(row(f"collision/reward.c_c=0/seed{seed}", "collision", seed, eff=1.2,
                        reward=-1.0, sampled_eff=1.2, **{"reward.c_c": 0.0}))  # fmt: skip
    for r in rows:
        rising = r["run"].startswith("pairs/polar_vel/egocentric")
        curves.append(curve(r["run"], slope=1.0 if rising else 0.0, level=r["seed"] * 0.1))
    return pd.DataFrame(rows), pd.concat(curves, ignore_index=True)


def test_distinct_runs_paired_once_and_rankings_flag_unconverged_cells():
    final, curves = _shared_study()
    a = analyse("synthetic", final, curves)
    assert len(a.final) == 8 and len(a.runs) == 6  # the shared cell is one pair of runs
    mvs = a.mean_vs_sampling.set_index(["runs", "metric"])
    every = mvs.loc[("every distinct run", "efficiency")]
    # differences: 0.5, 0.5 (shared egocentric, once each), 0, 0, 0, 0
    assert every["n"] == 6 and every["difference"] == pytest.approx(1 / 6)
    diff = [0.5, 0.5, 0, 0, 0, 0]  # t = mean / (sd / sqrt(6)), 5 dof
    t = (1 / 6) / (np.std(diff, ddof=1) / math.sqrt(6))
    assert every["p"] == pytest.approx(2 * stats.t.sf(t, 5))
    pairs = next(g for g in a.grids if g.name == "pairs")
    assert pairs.labels == ["dynamics", "frame"]
    energy = next(r for r in pairs.rankings if r["metric"] == "efficiency")
    # egocentric 1.0, 2.0 against absolute 2.0, 3.0: difference 1, se sqrt(0.5/2 + 0.5/2),
    # t = sqrt(2), Welch dof = 0.5^2 / (2 * 0.25^2) = 2
    assert energy["best"] == "polar_vel/egocentric" and energy["second"] == "polar_vel/absolute"
    assert energy["difference"] == pytest.approx(1.0) and energy["se"] == pytest.approx(0.5**0.5)
    assert energy["p"] == pytest.approx(2 * stats.t.sf(2**0.5, 2))
    # both egocentric seeds rise together (drift 5 against a spread of 0.1): not converged
    assert energy["best_converged"] == "no (2/2)" and energy["rests_on_unconverged"]
    text = render(a)
    assert "This ranking rests on cells not shown to have converged: polar_vel/egocentric" in text
    assert "**yes**" in text  # the rankings table says so too
    # the collision grid ranks by energy, not by reward across different c_c
    collision = next(g for g in a.grids if g.name == "collision")
    reward = next(r for r in collision.rankings if r["metric"] == "reward")
    assert reward["best"] is None and "do not compare" in reward["note"]
    # every summary sentence names its rows
    assert all("[" in line for line in summary_lines(text)[1:])


def test_seed_to_seed_table_hand_worked():
    # egocentric: seeds listed 2, 0, 1 with energy / bound 1.25, 1.10, 1.30 -> in seed order
    # 1.10 / 1.30 / 1.25, spread 0.2; absolute: 1.5, 1.6 -> 0.1; relative: one run, no row;
    # c_c = 0 (egocentric): 1.0, 1.05 -> 0.05 but reward -1, -4 under other coefficients
    rows = [
        row("pairs/polar_vel/egocentric/seed2", "pairs", 2, eff=1.25, reward=-6.0, success=0.5),
        row("pairs/polar_vel/egocentric/seed0", "pairs", 0, eff=1.10, reward=-5.0),
        row("pairs/polar_vel/egocentric/seed1", "pairs", 1, eff=1.30, reward=-8.0),
        row("pairs/polar_vel/absolute/seed0", "pairs", 0, eff=1.5, reward=-9.0, frame="absolute"),
        row("pairs/polar_vel/absolute/seed1", "pairs", 1, eff=1.6, reward=-9.5, frame="absolute"),
        row("pairs/polar_vel/relative/seed0", "pairs", 0, eff=9.0, reward=-90.0, frame="relative"),
        row("collision/reward.c_c=0/seed0", "collision", 0, eff=1.0, reward=-1.0,
            **{"reward.c_c": 0.0}),
        row("collision/reward.c_c=0/seed1", "collision", 1, eff=1.05, reward=-40.0,
            **{"reward.c_c": 0.0}),
    ]  # fmt: skip
    a = analyse("synthetic", pd.DataFrame(rows), pd.concat([curve(r["run"]) for r in rows]))
    t = a.seeds.set_index(["frame", "reward.c_c"])
    assert len(t) == 3 and ("relative", 0.05) not in t.index  # a cell of one run has no row
    ego = t.loc[("egocentric", 0.05)]
    assert ego["seeds"] == "0 1 2" and ego["efficiency.values"] == [1.10, 1.30, 1.25]
    assert ego["efficiency.spread"] == pytest.approx(0.2)
    assert ego["reward.values"] == [-5.0, -8.0, -6.0] and ego["reward.spread"] == 3.0
    assert ego["success_rate.spread"] == 0.5
    assert t.loc[("absolute", 0.05), "efficiency.spread"] == pytest.approx(0.1)
    text = render(a)
    section = text.split("## Seed to seed", 1)[1].split("\n## ", 1)[0]
    assert "| 0, 1, 2 | 1.1 / 1.3 / 1.25 (0.2) | -5 / -8 / -6 (3) | 1 / 1 / 0.5 (0.5) |" in section
    sentence = next(s for s in summary_lines(text) if s.startswith("- Seed to seed"))
    # energy spreads 0.2, 0.1, 0.05: 0.05-0.2, median 0.1; reward only where c_c = 0.05, c_e = 1
    # (2 cells: 3 and 0.5), not the c_c = 0 cell's 39; success 0.5, 0, 0
    assert "the 3 cells with two or more runs" in sentence
    assert "energy / bound by 0.05-0.2 (median 0.1)" in sentence
    assert "reward (the 2 cells with reward.c_c=0.05, reward.c_e=1) by 0.5-3 (median 1.8)" in (
        sentence
    )
    assert "success by 0-0.5 (median 0)" in sentence
    # contacts are 1.0 in every run: spread 0 everywhere, so no widest cell for them
    ego_id = a.seeds.loc[(a.seeds["frame"] == "egocentric") & (a.seeds["reward.c_c"] == 0.05), "id"]
    assert sentence.endswith(
        "contacts / agent by 0-0 (median 0); the widest: "
        f"egocentric/0.05 [{ego_id.iloc[0]}] in energy / bound and reward and success."
    )


def test_seed_spreads_of_two_studies_over_the_seeds_both_ran():
    # agents: seeds 0, 1, 2 here (1.0, 1.1, 1.5), 0, 1 there (1.0, 1.3): over seeds 0 and 1 the
    # spreads are 0.1 and 0.3 (seed 2 is not compared); rays: one common seed, no row
    def study(cells):
        rows = [row(f"perception/{p}/seed{k}", "perception", k, eff=e, perception=p)
                for p, effs in cells.items() for k, e in effs.items()]  # fmt: skip
        return pd.DataFrame(rows), pd.concat([curve(r["run"]) for r in rows])

    full = study({"agents": {0: 1.0, 1: 1.1, 2: 1.5}, "rays": {0: 1.2, 1: 1.25}})
    small = study({"agents": {0: 1.0, 1: 1.3}, "rays": {0: 1.2}, "hybrid": {0: 1.0, 1: 2.0}})
    a = analyse("full", *full, other=("small", *small))
    t = a.compared_seeds
    assert list(t["perception"]) == ["agents"] and t["seeds"].iloc[0] == "0 1"
    assert t["spread"].iloc[0] == pytest.approx(0.1)
    assert t["spread.compared"].iloc[0] == pytest.approx(0.3)
    sentence = next(s for s in summary_lines(render(a)) if "matched cells, energy" in s)
    assert sentence == (
        "- Seed to seed, matched cells, energy / bound over the seeds both studies ran: in the 1 "
        "cell with two or more, a cell's seeds differ by 0.1-0.1 (median 0.1) in full and by "
        "0.3-0.3 (median 0.3) in small; less in full in 1 of the 1 [X3]."
    )


def test_one_run_cells_and_a_comparison_matched_by_choices(tmp_path, capsys):
    # a study with one run per cell (no spread) beside another whose grids are named otherwise
    full = write_study(tmp_path / "full", [
        row("pairs/polar_vel/egocentric/seed0", "pairs", 0, eff=1.05, reward=2.0),
        row("perception/rays/seed0", "perception", 0, eff=1.3, reward=-8.0, perception="rays"),
    ], [curve("pairs/polar_vel/egocentric/seed0"), curve("perception/rays/seed0")])  # fmt: skip
    small = write_study(
        tmp_path / "small",
        [
            row("perception/circle12/agents/seed0", "perception", 0, eff=1.2, reward=-3.0),
            row("perception/circle12/agents/seed1", "perception", 1, eff=1.4, reward=-5.0),
            row("perception/circle12/rays/seed0", "perception", 0, eff=1.1, perception="rays"),
            row("perception/circle12/hybrid/seed0", "perception", 0, perception="hybrid"),
        ],
        [
            curve(r)
            for r in (
                "perception/circle12/agents/seed0",
                "perception/circle12/agents/seed1",
                "perception/circle12/rays/seed0",
                "perception/circle12/hybrid/seed0",
            )
        ],
    )
    out = tmp_path / "figs"
    args = ["analyze", "study", f"results={full}", f"out={out}", f"compare={small}"]
    assert main(args) == 0
    text = (out / "findings.md").read_text()
    compare = pd.read_csv(out / "compare.csv")
    assert len(compare) == 2  # agents and rays match by choices, hybrid is not in full
    agents = compare[compare["perception"] == "agents"].iloc[0]
    assert agents["efficiency"] == 1.05 and agents["efficiency.compared"] == pytest.approx(1.3)
    assert agents["n"] == 1 and agents["n.compared"] == 2
    assert "n = 1: no spread" in text and "n = 1, no spread" in text  # said, not a crash
    # the perception grid of the full study already holds the agents cell of its pairs grid
    section = text.split("## Grid perception", 1)[1].split("\n## ", 1)[0]
    assert "| agents |" in section and "| rays |" in section
    assert "## Compared with small" in text and "[X1]" in text
    assert "## Seed to seed" not in text  # no cell has two runs
    for name in ("pairs.png", "perception.png", "curves_pairs.png", "choices_circle12.png",
                 "mean_vs_sampling.png", "compare.png", "cells.csv", "rankings.csv",
                 "choices.csv", "contrasts.csv", "mean_vs_sampling.csv", "seeds.csv",
                 "compare_seeds.csv"):  # fmt: skip
        assert (out / name).stat().st_size > 0, name
    conv = pd.read_csv(out / "convergence.csv")
    assert len(conv) == 2 and conv["converged"].all()
    assert set(conv["reward.tolerance_from"]) == {"own noise (n = 1)"}
    capsys.readouterr()
    assert main(["analyze", "study", f"results={full}", f"compare={tmp_path / 'nope'}"]) == 2
    assert "compare=" in capsys.readouterr().err


def test_committed_study_small_findings_are_generated_and_quoted_in_the_docs():
    results = ROOT / "results" / "study_small"
    final = pd.read_csv(results / "final.csv")
    curves = pd.read_parquet(results / "curves.parquet")
    text = render(analyse("study_small", final, curves))
    assert (results / "figures" / "findings.md").read_text() == text
    page = (ROOT / "docs" / "results.md").read_text()  # the manual's Results page
    for line in summary_lines(text):
        assert line in page, line


def test_committed_campaign_findings_are_generated_and_its_seed_sentence_quoted():
    """The campaign's findings.md is what its committed tables give (beside the reduced study),
    and the manual's Results page quotes its seed-to-seed sentence as generated (wrapped, so
    whitespace aside)."""
    results = ROOT / "results" / "study_circle12"
    small = ROOT / "results" / "study_small"
    other = ("study_small", pd.read_csv(small / "final.csv"),
             pd.read_parquet(small / "curves.parquet"))  # fmt: skip
    final = pd.read_csv(results / "final.csv")
    text = render(analyse("study_circle12", final, pd.read_parquet(results / "curves.parquet"),
                          other))  # fmt: skip
    assert (results / "figures" / "findings.md").read_text() == text
    page = " ".join((ROOT / "docs" / "results.md").read_text().split())
    seeds = [line[2:] for line in summary_lines(text) if line.startswith("- Seed to seed")]
    assert seeds or final.groupby(list(sc.CELL)).size().max() < 2
    for sentence in seeds:
        assert sentence in page, sentence
