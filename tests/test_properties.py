"""Property-based tests (hypothesis): bad input generated from the schema itself, for every
command.

The schema is walked, not listed: every numeric key of :class:`crowdexp.config.RunConfig` and of
every registered option's config dataclass (``perception.n_rays`` with ``perception=rays``), and
every numeric option of each command's options dataclass (its ``RULES``). Values: extreme
integers, non-finite floats, text of the wrong type, values just outside the key's rule and
values at its bounds; path keys get hostile paths (too long, a file, a device, a symlink loop,
a system directory, empty, escaping the sweep directory); ``train`` also combines them with the
Hydra flags (``--cfg job``, ``-m``, ``seeds=N``, ``--help``).

The property: exit 0 with a sane run (every number within its rule), or exit 2 with one
``error:`` line naming the key, the value and what is allowed; never a traceback or "a bug"
(exit 1), never a file outside the run's own directory. Training itself is replaced by a stub
that records the run (everything before it, Hydra included, is real), so one example costs
one or two Hydra compositions.
"""

from __future__ import annotations

import dataclasses
import os
import tempfile
import typing
from contextlib import contextmanager
from pathlib import Path

from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from crowdexp.cli import main
from crowdexp.config import CHOICE_GROUPS, RunConfig
from crowdexp.params import Rule, rules
from crowdexp.registry import options

TINY = ["ppo.iterations=2", "max_steps=12", "scenario=circle6", "ppo.num_envs=1",
        "progress=false"]  # fmt: skip
SETTINGS = settings(max_examples=12, deadline=None, derandomize=True, database=None,
                    suppress_health_check=[HealthCheck.function_scoped_fixture])  # fmt: skip


# ------------------------------------------------------------------------------- the schema
def _numeric_fields(cls, prefix: str = "") -> dict[str, type]:
    """``{key: int | float}`` of a dataclass's numeric fields, nested dataclasses walked."""
    hints = typing.get_type_hints(cls)
    out = {}
    for f in dataclasses.fields(cls):
        hint = hints.get(f.name)
        default = f.default_factory() if f.default_factory is not dataclasses.MISSING else f.default
        if dataclasses.is_dataclass(default):
            out.update(_numeric_fields(type(default), f"{prefix}{f.name}."))
        elif hint in (int, float):
            out[f"{prefix}{f.name}"] = hint
    return out


def run_keys() -> list[tuple[str, type, list[str]]]:
    """(key, type, the group choice it needs) of every numeric run key, options included."""
    keys = {k: (t, []) for k, t in _numeric_fields(RunConfig).items()}
    for group in CHOICE_GROUPS:
        for name, opt in options(group).items():
            for k, t in _numeric_fields(opt.config, f"{group}.").items():
                keys.setdefault(k, (t, [f"{group}={name}"]))
    return sorted((k, t, choice) for k, (t, choice) in keys.items())


RUN_KEYS = run_keys()


def run_rules() -> dict[str, Rule]:
    """``{key: Rule}`` of the run and of every registered option, read from the contracts."""
    out = rules(RunConfig)
    for group in CHOICE_GROUPS:
        for opt in options(group).values():
            out.update(rules(opt.config, f"{group}."))
    return out


RULES = run_rules()


def _command_schemas() -> dict[str, tuple[list[str], type, dict]]:
    from crowdexp.commands.analyze import RewardModelOptions
    from crowdexp.commands.bench import BenchOptions
    from crowdexp.commands.evaluate import EvaluateOptions
    from crowdexp.commands.figures import RenderOptions
    from crowdexp.commands.run import StudyOptions
    from crowdexp.commands.show import ShowOptions
    from crowdexp.commands.sweep import SweepOptions
    from crowdexp.commands.validate import ValidateOptions

    return {  # command line before the generated option, schema, its rules
        "evaluate": (["evaluate", "policy=orca"], EvaluateOptions, rules(EvaluateOptions)),
        "bench": (["bench", "quick=true"], BenchOptions, rules(BenchOptions)),
        "show": (["show"], ShowOptions, rules(ShowOptions)),
        "render": (["render", "nowhere"], None, rules(RenderOptions)),
        "analyze": (["analyze", "reward-model", "--no-figures"], RewardModelOptions,
                    rules(RewardModelOptions)),
        "validate": (["validate", "fd"], ValidateOptions, rules(ValidateOptions)),
        "sweep": (["sweep"], SweepOptions, rules(SweepOptions)),
        "run": (["run", "experiment=study_small", "dry_run=true"], StudyOptions,
                rules(StudyOptions)),
    }  # fmt: skip


