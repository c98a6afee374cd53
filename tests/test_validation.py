"""Pedestrian-science validation: Weidmann, PedPy measures, the closed ring and the fd pass rule,
RiMEA 1, Juelich, bottleneck, CLI."""

import json
import math

import numpy as np
import pandas as pd
import pytest
import torch

from crowdexp.analysis.pedestrian.measures import (
    bottleneck_flow,
    crossing_time,
    density_speed,
    ring_measures,
    stationarity,
    weidmann_speed,
)
from crowdexp.analysis.pedestrian.validation import (
    FD_PASS_RMSE,
    bottleneck,
    bottleneck_fit,
    fd_rmse,
    fd_summary,
    fundamental_diagram,
    juelich,
    rimea1,
    ring_episode,
    ring_geometry,
)
from crowdexp.cli import main
from crowdexp.sim.env import CrowdEnv
from crowdexp.sim.validation_scenarios import Bottleneck, Ring, ring_goals, walker_corridor
from crowdexp.sim.world import DT

TINY = ["ppo.iterations=2", "ppo.epochs=1", "ppo.minibatch_size=512", "max_steps=12",
        "eval_episodes=1", "scenario=circle6", "ppo.num_envs=1", "progress=false"]  # fmt: skip


def test_weidmann_hand_worked():
    # rho = 1: 1/1 - 1/5.4 = 0.814815; * 1.913 = 1.558741; exp(-1.558741) = 0.210402;
    # 1.34 * (1 - 0.210402) = 1.058061
    assert weidmann_speed(1.0) == pytest.approx(1.058061, abs=1e-5)
    # rho = 4: 0.25 - 0.185185 = 0.064815; * 1.913 = 0.123991; exp(-.) = 0.883388 -> 0.156260
    assert weidmann_speed(4.0) == pytest.approx(0.156260, abs=1e-5)
    assert weidmann_speed(5.4) == 0.0 and weidmann_speed(6.0) == 0.0


@pytest.mark.parametrize("rho", [0.5, 1.0, 2.0, 4.0])
def test_ring_starts_at_the_set_density(rho):
    ring = Ring(rho)
    assert ring.n_agents == round(rho * ring.area)
    lay = ring.sample(2, torch.Generator().manual_seed(0))
    start = lay.start
    gaps = torch.cdist(start, start) + torch.eye(ring.n_agents) * 9
    assert gaps.min() >= Ring.CLEAR - 1e-5  # nobody overlaps
    r = start.norm(dim=-1)
    assert (r >= ring.lo - 1e-5).all() and (r <= ring.hi + 1e-5).all()  # inside the walls
    assert not torch.equal(start[0], start[1])  # random
    # PedPy classic density of the whole measurement sector, one frame
    pieces, outer, inner = ring_geometry(ring)
    traj = {"pos": start[:1].numpy(), "done": np.zeros((1, ring.n_agents), bool)}

    def quad_area(p):  # half the cross product of the diagonals
        (x0, y0), (x1, y1), (x2, y2), (x3, y3) = p
        return 0.5 * abs((x2 - x0) * (y3 - y1) - (y2 - y0) * (x3 - x1))

    area = sum(quad_area(p) for p in pieces)
    assert area == pytest.approx(ring.area / 6, rel=1e-4)  # 60 of 360 degrees
    dens = [density_speed(traj, p, (0, 0))[0] for p in pieces]
    assert np.mean(dens) == pytest.approx(rho, rel=0.2)


def test_ring_goals_by_hand():
    # at (5, 0): tangent (0, 1), turned inwards by asin((1.33 / 12) / 10) = 0.0110835 rad
    goal = ring_goals(torch.tensor([[5.0, 0.0]]), 3.0)[0]
    turn = math.asin(1.33 / 12 / 10)
    assert goal.tolist() == pytest.approx([5 - 3 * math.sin(turn), 3 * math.cos(turn)], abs=1e-5)


def test_ring_keeps_everyone_and_the_density():
    ring = Ring(2.0)
    traj = ring_episode("cfsm", ring, 36, seed=1)  # 3 s
    pos = traj["pos"]
    assert pos.shape == (37, ring.n_agents, 2) and not traj["done"].any()
    r = np.linalg.norm(pos, axis=-1)
    assert (r > ring.inner + 0.15).all() and (r < ring.outer - 0.15).all()
    # everyone walks counter-clockwise: the angle grows
    ang = np.unwrap(np.arctan2(pos[..., 1], pos[..., 0]), axis=0)
    assert (ang[-1] - ang[0] > 0).all()
    pieces, outer, inner = ring_geometry(ring)
    m = ring_measures(traj, pieces, outer, inner, (1.0, 2.5))
    assert m["density"] == pytest.approx(2.0, rel=0.2)
    assert m["voronoi_density"] == pytest.approx(2.0, rel=0.2)
    assert 0 < m["speed"] <= 1.34 and len(m["speed_series"]) == 19


