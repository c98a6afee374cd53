"""Bad input on every route in, generated from the schema (``tests/test_properties.py`` drives
the command line itself): a preset of a ``--config-dir``, a config tree in ``$CROWDEXP_CONF``,
Hydra's output keys set by such a preset or tree, an experiment preset's overrides, a sweep's
``best/*.yaml``, the Python API (``with_values``, and a ``RunConfig`` edited by hand and given to
``train()``), and the simulator's and PettingZoo's constructors.

The property is the command line's: a value outside its field's contract is one line (or one
``ConfigError``) naming the key, and nothing is written; a value inside it gives a sane run (the
value within its rule). The keys and values are drawn from the same schema walk as
``test_properties``: every numeric key of the run and of every registered option.
"""

from __future__ import annotations

import dataclasses
import json
import math
import shutil
from pathlib import Path

import pytest
import yaml
from hypothesis import given, settings
from hypothesis import strategies as st

from crowdexp.config import RunConfig, with_values
from crowdexp.errors import ConfigError
from crowdexp.paths import CONF_DIR
from crowdexp.registry import options
from test_properties import (  # the schema walk, its values and the command line's harness
    RULES,
    RUN_KEYS,
    SETTINGS,
    TINY,
    _value,
    bad_values,
    check,
    files,
    good_values,
    invoke,
    sandbox,
)

ROUTE = settings(SETTINGS, max_examples=4)  # a route that composes with Hydra: seconds an example
FAST = settings(SETTINGS, max_examples=25)  # a route below the command line: milliseconds


def _tiny(key: str) -> list[str]:
    """The tiny run's overrides, less any of ``key`` (the route under test sets it)."""
    return [o for o in TINY if o.split("=", 1)[0] != key]


def _nested(key: str, value_text: str) -> str:
    """``a.b.c`` and a YAML value as the nested YAML mapping ``a: {b: {c: value}}``."""
    parts = key.split(".")
    lines = [f"{'  ' * i}{p}:" for i, p in enumerate(parts[:-1])]
    return "\n".join([*lines, f"{'  ' * (len(parts) - 1)}{parts[-1]}: {value_text}"]) + "\n"


def _draw(data, hyper_only: bool = False):
    """(key, its choice overrides, value text, whether it is within the key's rule)."""
    keys = [k for k in RUN_KEYS if not hyper_only or k[0].startswith(("ppo.", "model."))]
    key, kind, choice = data.draw(st.sampled_from(keys), label="key")
    rule = RULES.get(key)
    good = data.draw(st.booleans(), label="in range")
    value = data.draw(good_values(rule, key) if good else bad_values(rule, kind), label="value")
    return key, choice, value, good


def _sane(cfg: RunConfig, key: str) -> None:
    if RULES.get(key) is not None:
        RULES[key].check(key, _value(cfg, key))


def _train_property(code, err, key, value, good, runs, root, before):
    """The command line's property; a value within its own rule may still be refused by a rule
    between keys of its node (the ring's ``scenario.sides`` fixes its ``scenario.n_agents``),
    in one line naming that node."""
    if good and code == 2 and "." in key:
        lines = [x for x in err.splitlines() if x.strip() and not x.startswith("note:")]
        assert len(lines) == 1 and lines[0].startswith(f"error: {key.split('.')[0]}."), err
    else:
        check(code, err, key, value)
    if not good:
        assert code == 2, (key, value, "accepted")
    if code == 0:
        ((cfg, _),) = runs
        _sane(cfg, key)
    else:
        assert files(root) == before, (key, value, "a refused command wrote files")


# ------------------------------------------------------------------- presets and config trees
@ROUTE
@given(data=st.data())
def test_a_preset_of_a_config_dir(data, stub_training, capsys):
    """``--config-dir D +hostile=x`` with ``D/hostile/x.yaml`` a ``# @package _global_`` preset
    that sets the key."""
    key, choice, value, good = _draw(data)
    with sandbox() as root:
        (root / "cd" / "hostile").mkdir(parents=True)
        (root / "cd" / "hostile" / "x.yaml").write_text(
            "# @package _global_\n" + _nested(key, value)
        )
        before = files(root)
        stub_training.clear()
        argv = ["train", "--config-dir", str(root / "cd"), *_tiny(key), *choice, "+hostile=x"]
        code, _, err = invoke(capsys, argv)
        _train_property(code, err, key, value, good, stub_training, root, before)


@pytest.fixture(scope="module")
def conf_tree(tmp_path_factory) -> Path:
    """A copy of the package's config tree whose root config ends with the group ``hostile``
    (``hostile/x.yaml``, written by each example), for ``$CROWDEXP_CONF``."""
    tree = tmp_path_factory.mktemp("conf") / "conf"
    shutil.copytree(CONF_DIR, tree)
    root = (tree / "config.yaml").read_text()
    marker = "  - override hydra/help"
    assert marker in root
    (tree / "config.yaml").write_text(root.replace(marker, "  - hostile: x\n" + marker, 1))
    (tree / "hostile").mkdir()
    return tree