COMMAND_KEYS = [(c, k, r) for c, (_, _, rules) in _command_schemas().items()
                for k, r in rules.items()]  # fmt: skip


# ------------------------------------------------------------------------------------ values
NOT_NUMBERS = ["abc", "1e", "0x1G", "{a:1}", "true", "''", "1,,2", "[1,[2]]"]


def bad_values(rule: Rule | None, kind: type) -> st.SearchStrategy[str]:
    """Text that ``rule`` must refuse: wrong type, non-finite, extreme or just out of range."""
    values = [*NOT_NUMBERS, "nan", "-inf", ".nan", "1e400", "-1e400"]
    if rule is None or not rule.inf_ok:
        values.append("inf")
    if kind is int or (rule and rule.kind == "int"):
        values += ["1.5", "1e3", str(10**20), str(-(10**20)), str(2**63)]
    if rule is not None:
        if rule.le is not None:
            values.append(_num(rule, rule.le * 10 + 1))
        if rule.lt is not None:
            values.append(_num(rule, rule.lt))
        if rule.ge is not None and rule.ge - 1 not in rule.also:
            values.append(_num(rule, rule.ge - 1 if rule.kind == "int" else rule.ge - 0.5))
        if rule.gt is not None:
            values.append(_num(rule, rule.gt))
    return st.sampled_from(values)


def good_values(rule: Rule | None, key: str) -> st.SearchStrategy[str]:
    """Text within ``rule`` (its bounds and a value between them)."""
    if rule is None:
        return st.sampled_from(["1", "0.5"])
    low = rule.ge if rule.ge is not None else (rule.gt + 1e-3 if rule.gt is not None else -5)
    high = rule.le if rule.le is not None else (rule.lt - 1e-3 if rule.lt is not None else 100)
    if key in ("seeds", "n_jobs"):
        high = min(high, 2)  # a sane multirun, not thousands of jobs
    values = [low, high, (low + high) / 2]
    return st.sampled_from([_num(rule, v) for v in values if rule.ok(_cast(rule, v))])


def _cast(rule: Rule, x: float):
    return int(x) if rule.kind == "int" else float(x)


def _num(rule: Rule, x: float) -> str:
    return str(int(x)) if rule.kind == "int" else repr(float(x))


# ---------------------------------------------------------------------------------- harness
@contextmanager
def sandbox():
    """A fresh directory as the working directory; yields it (``work/`` inside ``root``)."""
    old = os.getcwd()
    with tempfile.TemporaryDirectory() as root:
        work = Path(root) / "work"
        work.mkdir()
        os.chdir(work)
        try:
            yield Path(root)
        finally:
            os.chdir(old)


def files(root: Path) -> set[Path]:
    return {p for p in root.rglob("*")}


def check(code: int, err: str, key: str, value: str) -> None:
    """The property of one invocation."""
    lines = [x for x in err.splitlines() if x.strip() and not x.startswith("note:")]
    assert code in (0, 2), (key, value, code, err[-500:])
    assert "Traceback" not in err and "(a bug" not in err, (key, value, err[-500:])
    if code == 2:
        assert len(lines) == 1 and lines[0].startswith("error:"), (key, value, err[-500:])
        named = key.split(".")[-1] in lines[0] or (value and value[:30] in lines[0])
        assert named, (key, value, lines[0])  # the key, or for a positional path the path


def invoke(capsys, argv: list[str]) -> tuple[int, str, str]:
    code = main(argv)
    out, err = capsys.readouterr()
    return code, out, err