def test_stationarity_fires_on_a_trend():
    rng = np.random.default_rng(0)
    flat = 1.0 + 0.02 * rng.standard_normal(600)
    assert stationarity(flat)["stationary"]
    slowing = np.linspace(1.2, 0.8, 600)  # halves 1.1 and 0.9: 0.2 > max(0.05, 0.1)
    st = stationarity(slowing)
    assert not st["stationary"] and st["allowed"] == pytest.approx(0.1)
    assert st["first_half"] == pytest.approx(1.1, abs=1e-3)
    slow = np.r_[np.full(300, 0.10), np.full(300, 0.14)]  # 0.04 <= the 0.05 m/s floor
    assert stationarity(slow)["stationary"]
    assert not stationarity([])["stationary"]


def _synthetic(offsets, stationary=True, seeds=(0, 1, 2)):
    rows = []
    for seed, off in zip(seeds, offsets, strict=True):
        for rho in (0.5, 1, 2, 3, 4, 5):
            v = float(weidmann_speed(rho))
            err = off if rho <= 4 else 1.0  # outside 0.5-4 /m^2: not in the rule
            rows.append({"policy": "m", "seed": seed, "set_density": rho, "density": rho,
                         "speed": v + err, "weidmann_speed": v, "voronoi_speed": v + err,
                         "weidmann_voronoi": v, "stationary": stationary})  # fmt: skip
    return pd.DataFrame(rows)


def test_pass_rule_on_synthetic_data():
    s = fd_summary(_synthetic([0.1, 0.15, 0.2])).iloc[0]
    assert s["rmse_mean"] == pytest.approx(0.15) and s["rmse_sd"] == pytest.approx(0.05)
    assert s["verdict"] == "pass" and FD_PASS_RMSE == 0.2
    assert fd_summary(_synthetic([0.2, 0.2, 0.2])).iloc[0]["verdict"] == "pass"  # at most
    assert fd_summary(_synthetic([0.2, 0.25, 0.21])).iloc[0]["verdict"] == "FAIL"
    assert fd_summary(_synthetic([0.1] * 3, stationary=False)).iloc[0]["verdict"] == "FAIL"
    assert fd_summary(_synthetic([0.1] * 3), full_length=False).iloc[0]["verdict"] == "no verdict"


def test_density_and_speed_of_a_hand_made_walk():
    # 6 agents in the 4 m x 3 m area (0.5 /m^2), all walking +x at 1 m/s
    t = np.arange(49) * DT
    x0 = np.array([-1.5, -1.0, -0.5, 0.0, 0.5, 1.0]) - 2.0
    pos = np.stack([np.stack([x0 + tt, np.linspace(-1, 1, 6)], -1) for tt in t])  # [T, 6, 2]
    traj = {"pos": pos, "done": np.zeros(pos.shape[:2], bool)}
    area = [(-2, -1.5), (2, -1.5), (2, 1.5), (-2, 1.5)]
    dens, speed, _ = density_speed(traj, area, (2.0, 2.5))  # everyone is inside then
    assert dens == pytest.approx(0.5) and speed == pytest.approx(1.0, abs=1e-6)


def test_crossing_time_and_flow_by_hand():
    # walking at 1 m/s along 45 degrees: 10 m take 10 s
    axis = np.array([1.0, 1.0]) / math.sqrt(2)
    t = np.arange(200) * DT
    traj = {"pos": (t[:, None] * axis)[:, None, :]}
    assert crossing_time(traj, [0, 0], axis, 10.0) == pytest.approx(10.0, abs=1e-6)
    assert crossing_time(traj, [0, 0], axis, 100.0) == math.inf
    # 20 agents crossing x = 0 one every 0.5 s: flow 2 / s
    n, steps = 20, 300
    x = np.arange(steps)[:, None] * DT - 0.5 * np.arange(n)[None] - 0.5  # [T, N]
    pos = np.stack([x, np.zeros_like(x)], -1)
    flow = bottleneck_flow({"pos": pos, "done": np.zeros((steps, n), bool)}, [(0, -1), (0, 1)])
    assert flow["crossed"] == n and flow["flow"] == pytest.approx(2.0, rel=0.03)