@ROUTE
@given(data=st.data())
def test_a_config_tree_in_crowdexp_conf(data, conf_tree, stub_training, capsys, monkeypatch):
    key, choice, value, good = _draw(data)
    monkeypatch.setenv("CROWDEXP_CONF", str(conf_tree))
    (conf_tree / "hostile" / "x.yaml").write_text("# @package _global_\n" + _nested(key, value))
    with sandbox() as root:
        before = files(root)
        stub_training.clear()
        code, _, err = invoke(capsys, ["train", *_tiny(key), *choice])
        _train_property(code, err, key, value, good, stub_training, root, before)


def _hostile_dirs(root: Path) -> list[str]:
    (root / "a_file").write_text("x")
    return ["''", "/proc/self/x", "/sys/x", json.dumps("a" * 300), str(root / "a_file"),
            str(root / "a_file" / "below")]  # fmt: skip


HYDRA_KEYS = ["hydra.run.dir", "hydra.output_subdir", "hydra.sweep.dir"]


@settings(SETTINGS, max_examples=6)
@given(data=st.data())
def test_hydra_output_keys_of_a_preset_or_a_tree(data, conf_tree, stub_training, capsys,
                                                 monkeypatch):  # fmt: skip
    """Hydra's own output keys set by a preset (not the command line) are checked as the
    command line's are, before Hydra creates or logs anything."""
    key = data.draw(st.sampled_from(HYDRA_KEYS), label="key")
    via_tree = data.draw(st.booleans(), label="CROWDEXP_CONF")
    with sandbox() as root:
        value = data.draw(st.sampled_from(_hostile_dirs(root)), label="path")
        preset = "# @package _global_\n" + _nested(key, value)
        argv = ["train", *TINY, *(["-m", "seed=0,1"] if key == "hydra.sweep.dir" else [])]
        if via_tree:
            monkeypatch.setenv("CROWDEXP_CONF", str(conf_tree))
            (conf_tree / "hostile" / "x.yaml").write_text(preset)
        else:
            monkeypatch.delenv("CROWDEXP_CONF", raising=False)
            (root / "cd" / "hostile").mkdir(parents=True)
            (root / "cd" / "hostile" / "x.yaml").write_text(preset)
            argv += ["--config-dir", str(root / "cd"), "+hostile=x"]
        before = files(root)
        code, _, err = invoke(capsys, argv)
        check(code, err, key, "")
        assert code == 2, (key, value, via_tree, "accepted a hostile path")
        assert files(root) == before and stub_training == [], (key, value, "wrote or ran")


def test_a_good_output_subdir_of_a_preset_is_kept(stub_training, capsys, tmp_path, monkeypatch):
    """The control: a preset's own ``hydra.output_subdir`` is where Hydra writes its files."""
    monkeypatch.chdir(tmp_path)
    (tmp_path / "cd" / "hostile").mkdir(parents=True)
    (tmp_path / "cd" / "hostile" / "x.yaml").write_text(
        "# @package _global_\nhydra:\n  output_subdir: hydra_files\n"
    )
    code, _, err = invoke(capsys, ["train", *TINY, "--config-dir", "cd", "+hostile=x"])
    assert code == 0, err
    ((_, run_dir),) = stub_training
    assert (run_dir / "hydra_files" / "config.yaml").is_file()
    assert not (run_dir / ".hydra").exists()


# --------------------------------------------------------------- experiment and sweep files
@ROUTE
@given(data=st.data())
def test_the_overrides_of_an_experiment_preset(data, conf_tree, capsys, monkeypatch):
    """``crowdexp run experiment=<name>`` of a preset whose overrides set the key."""
    key, choice, value, good = _draw(data)
    monkeypatch.setenv("CROWDEXP_CONF", str(conf_tree))
    (conf_tree / "hostile" / "x.yaml").write_text("# @package _global_\n{}\n")
    preset = {"kind": "train", "seeds": 1, "out_root": "outputs/experiments",
              "overrides": [f"{key}={value}"],
              "grids": {"only": {"overrides": [*_tiny(key), *choice], "axes": {}}}}  # fmt: skip
    (conf_tree / "experiment" / "hostile.yaml").write_text(yaml.safe_dump(preset))
    with sandbox() as root:
        before = files(root)
        code, out, err = invoke(capsys, ["run", "experiment=hostile", "dry_run=true"])
        check(code, err, key, value)
        if not good:
            assert code == 2, (key, value, "accepted")
        else:
            assert "1 runs" in out, out
        assert files(root) == before