# ------------------------------------------------------------------------------- properties
@SETTINGS
@given(data=st.data())
def test_train_numbers_from_the_schema(data, stub_training, capsys):
    key, kind, choice = data.draw(st.sampled_from(RUN_KEYS), label="key")
    rule = RULES.get(key)
    good = data.draw(st.booleans(), label="in range")
    value = data.draw(good_values(rule, key) if good else bad_values(rule, kind), label="value")
    flags = data.draw(st.sampled_from([[], ["--cfg", "job"]]), label="flags")
    with sandbox() as root:
        before = files(root)
        stub_training.clear()
        code, _, err = invoke(capsys, ["train", *TINY, *choice, f"{key}={value}", *flags])
        check(code, err, key, value)
        if not good:
            assert code == 2, (key, value, "accepted")
        new = files(root) - before
        runs = [d.resolve() for _, d in stub_training]
        if code == 0 and not flags:
            ((cfg, _),) = stub_training
            if rule is not None:
                rule.check(key, _value(cfg, key))  # a sane run: the value within its rule
        assert all(any(p.resolve().is_relative_to(r) or p.resolve() in r.parents for r in runs)
                   for p in new), (key, value, sorted(map(str, new))[:5])  # fmt: skip


def override_forms(key: str, bad: str) -> list[str]:
    """Hydra's override grammar on one key of the schema, each form a refusal: removing it
    (``~key``), adding it again (``+key=1``), forcing a bad value (``++key=<bad>``), adding an
    unknown key beside it (``+key_x=1``, ``++key_x=1``)."""
    return [f"~{key}", f"+{key}=1", f"++{key}={bad}", f"+{key}_x=1", f"++{key}_x=1"]


@settings(SETTINGS, max_examples=15)
@given(data=st.data())
def test_train_refuses_every_override_form_on_the_schema(data, stub_training, capsys):
    """Removing, re-adding or inventing a key of a structured config is one line naming it,
    never OmegaConf's or Hydra's own message (``Key 'x' not in 'PPOConfig'``)."""
    key, kind, choice = data.draw(st.sampled_from(RUN_KEYS), label="key")
    bad = data.draw(bad_values(RULES.get(key), kind), label="bad value")
    override = data.draw(st.sampled_from(override_forms(key, bad)), label="override")
    with sandbox() as root:
        before = files(root)
        code, _, err = invoke(capsys, ["train", *TINY, *choice, override, "--cfg", "job"])
        check(code, err, key, override)
        assert code == 2, (override, "accepted")
        assert "not in '" not in err and "full_key" not in err, err
        assert "allowed" in err or "Either remove + prefix" in err, err  # says what to type
        assert files(root) == before and stub_training == []


def _value(cfg, key: str):
    node = cfg
    for part in key.split("."):
        node = getattr(node, part)
    return node


def _hostile_paths(root: Path) -> list[str]:
    (root / "a_file").write_text("x")
    loop = root / "loop"
    if not loop.is_symlink():
        loop.symlink_to(loop)
    return ["", "a" * 300, "/".join(["d" * 200] * 25), str(root / "a_file"),
            str(root / "a_file" / "below"), "/dev/null", str(loop / "x"), "/proc/self",
            "/sys/kernel", "/dev/shm/crowdexp_x"]  # fmt: skip


PATH_KEYS = [(["run_dir"], []), (["out_root"], []), (["hydra.run.dir"], []),
             (["hydra.sweep.dir"], ["-m", "seed=0,1"]),
             (["hydra.sweep.subdir"], ["-m", "seed=0,1"])]  # fmt: skip


@settings(SETTINGS, max_examples=8)
@given(data=st.data())
def test_train_hostile_paths(data, stub_training, capsys):
    keys, flags = data.draw(st.sampled_from(PATH_KEYS), label="key")
    with sandbox() as root:
        paths = _hostile_paths(root)
        if keys == ["hydra.sweep.subdir"]:
            paths += ["../../x", "/tmp/elsewhere", "a/../../b"]
        value = data.draw(st.sampled_from(paths), label="path")
        before = files(root)
        code, _, err = invoke(capsys, ["train", *TINY, f"{keys[0]}={value}", *flags])
        check(code, err, keys[0], value)
        assert code == 2, (keys[0], value, "accepted a hostile path")
        assert files(root) == before, "a refused command wrote files"


