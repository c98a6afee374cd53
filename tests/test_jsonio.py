"""Strict JSON: every command that prints or writes JSON writes null, never NaN or Infinity."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest

from crowdexp.cli import main
from crowdexp.jsonio import dumps, strict


def _strict_loads(text: str):
    """json.loads that fails on NaN, Infinity and -Infinity (as jq or JavaScript would)."""

    def refuse(name):
        raise ValueError(f"non-standard JSON constant {name}")

    return json.loads(text, parse_constant=refuse)


def test_strict_replaces_non_finite_floats_everywhere():
    obj = {
        "a": math.nan,
        "b": [1.0, math.inf, (-math.inf, 2)],
        "c": {"d": np.float32("nan"), "e": np.float64(0.5), "f": np.int64(3)},
        "g": np.array([1.0, np.nan]),
        "h": True,
        "i": "nan",
    }
    assert strict(obj) == {
        "a": None,
        "b": [1.0, None, [None, 2]],
        "c": {"d": None, "e": 0.5, "f": 3},
        "g": [1.0, None],
        "h": True,
        "i": "nan",
    }
    assert _strict_loads(dumps(obj))["c"] == {"d": None, "e": 0.5, "f": 3}
    with pytest.raises(ValueError):
        _strict_loads(json.dumps({"a": math.nan}))  # the default json output is not strict


def test_evaluate_prints_strict_json(capsys):
    # 3 decisions are too few for anyone to arrive: time_to_goal is undefined (NaN inside)
    args = ["evaluate", "policy=orca", "scenario=circle6", "max_steps=3", "episodes=1"]
    assert main(args) == 0
    doc = _strict_loads(capsys.readouterr().out)
    assert doc["sampled"]["success_rate"] == 0.0
    assert doc["sampled"]["time_to_goal"] is None