@ROUTE
@given(data=st.data())
def test_a_best_file_of_a_sweep(data, capsys):
    """``crowdexp run ... hparams=<sweep dir>``: a ``best/<pair>.yaml`` whose value of a
    hyperparameter (typed ``values:`` or ``overrides:`` text) is out of its contract is one line
    naming the file and the key, before any run is listed or trained."""
    key, _, value, good = _draw(data, hyper_only=True)
    typed = data.draw(st.booleans(), label="values:")
    with sandbox() as root:
        best = root / "sw" / "best"
        best.mkdir(parents=True)
        if typed:
            text = "pair: polar_vel-egocentric\nvalues:\n" + f"  {key}: {value}\n"
        else:
            text = f"pair: polar_vel-egocentric\noverrides:\n- {json.dumps(f'{key}={value}')}\n"
        (best / "polar_vel-egocentric.yaml").write_text(text)
        before = files(root)
        argv = ["run", "experiment=study_small", f"hparams={root / 'sw'}", "grids=collision",
                "dry_run=true"]  # fmt: skip
        code, out, err = invoke(capsys, argv)
        check(code, err, key, value)
        if not good:
            assert code == 2 and "best/polar_vel-egocentric.yaml" in err, (key, value, err)
        assert files(root) == before


@pytest.mark.parametrize("text, words", [
    ("- 1\n- 2\n", ["not a best file"]),
    ("pair: cart_vel-egocentric\nvalues: {ppo.lr: 0.001}\n", ["names the pair", "cart_vel"]),
    ("values: {dynamics: cart_vel}\n", ["sets dynamics", "the study sets itself"]),
    ("values: {seed: 3}\n", ["sets seed"]),
    ("values: {ppo.lrr: 0.001}\n", ["unknown key", "ppo.lrr", "lr"]),
    ("overrides: ppo.lr=0.001\n", ["not a best file"]),
])  # fmt: skip
def test_a_best_file_that_is_not_one_is_refused_naming_it(text, words, capsys, tmp_path,
                                                          monkeypatch):  # fmt: skip
    monkeypatch.chdir(tmp_path)
    (tmp_path / "sw" / "best").mkdir(parents=True)
    (tmp_path / "sw" / "best" / "polar_vel-egocentric.yaml").write_text(text)
    code, _, err = invoke(capsys, ["run", "experiment=study_small", "hparams=sw", "dry_run=true"])
    assert code == 2 and err.count("\n") == 1, err
    assert "best/polar_vel-egocentric.yaml" in err and all(w in err for w in words), err


# --------------------------------------------------------------------------- the Python API
def _python_value(text: str):
    """The command line's text as the value a Python caller would pass (``nan`` a float)."""
    try:
        value = yaml.safe_load(text)
    except yaml.YAMLError:
        return text
    if isinstance(value, str) and value.lower().lstrip("+-.") in ("nan", "inf"):
        return float(value.replace(".", ""))
    if isinstance(value, str):
        try:
            return float(value) if "." in value or "e" in value.lower() else int(value)
        except ValueError:
            return value
    return value


def _set(cfg: RunConfig, key: str, value) -> None:
    node = cfg
    parts = key.split(".")
    for part in parts[:-1]:
        node = getattr(node, part)
    setattr(node, parts[-1], value)


def _in_rule(key: str, value) -> bool:
    """Whether ``value`` (a Python value) is within the key's contract."""
    rule = RULES.get(key)
    if rule is None:
        return isinstance(value, (int, float)) and not isinstance(value, bool) \
            and math.isfinite(value)  # fmt: skip
    try:
        rule.check(key, value)
        return True
    except ConfigError:
        return False


def _refusal(key: str, value, message: str) -> None:
    """A refusal is one line naming the key; a value within its own rule may only be refused by
    a rule between keys of its node (a layout that cannot fit, the ring's densities), naming
    that node, or (``threads``) by this machine's cores."""
    assert "\n" not in message, message
    if _in_rule(key, value):
        node = key.split(".")[0] + "."
        assert (node in message and "." in key) or key == "threads", (key, value, message)
    else:
        assert key.split(".")[-1] in message, (key, value, message)


def _typed(overrides: list[str]) -> dict:
    return {k: _python_value(v) for k, v in (o.split("=", 1) for o in overrides)}


@FAST
@given(data=st.data())
def test_with_values_checks_every_value(data):
    key, choice, text, _ = _draw(data)
    value = _python_value(text)
    base = with_values(RunConfig(), _typed(choice))
    try:
        cfg = with_values(base, {key: value})
    except ConfigError as e:
        _refusal(key, value, str(e))
        return
    assert _in_rule(key, value), (key, value, "accepted")
    _sane(cfg, key)