FLAG_SETS = [["seeds=3", "--cfg", "job"], ["-m", "seed=0,1", "--cfg", "job"],
             ["seeds=3", "--help"], ["-m", "seed=0,1", "--help"], ["seeds=2", "--cfg", "hydra"],
             ["-m", "seed=0,1", "dynamics=cart_vel,polar_vel", "--cfg", "job"]]  # fmt: skip


@settings(SETTINGS, max_examples=6)
@given(data=st.data())
def test_train_hydra_flags_with_good_and_bad_values(data, stub_training, capsys):
    flags = data.draw(st.sampled_from(FLAG_SETS), label="flags")
    key, kind, choice = data.draw(st.sampled_from(RUN_KEYS), label="key")
    bad = data.draw(st.booleans(), label="bad")
    value = data.draw(bad_values(RULES.get(key), kind) if bad else good_values(RULES.get(key), key))
    with sandbox() as root:
        before = files(root)
        code, out, err = invoke(capsys, ["train", *choice, f"{key}={value}", *flags])
        check(code, err, key, value)
        if bad:
            assert code == 2, (flags, key, value, "accepted")
        assert files(root) == before and stub_training == [], "--cfg/--help ran or wrote"


@settings(SETTINGS, max_examples=25)
@given(data=st.data())
def test_every_command_refuses_bad_numbers_of_its_options(data, capsys):
    command, key, rule = data.draw(st.sampled_from(COMMAND_KEYS), label="key")
    prefix = _command_schemas()[command][0]
    value = data.draw(bad_values(rule, int if rule.kind == "int" else float), label="value")
    with sandbox() as root:
        before = files(root)
        code, _, err = invoke(capsys, [*prefix, f"{key}={value}"])
        check(code, err, key, value)
        assert code == 2, (command, key, value, "accepted")
        assert files(root) == before


def test_the_schema_walk_finds_every_option():
    keys = {k for k, _, _ in RUN_KEYS}
    assert {"ppo.lr", "reward.e_w", "perception.n_rays", "scenario.half_size", "seed",
            "threads"} <= keys  # fmt: skip
    assert len(RUN_KEYS) >= 40 and len(COMMAND_KEYS) >= 30, (len(RUN_KEYS), len(COMMAND_KEYS))


COMMAND_PATHS = [  # (command line before the path, the path option)
    (["bench", "quick=true"], "out"), (["figures"], "out"), (["figures"], "tables"),
    (["figures"], "roots"), (["analyze", "reward-model", "--no-figures"], "out_dir"),
    (["analyze", "study"], "results"), (["analyze", "study"], "out"), (["validate", "fd"], "out"),
    (["show", "scenario=circle6"], "out"), (["sweep", "trials=1"], "dir"),
    (["sweep", "trials=1"], "storage"), (["run", "experiment=study_small", "dry_run=true"],
    "results"), (["run", "experiment=study_small", "dry_run=true"], "out_root"),
    (["evaluate", "episodes=1"], "run_dir"), (["render"], "run_dirs"),
]  # fmt: skip


@settings(SETTINGS, max_examples=15)
@given(data=st.data())
def test_every_command_refuses_hostile_paths(data, capsys):
    prefix, key = data.draw(st.sampled_from(COMMAND_PATHS), label="option")
    with sandbox() as root:
        paths = [p for p in _hostile_paths(root) if p not in ("", "/dev/null")]
        if key in ("out", "storage", "run_dir", "run_dirs") or prefix[0] == "show":
            paths.remove(str(root / "a_file"))  # a file is what these name (or a clear error)
        if prefix[:2] == ["analyze", "study"] and key == "out":
            paths.remove(str(root / "a_file" / "below"))  # results= (absent here) is named first
        value = data.draw(st.sampled_from(paths), label="path")
        before = files(root)
        arg = f"{key}=[{value}]" if key in ("roots", "run_dirs") else f"{key}={value}"
        code, _, err = invoke(capsys, [*prefix, arg])
        check(code, err, key, value)
        assert code == 2, (prefix, key, value, "accepted a hostile path")
        assert files(root) == before