def test_rotated_walker_corridor_geometry():
    sc, start, axis = walker_corridor(10.0, 2.0, 45.0)
    env = CrowdEnv(sc, "cart_vel")
    env.reset(0)
    walls = sc.walls()
    assert walls.shape == (4, 4) and env.segments.shape[0] == 8  # arena + 4 free walls
    assert torch.allclose(axis, torch.tensor([1.0, 1.0]) / math.sqrt(2))
    assert torch.allclose(env.state.pos[0, 0], start)


def test_rimea1_and_juelich_pass_for_orca():
    r = rimea1(["orca"])
    assert r["passed"].all() and r["travel_time_s"].iloc[0] == pytest.approx(30.0, abs=0.5)
    j = juelich(["orca"])
    assert j["passed"].all() and list(j["angle_deg"]) == [0.0, 45.0]


def test_bottleneck_flow_grows_with_width():
    table = bottleneck(["social_force"], [0.8, 2.0], n_agents=30)
    flow = table["flow"].to_numpy()
    assert flow[1] > 1.5 * flow[0]
    fit = bottleneck_fit(table)["social_force"]
    assert fit["slope"] > 0 and fit["r2"] == pytest.approx(1.0)  # two points: a line


def test_fd_and_bottleneck_tables_do_not_depend_on_how_many_runs_at_a_time():
    one = fundamental_diagram(["cfsm"], [1.0, 2.0], [0], warmup=1.0, measure=2.0)
    two = fundamental_diagram(["cfsm"], [1.0, 2.0], [0], warmup=1.0, measure=2.0, n_jobs=2)
    pd.testing.assert_frame_equal(one, two)
    one = bottleneck(["orca"], [1.0, 1.2], n_agents=10)
    two = bottleneck(["orca"], [1.0, 1.2], n_agents=10, n_jobs=2)
    pd.testing.assert_frame_equal(one, two)
    assert list(two["width"]) == [1.0, 1.2] and (two["crossed"] == 10).all()


def test_bottleneck_scenario_geometry():
    sc = Bottleneck(50, width=1.0)
    lay = sc.sample(2, torch.Generator().manual_seed(1))
    assert (lay.start[..., 0] <= -1.0).all() and (lay.start[..., 1].abs() <= 4.5).all()
    expected = torch.tensor([[0, 0.5, 0.4, 10], [0, -10, 0.4, -0.5]])
    assert torch.allclose(sc.boxes(), expected)


def test_fd_rmse_by_hand():
    table = pd.DataFrame(
        {"policy": ["a", "a"], "speed": [1.0, 0.5], "weidmann_speed": [1.0, 0.1]}
    )  # errors 0 and 0.4: RMSE sqrt(0.16 / 2) = 0.28284
    assert fd_rmse(table)["a"] == pytest.approx(0.282843, abs=1e-6)


def test_a_hydra_list_of_policies(tmp_path, capsys):
    # Hydra's list grammar; the comma spelling of the Makefile reads as the same list
    out = tmp_path / "v"
    assert main(["validate", "rimea1", "policy=[orca,social_force]", f"out={out}"]) == 0
    text = capsys.readouterr().out
    assert "rimea1: orca:" in text and "rimea1: social_force:" in text
    assert list(pd.read_csv(out / "rimea1.csv")["policy"]) == ["orca", "social_force"]


def test_validate_fd_prints_the_rule_and_writes_the_tables(tmp_path, capsys):
    out = tmp_path / "v"
    args = ["validate", "fd", "policy=cfsm", "densities=1", "seeds=2", "warmup=1", "measure=2"]
    assert main([*args, f"out={out}"]) == 0
    text = capsys.readouterr().out
    assert "fd rule (fixed in advance): pass if the RMSE" in text and "0.20 m/s" in text
    assert "fd: cfsm: RMSE to Weidmann" in text and "over 2 seeds" in text and "no verdict" in text
    table = pd.read_csv(out / "fd.csv")
    assert list(table["seed"]) == [0, 1] and (out / "fd.png").stat().st_size > 0
    reward = pd.read_csv(out / "fd_summary.csv")["reward_per_agent_s"].iloc[0]
    assert f"reward {reward:.3g} per agent and second" in text
    terms = table.filter(regex=r"^reward_\w+_per_agent_s$")  # goal, progress, comfort, ...
    total = table["reward_per_agent_s"]
    assert len(terms.columns) == 5 and np.allclose(terms.sum(axis=1), total, atol=0.02)  # 4 digits
    assert table["density"].iloc[0] == pytest.approx(1.0, rel=0.15)
    assert pd.read_csv(out / "fd_summary.csv")["verdict"].tolist() == ["no verdict"]
    # the figure is drawn from the table as written: redrawn from it alone, the same bytes
    again = tmp_path / "again"
    assert main(["analyze", "validation", f"results={out}", f"out={again}"]) == 0
    assert capsys.readouterr().out.strip() == f"wrote {again / 'fd.png'}"
    assert (again / "fd.png").read_bytes() == (out / "fd.png").read_bytes()