@FAST
@given(data=st.data())
def test_train_checks_a_config_edited_by_hand(data, stub_training):
    """``cfg.ppo.iterations = 0; train(cfg)`` is one ConfigError naming the key, and nothing
    is written: train() checks whatever it is given."""
    from crowdexp.runs.train import train

    key, choice, text, _ = _draw(data)
    value = _python_value(text)
    with sandbox() as root:
        cfg = with_values(RunConfig(), _typed([*_tiny(key), *choice]))
        cfg = dataclasses.replace(cfg, out_root=str(root / "work" / "runs"))
        _set(cfg, key, value)
        before = files(root)
        stub_training.clear()
        try:
            train(cfg)
        except ConfigError as e:
            _refusal(key, value, str(e))
            assert files(root) == before, (key, value, "a refused run wrote files")
            return
        assert _in_rule(key, value) and stub_training, (key, value, "accepted")
        _sane(cfg, key)


def test_train_refuses_zero_iterations_from_python(tmp_path):
    """The issue's example, by hand: no run directory that no command accepts."""
    from crowdexp.runs.train import train

    cfg = with_values(RunConfig(), {"scenario": "circle6", "out_root": str(tmp_path / "runs")})
    cfg.ppo.iterations = 0
    with pytest.raises(ConfigError, match=r"ppo\.iterations=0 is out of range"):
        train(cfg)
    assert list(tmp_path.iterdir()) == []


# ------------------------------------------------------------- the simulator and PettingZoo
def _option_numbers() -> list[tuple[str, str, str]]:
    """(group, option, field) of every numeric field of the simulator's option configs."""
    out = []
    for group in ("reward", "perception", "dynamics"):
        for name, opt in options(group).items():
            for f in dataclasses.fields(opt.config):
                if f.name != "kind" and f"{group}.{f.name}" in RULES:
                    out.append((group, name, f.name))
    return out


OPTION_NUMBERS = _option_numbers()
NON_NUMBERS = [math.nan, math.inf, -math.inf, "1", None, [1.0], True]


@FAST
@given(data=st.data())
def test_the_simulator_and_pettingzoo_check_their_configs(data):
    """A config built in Python and handed to ``CrowdEnv`` or the PettingZoo env is checked by
    the same contracts as the command line's (``CrowdEnv(reward=RewardConfig(c_c=nan))``)."""
    from crowdexp.pettingzoo.env import CrowdParallelEnv
    from crowdexp.sim.env import CrowdEnv
    from crowdexp.sim.scenarios import make_scenario

    group, name, field = data.draw(st.sampled_from(OPTION_NUMBERS), label="field")
    key = f"{group}.{field}"
    rule = RULES[key]
    values = [*NON_NUMBERS, 1e400 if rule.kind == "float" else 2**70]
    if rule.ge is not None:
        values.append(rule.ge - (1 if rule.kind == "int" else 0.5))
    if rule.le is not None:
        values.append(rule.le * 10 + 1)
    if rule.inf_ok:
        values = [v for v in values if not (isinstance(v, float) and math.isinf(v))]
    value = data.draw(st.sampled_from(values), label="value")
    if rule.kind == "float" and isinstance(value, float) and rule.ok(value):
        return  # within the rule after all (a bound of a half-open range)
    cfg = dataclasses.replace(options(group)[name].default(), **{field: value})
    pettingzoo = data.draw(st.booleans(), label="pettingzoo") and group != "dynamics"
    with pytest.raises(ConfigError) as e:
        if pettingzoo:
            CrowdParallelEnv("circle6", **{group: cfg})
        else:
            CrowdEnv(make_scenario("circle6"), **{group: cfg})
    assert "\n" not in str(e.value) and key in str(e.value), (key, value, str(e.value))


@pytest.mark.parametrize("arguments, key", [
    ({"seed": -1}, "seed"), ({"seed": 2**70}, "seed"), ({"seed": 1.5}, "seed"),
    ({"num_envs": 0}, "num_envs"), ({"max_steps": 10**9}, "max_steps"),
    ({"max_contact_rounds": 0}, "max_contact_rounds"),
])  # fmt: skip
def test_the_simulators_numbers_are_checked(arguments, key):
    from crowdexp.sim.env import CrowdEnv
    from crowdexp.sim.scenarios import make_scenario

    with pytest.raises(ConfigError, match=rf"^{key}=.*allowed: an integer"):
        CrowdEnv(make_scenario("circle6"), **arguments)


def test_a_numpy_integer_is_an_integer():
    import numpy as np

    from crowdexp.sim.env import CrowdEnv
    from crowdexp.sim.scenarios import make_scenario

    env = CrowdEnv(make_scenario("circle6"), seed=np.int64(3), num_envs=np.int32(2))
    assert env.num_envs == 2
