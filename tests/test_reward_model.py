"""Tests of the simplified reward model (SPEC section 10)."""

import json
import math
from dataclasses import replace

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from crowdexp.analysis.reward_model import (
    HEADLINE_KEYS,
    RewardModelParams,
    at_vmax,
    ce_opt,
    cv_threshold,
    energy_reward,
    energy_reward_opt_v,
    headline,
    main,
    make_figures,
    normalised_mse,
    optimal_speed,
    reward,
    speed_grid,
    walk_energy,
    walk_steps,
)
from crowdexp.errors import ConfigError

P = RewardModelParams()


def test_reward_hand_worked_v1():
    # v = 1: T = ceil(8 / (1 / 12)) = 96 <= 200, so the agent arrives.
    # goal: 0.99^96 * 10 = 3.810471; per step: 1/12 - 0.75 * |1 - 1.33| - 0.005 = -0.1691667;
    # sum_{i=0}^{96} 0.99^i = (1 - 0.99^97) / 0.01 = 62.27631; R = 3.810471 - 10.535075 = -6.724609
    assert walk_steps(1.0, P) == 96
    per_step = 1 / 12 - 0.75 * 0.33 - 0.005
    expected = 10 * 0.99**96 + (1 - 0.99**97) / 0.01 * per_step
    assert reward(1.0, P) == pytest.approx(expected, abs=1e-6)
    assert reward(1.0, P) == pytest.approx(-6.724609, abs=1e-6)


def test_reward_hand_worked_v2():
    # v = 2: T = ceil(8 / (2 / 12)) = 48 (exactly 48: no extra step from float noise).
    # goal: 0.99^48 * 10 = 6.172901; per step: 2/12 - 0.75 * 0.67 - 0.005 = -0.3408333;
    # sum_{i=0}^{48} 0.99^i = (1 - 0.99^49) / 0.01 = 38.88828; R = 6.172901 - 13.254421 = -7.081519
    assert walk_steps(2.0, P) == 48
    per_step = 2 / 12 - 0.75 * 0.67 - 0.005
    expected = 10 * 0.99**48 + (1 - 0.99**49) / 0.01 * per_step
    assert reward(2.0, P) == pytest.approx(expected, abs=1e-6)
    assert reward(2.0, P) == pytest.approx(-7.081519, abs=1e-6)


def test_reward_matches_explicit_sum_and_never_arriving():
    for v in (0.3, 0.77, 1.5):  # 0.3 m/s never arrives: T = T_max, no goal reward
        t = min(200, math.ceil(8 / (v / 12)))
        goal = 10 * 0.99**t if math.ceil(8 / (v / 12)) <= 200 else 0.0
        total = sum(0.99**i * (v / 12 - 0.75 * abs(v - 1.33) - 0.005) for i in range(t + 1))
        assert reward(v, P) == pytest.approx(goal + total, abs=1e-9)
    assert walk_steps(0.3, P) == 200
    assert walk_steps(0.0, P) == 200


def test_vectorised_matches_scalar():
    v = np.array([0.2, 0.9, 1.33, 1.999, 2.0])
    np.testing.assert_allclose(reward(v, P), [reward(float(x), P) for x in v])
    np.testing.assert_allclose(walk_energy(v, P), [walk_energy(float(x), P) for x in v])


@pytest.mark.parametrize("gamma", [0.9, 0.95, 0.99, 0.999, 1.0])
def test_ce1_optimal_speed_does_not_depend_on_gamma(gamma):
    assert optimal_speed(replace(P, c_e=1.0, gamma=gamma)) == optimal_speed(replace(P, c_e=1.0))
    assert optimal_speed(replace(P, c_e=1.0, gamma=gamma)) == pytest.approx(P.v_0, abs=1e-9)


@settings(max_examples=15, deadline=None)
@given(st.floats(min_value=0.8, max_value=1.0))
def test_ce1_optimal_speed_gamma_property(gamma):
    assert optimal_speed(replace(P, gamma=gamma)) == optimal_speed(P)


