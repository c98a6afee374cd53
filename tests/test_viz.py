"""Tests for crowdexp.viz.scene (PNG and GIF pictures of the crowd world)."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch
from PIL import Image

from crowdexp.commands.show import show_main
from crowdexp.errors import ConfigError
from crowdexp.registry import options
from crowdexp.sim.env import CrowdEnv
from crowdexp.sim.observations import nearest_neighbours
from crowdexp.sim.rays import cast_rays
from crowdexp.sim.scenarios import make_scenario, preset_names
from crowdexp.sim.world import RADIUS
from crowdexp.viz.scene import (
    perceived_neighbours,
    perceived_rays,
    record_episode,
    save_trajectory_gif,
    save_trajectory_png,
    scenario_overview,
    show_state,
)

# the 10,000-agent preset takes minutes on 2 cores: in `make test`, not `make test-fast`
PRESETS = [pytest.param(p, marks=pytest.mark.slow) if p == "crowd10000" else p
           for p in preset_names()]  # fmt: skip


def _env(name: str, perception: str = "agents", **kw) -> CrowdEnv:
    scenario = make_scenario(name, **kw) if kw else make_scenario(name)
    return CrowdEnv(scenario, perception=perception, seed=0)


def _is_png(path) -> bool:
    with Image.open(path) as im:
        return im.format == "PNG" and im.size[0] > 100 and im.size[1] > 100


@pytest.mark.parametrize("preset", PRESETS)
def test_show_state_every_preset(preset, tmp_path):
    env = _env(preset)
    env.reset(0)
    path = show_state(env, tmp_path / "sub" / f"{preset}.png")
    assert path.stat().st_size > 5_000 and _is_png(path)


@pytest.mark.parametrize("perception", sorted(options("perception")))
def test_show_state_with_perception_overlay(perception, tmp_path):
    env = _env("random20", perception)
    env.reset(0)
    env.step(torch.zeros(1, 20, 2))
    path = show_state(env, tmp_path / "scene.png", agent=3)
    assert path.stat().st_size > 5_000 and _is_png(path)


def test_perceived_rays_match_cast_rays():
    # the drawn rays are the newest entry of the observation; recompute them from scratch
    env = _env("crossway50", "rays")
    env.reset(0)
    env.step(torch.randn(1, 50, 2, generator=torch.Generator().manual_seed(0)))
    s, cfg, agent = env.state, env.observer.cfg, 7
    origin, dirs, dist, hit = perceived_rays(env, agent)
    valid = torch.ones(1, 1, 50, dtype=torch.bool)
    valid[0, 0, agent] = False
    ref = cast_rays(
        s.pos[:, agent : agent + 1], s.heading[:, agent : agent + 1], cfg.n_rays,
        math.radians(cfg.half_angle), cfg.max_dist, env.segments, s.pos, RADIUS, valid,
    )[0, 0].numpy()  # fmt: skip
    np.testing.assert_allclose(dist, ref, atol=1e-5)
    np.testing.assert_array_equal(hit, ref < cfg.max_dist)
    np.testing.assert_allclose(origin, s.pos[0, agent].numpy())
    assert dirs.shape == (cfg.n_rays, 2)


@pytest.mark.parametrize("perception", ["agents", "hybrid"])
def test_perceived_neighbours_match_the_observation(perception):
    env = _env("random20", perception)
    env.reset(0)
    env.step(torch.zeros(1, 20, 2))
    s, cfg = env.state, env.observer.cfg
    pillars = s.pillars if perception == "agents" else s.pillars[:, :0]
    feat, mask = nearest_neighbours(
        "absolute", s.pos, s.heading, s.vel, ~s.done, pillars, cfg.k_neighbours, cfg.sight_radius
    )
    bodies = torch.cat([s.pos[0], s.pillars[0]], 0)
    for agent in (0, 5, 19):
        idx = perceived_neighbours(env, agent)
        assert len(idx) == int(mask[0, agent].sum())
        expected = feat[0, agent, : len(idx), :2] * 10.0  # absolute positions, POS_SCALE = 10
        torch.testing.assert_close(bodies[torch.as_tensor(idx)], expected, atol=1e-5, rtol=0)


@pytest.fixture(scope="module")
def traj():
    env = CrowdEnv(make_scenario("circle", n_agents=6, radius=3.0), max_steps=20, seed=0)
    g = torch.Generator().manual_seed(0)
    return record_episode(env, lambda obs: torch.randn(1, 6, 2, generator=g) + 1.0, seed=1)


def test_record_episode_shapes(traj):
    t = traj["pos"].shape[0] - 1
    assert 1 <= t <= 20
    assert traj["pos"].shape == (t + 1, 6, 2)
    assert traj["heading"].shape == traj["done"].shape == (t + 1, 6)
    assert traj["reward"].shape == (t, 6)
    assert traj["goal"].shape == traj["goal_half"].shape == (6, 2)
    assert traj["boxes"].shape == (0, 4) and traj["pillars"].shape == (0, 2)
    assert all(isinstance(v, np.ndarray) for v in traj.values())
    assert not traj["done"][0].any()


def test_trajectory_png_and_gif(traj, tmp_path):
    png = save_trajectory_png(traj, tmp_path / "traj.png")
    assert png.stat().st_size > 5_000 and _is_png(png)
    gif = save_trajectory_gif(traj, tmp_path / "traj.gif", stride=2)
    with Image.open(gif) as im:
        assert im.format == "GIF"
        assert im.n_frames == len(range(0, traj["pos"].shape[0], 2)) + (
            (traj["pos"].shape[0] - 1) % 2 != 0
        )
        assert im.size == (400, 400)


def test_scenario_overview(tmp_path):
    path = scenario_overview(tmp_path / "scenarios.png")
    assert path.stat().st_size > 20_000 and _is_png(path)


def test_show_overview_draws_the_scenario_overview(tmp_path, monkeypatch, capsys):
    out = tmp_path / "ov.png"
    assert show_main(["overview=true", f"out={out}"]) == 0
    assert capsys.readouterr().out.strip() == str(out)
    assert out.read_bytes() == scenario_overview(tmp_path / "again.png").read_bytes()
    monkeypatch.chdir(tmp_path)
    assert show_main(["overview=true"]) == 0
    assert (tmp_path / "outputs/figures/scenarios.png").is_file()
    for args, word in ((["scenario=circle6"], "scenario=circle6"), (["agent=1"], "agent")):
        with pytest.raises(ConfigError, match=word):
            show_main(["overview=true", *args])


@pytest.mark.parametrize("suffix", ["png", "pdf", "svg"])
def test_figure_files_carry_no_stamps_and_repeat_byte_for_byte(suffix, tmp_path, monkeypatch):
    """No library version, no time, no random SVG ids: the same figure, the same bytes (the
    second file is written at another time: SOURCE_DATE_EPOCH, the time matplotlib stamps)."""
    from crowdexp.viz.files import save_figure
    from crowdexp.viz.scene import _new_figure

    def draw(path):
        fig = _new_figure((3.0, 2.0))
        ax = fig.add_subplot()
        ax.plot([0, 1], [1, 0], label="a line")
        ax.legend()
        return save_figure(fig, path, dpi=40)

    first = draw(tmp_path / "sub" / f"a.{suffix}").read_bytes()
    monkeypatch.setenv("SOURCE_DATE_EPOCH", "86400")  # 2 January 1970
    second = draw(tmp_path / f"b.{suffix}").read_bytes()
    assert first == second
    for stamp in (b"Matplotlib v", b"matplotlib.org", b"CreationDate", b"<dc:date>"):
        assert stamp not in first, stamp


def test_show_main_writes_the_png(tmp_path, capsys):
    out = tmp_path / "cw.png"
    args = ["scenario=circle12", "perception=rays", "agent=2", "seed=1", f"out={out}"]
    assert show_main(args) == 0
    assert capsys.readouterr().out.strip() == str(out)
    assert _is_png(out)


def test_show_takes_the_run_configs_keys(tmp_path, monkeypatch, capsys):
    # the environment is the run config's: its defaults, and any key of it (perception.n_rays)
    import crowdexp.commands.show as scene  # the command's own reference to show_state

    seen = {}

    def capture(env, path, env_index=0, agent=None):
        seen.update(env=env, path=path, agent=agent)
        return path

    monkeypatch.chdir(tmp_path)
    monkeypatch.setattr(scene, "show_state", capture)
    assert show_main(["perception=rays", "perception.n_rays=9", "agent=0"]) == 0
    env = seen["env"]
    assert env.observer.ray_params[0] == 9 and env.dynamics.name == "polar_vel"
    assert env.scenario.n_agents == 12 and env.num_envs == 1 and seen["agent"] == 0
    assert str(seen["path"]) == "outputs/figures/scene_circle12.png"  # the run default


@pytest.mark.parametrize(
    ("args", "words"),
    [
        (["scenario=circle12", "colour=red"], ["colour", "scenario", "perception"]),
        (["agent=-1"], ["agent", "allowed"]),
        (["out=scene.txt"], ["out", ".png"]),
        (["scenario"], ["key=value"]),
        (["seed=zero"], ["seed"]),
        (["scenario=circle12", "agent=12"], ["agent"]),
        (["scenario=nowhere"], ["nowhere"]),
    ],
)
def test_show_main_bad_arguments(args, words):
    with pytest.raises(ConfigError) as e:
        show_main(args)
    message = str(e.value)
    assert "\n" not in message
    assert all(w in message for w in words), message