def test_validation_figures_from_the_tables_alone(tmp_path, capsys):
    out = tmp_path / "v"
    args = ["validate", "bottleneck", "policy=orca", "widths=1.0,1.6", "n_agents=10"]
    assert main([*args, f"out={out}"]) == 0
    made = (out / "bottleneck.png").read_bytes()
    (out / "bottleneck.png").unlink()
    assert main(["analyze", "validation", f"results={out}"]) == 0  # out: beside the tables
    assert (out / "bottleneck.png").read_bytes() == made and not (out / "fd.png").exists()
    capsys.readouterr()
    assert main(["analyze", "validation", f"results={tmp_path / 'none'}"]) == 2
    assert "no fd.csv or bottleneck.csv" in capsys.readouterr().err


def test_validate_fd_takes_a_parameter_every_policy_has(tmp_path, capsys):
    base = ["validate", "fd", "policy=orca,cfsm", "densities=1", "seeds=1", "warmup=1", "measure=2"]
    assert main([*base, f"out={tmp_path / 'a'}"]) == 0
    assert main([*base, "policy.desired_speed=0.8", f"out={tmp_path / 'b'}"]) == 0
    a, b = (pd.read_csv(tmp_path / d / "fd.csv") for d in "ab")
    assert list(b["policy"]) == ["orca", "cfsm"]
    assert (b["speed"] < 0.85).all() and (b["speed"] < a["speed"] - 0.15).all()  # 1.20, 0.93


def test_validate_a_trained_run(tmp_path, capsys):
    assert main(["train", f"out_root={tmp_path}", "dynamics=cart_vel", *TINY]) == 0
    run = next(tmp_path.glob("*/*/seed0-*"))
    capsys.readouterr()
    assert main(["validate", "juelich", f"policy={run}", f"out={tmp_path / 'v'}"]) == 0
    assert f"juelich: ppo:{run.name}:" in capsys.readouterr().out
    # the same policy evaluated in larger crowds than it was trained in (6 agents)
    for extra, n in ((["scenario=circle12"], 12), (["scenario.n_agents=9"], 9)):
        assert main(["evaluate", str(run), "episodes=1", *extra]) == 0
        out = json.loads(capsys.readouterr().out)
        assert out["choices"]["n_agents"] == n and out["choices"]["trained_in"] == "circle6"
        assert 0 <= out["mean_action"]["success_rate"] <= 1
    assert main(["evaluate", str(run), "ppo.lr=1"]) == 2


@pytest.mark.parametrize(
    "args, words",
    [
        (["nope"], ["check", "allowed values", "fd", "bottleneck"]),
        (["fd", "density=1"], ["unknown key", "density", "densities"]),
        (["fd", "densities=1,x"], ["densities", "'x'", "number"]),
        (["fd", "densities=[1,x]"], ["densities", "'x'", "number"]),
        (["fd", "densities=6"], ["densities", "5"]),
        (["fd", "seeds=0"], ["seeds", "[1, 100]"]),
        (["fd", "measure=0"], ["measure"]),
        (["fd", "densities=[]"], ["densities", "empty"]),
        (["fd", "policy=[orca,nowhere]"], ["nowhere", "orca"]),
        (["rimea1", "policy=nowhere"], ["policy", "orca", "run directory"]),
        (["bottleneck", "n_agents=1"], ["n_agents", ">= 2"]),
        (["bottleneck", "widths=[0.8]"], ["widths", "at least 2 distinct widths"]),
        (["all", "widths=[1.2,1.2]"], ["widths", "at least 2 distinct widths"]),
    ],
)
def test_bad_input_is_one_line_and_exit_2(args, words, capsys):
    assert main(["validate", *args]) == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith("error:") and len(err.splitlines()) == 1
    for w in words:
        assert w in err, (w, err)


