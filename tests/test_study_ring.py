"""The ring training campaign (issue 43, ``conf/experiment/ring.yaml``, ``make ring``): its
committed tables and shipped policies say the same runs, each trained 250 iterations in the
closed ring with the main job's choices."""

import json
from pathlib import Path

import pandas as pd
import pytest

from crowdexp.analysis.runs.table import from_study
from crowdexp.runs.policies import check_shipped
from crowdexp.runs.rundir import load_run_config

RING = Path(__file__).resolve().parents[1] / "results" / "study_ring"


def test_every_recorded_ring_run_is_in_the_tables_and_ships_its_policy():
    final = pd.read_csv(RING / "final.csv")
    assert len(final) >= 1 and final["run"].is_unique
    assert set(final["run"]) <= {"ring/seed0", "ring/seed1", "ring/seed2"}
    assert (final["iterations"] == 250).all() and (final["scenario"] == "ring").all()
    assert (final[["perception", "frame", "dynamics"]].drop_duplicates().values.tolist()
            == [["agents", "egocentric", "polar_vel"]])  # fmt: skip
    runs, curves = from_study(RING)
    assert sorted(runs["run"]) == sorted(final["run"])
    assert (curves.groupby("run")["iteration"].nunique() == 250).all()
    shipped = sorted(p.name for p in (RING / "policies").iterdir())
    assert shipped == sorted(r.replace("/", "-") for r in final["run"])
    for run in final.itertuples():
        policy = RING / "policies" / run.run.replace("/", "-")
        check_shipped(policy)
        meta = json.loads((policy / "meta.json").read_text())
        assert meta["iterations"] == 250 and meta["source"]["seed"] == run.seed
        cfg = load_run_config(policy)
        assert cfg.scenario.kind == "ring" and cfg.seed == run.seed
        # the run's own final evaluation, as the table records it (to its 6 digits)
        row = final.loc[final["run"] == run.run].iloc[0]
        for mode in ("mean_action", "sampled"):
            recorded = meta["run_summary"][mode]["reward"]
            assert recorded == pytest.approx(row[f"{mode}.reward"], rel=1e-5), mode


def test_the_ring_policies_fundamental_diagram_is_measured_whole():
    # make validate-ring: every density and seed of the check for each shipped ring policy
    fd = pd.read_csv(RING.parent / "validation" / "ring" / "fd.csv")
    summary = pd.read_csv(RING.parent / "validation" / "ring" / "fd_summary.csv")
    assert set(fd["policy"]) == set(summary["policy"])
    assert {p.removeprefix("ppo:") for p in summary["policy"]} <= {
        p.name for p in (RING / "policies").iterdir()}  # fmt: skip
    for policy, rows in fd.groupby("policy"):
        assert sorted(rows["set_density"].unique()) == [0.5, 1, 2, 3, 4], policy
        assert sorted(rows["seed"].unique()) == [0, 1, 2] and len(rows) == 15, policy
    assert (summary["seeds"] == 3).all()