def test_walk_energy_minimal_near_1_33():
    v = speed_grid(P)
    v_best = v[np.argmin(walk_energy(v, P))]
    assert abs(v_best - 1.33) <= 0.01
    assert abs(v_best - math.sqrt(P.e_s / P.e_w)) <= 0.01


def test_cv_threshold_brackets_the_jump():
    q = replace(P, c_e=1.0)
    thr = cv_threshold(q)
    assert 0 < thr < q.cv_max
    below = optimal_speed(replace(q, c_v=thr - q.cv_step))
    at = optimal_speed(replace(q, c_v=thr))
    assert at_vmax(below, q) and below > q.v_max - 0.01
    assert not at_vmax(at, q) and at < q.v_max
    assert at == pytest.approx(q.v_0, abs=0.01)  # the jump goes straight to the comfort speed


def test_cv_threshold_literal_is_zero_because_of_the_ceil_sawtooth():
    q = replace(P, c_e=1.0, c_v=0.0)
    assert optimal_speed(q) < q.v_max  # 1.999 m/s walks one step more and gains progress
    assert cv_threshold(replace(q, vmax_band_steps=0)) == 0.0


def test_ce_opt_is_a_local_minimum():
    c = ce_opt(P)
    assert 1.0 <= c <= 3.0
    m = normalised_mse(c, P)
    for n in (c - P.ce_step, c + P.ce_step):
        if 1.0 <= n <= 3.0:
            assert m <= normalised_mse(n, P)


def test_energy_reward_standing_still():
    # v = 0: never arrives, T = 200, no progress: -(1 - 0.99^201) / 0.01 * 2.23 / 12
    assert energy_reward(0.0, P) == pytest.approx(-(1 - 0.99**201) / 0.01 * 2.23 / 12, abs=1e-9)
    # without goal and progress, and a short horizon, standing still is best
    assert energy_reward_opt_v(replace(P, c_g=0.0, c_p=0.0, gamma=0.5)) == 0.0


def test_headline_keys_finite():
    h = headline(P)
    assert set(h) == set(HEADLINE_KEYS)
    assert all(math.isfinite(x) for x in h.values())
    assert 0 < h["v_opt"] <= P.v_max and 0 < h["v_opt_ce2"] <= P.v_max


def test_make_figures_writes_pngs(tmp_path):
    paths = make_figures(replace(P, out_dir=str(tmp_path), v_step=0.005, ce_step=0.05))
    names = sorted(p.name for p in paths)
    assert names == [f"reward_model_{x}.png" for x in "abcd"]
    for p in paths:
        assert p.parent == tmp_path
        assert p.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_main_bad_key_raises(tmp_path):
    with pytest.raises(ConfigError, match="not_a_key") as err:
        main(["not_a_key=1", f"out_dir={tmp_path}"])
    assert "c_v" in str(err.value) and "\n" not in str(err.value)


@pytest.mark.parametrize("bad", ["gamma=abc", "gamma=1.5", "d=0", "v_step=-1", "T_max=1.5"])
def test_main_bad_value_raises(bad, tmp_path):
    with pytest.raises(ConfigError, match=bad.split("=")[0]):
        main([bad, f"out_dir={tmp_path}", "--no-figures"])


def test_main_json(tmp_path, capsys):
    assert main(["--json", f"out_dir={tmp_path}"]) == 0
    doc = json.loads(capsys.readouterr().out)
    assert all(k in doc and math.isfinite(doc[k]) for k in HEADLINE_KEYS)
    assert json.loads((tmp_path / "reward_model.json").read_text()) == doc
    assert (tmp_path / "reward_model_a.png").stat().st_size > 0


def test_main_overrides_are_applied(tmp_path, capsys):
    main(["--json", "--no-figures", f"out_dir={tmp_path}", "c_v=0.01", "gamma=0.95"])
    doc = json.loads(capsys.readouterr().out)
    assert doc["params"]["c_v"] == 0.01 and doc["params"]["gamma"] == 0.95
    assert doc["v_opt"] > 1.9  # below the threshold the optimum jumps to the fast end