class _Stop(Exception):
    pass


def _stop_after(n):
    """A progress callback that stops the measurement after ``n`` finished ring runs."""
    seen = []

    def progress(line):
        if line.startswith("fd cfsm"):
            seen.append(line)
            if len(seen) == n:
                raise _Stop

    return progress


def test_an_interrupted_fundamental_diagram_resumes_with_the_same_table(tmp_path, capsys):
    # a measurement stopped after 2 of its 4 ring runs keeps them: the rerun measures the other
    # two, and the table, the summary and the figure are byte for byte an uninterrupted run's
    from crowdexp.analysis.pedestrian.validation import fundamental_diagram

    args = dict(policies=["cfsm"], densities=[1.0, 2.0], seeds=[0, 1], warmup=1.0, measure=2.0)
    partial = tmp_path / "stopped" / "fd_partial.csv"
    with pytest.raises(_Stop):
        fundamental_diagram(**args, progress=_stop_after(2), partial=partial)
    assert len(pd.read_csv(partial)) == 2
    cli = ["validate", "fd", "policy=cfsm", "densities=1,2", "seeds=2", "warmup=1", "measure=2"]
    assert main([*cli, f"out={tmp_path / 'stopped'}"]) == 0
    text = capsys.readouterr().out
    assert "fd: 2 of 4 ring runs kept from" in text
    assert text.count("  fd cfsm rho=") == 2 and not partial.exists()  # only the other two ran
    assert main([*cli, f"out={tmp_path / 'whole'}"]) == 0
    assert "kept from" not in capsys.readouterr().out
    for name in ("fd.csv", "fd_summary.csv", "fd.png"):
        made = (tmp_path / "whole" / name).read_bytes()
        assert (tmp_path / "stopped" / name).read_bytes() == made, name


def test_a_stopped_measurement_is_kept_only_for_the_same_policy_and_settings(tmp_path):
    from crowdexp.analysis.pedestrian.validation import fundamental_diagram

    partial = tmp_path / "fd_partial.csv"
    with pytest.raises(_Stop):
        fundamental_diagram(["cfsm"], [1.0, 2.0], [0], warmup=1.0, measure=2.0,
                            progress=_stop_after(1), partial=partial)  # fmt: skip
    base = dict(policies=["cfsm"], densities=[1.0], seeds=[0], warmup=1.0, measure=2.0)
    # the same settings keep the run; another warm-up, desired speed spread or density does not
    for change, kept in ((dict(), True), (dict(warmup=1.5), False), (dict(speed_sd=0.2), False),
                         (dict(densities=[2.0]), False)):  # fmt: skip
        copy = tmp_path / "copy.csv"
        copy.write_bytes(partial.read_bytes())  # the stopped run's row, rho = 1, seed 0
        lines = []
        fundamental_diagram(**(base | change), progress=lines.append, partial=copy)
        assert any("1 of 1 ring runs kept" in line for line in lines) == kept, change
        assert sum(line.startswith("fd cfsm") for line in lines) == (0 if kept else 1), change
    # a damaged file is measured over, not a stack trace
    partial.write_text("not,a\ntable")
    assert len(fundamental_diagram(["cfsm"], [1.0], [0], warmup=1.0, measure=2.0,
                                   partial=partial)) == 1  # fmt: skip


def test_the_key_of_a_trained_policy_is_its_files_contents(tmp_path):
    import shutil

    from crowdexp.analysis.pedestrian.validation import fd_task_key
    from crowdexp.runs.policies import resolve

    a, b = tmp_path / "a", tmp_path / "b"
    shutil.copytree(resolve("circle6_demo"), a)
    shutil.copytree(a, b)
    assert fd_task_key(str(a), 0.0, 30.0, 50.0) == fd_task_key(str(b), 0.0, 30.0, 50.0)
    assert fd_task_key(str(a), 0.0, 30.0, 50.0) != fd_task_key(str(a), 0.0, 30.0, 40.0)
    weights = b / "weights.pt"
    weights.write_bytes(weights.read_bytes()[:-1] + b"x")  # retrained in place
    assert fd_task_key(str(a), 0.0, 30.0, 50.0) != fd_task_key(str(b), 0.0, 30.0, 50.0)
    assert fd_task_key("orca", 0.0, 30.0, 50.0) != fd_task_key("cfsm", 0.0, 30.0, 50.0)
