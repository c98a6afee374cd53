"""The contract of a parameter on its field (crowdexp.params): hand-worked cases of the one
validator, the override check that reads the same contract, inheritance, a registered option's
own rules, and that one ``crowdexp train`` converts its config once."""

from __future__ import annotations

import math
from dataclasses import dataclass

import pytest

from crowdexp.config import RunConfig
from crowdexp.errors import ConfigError
from crowdexp.params import (
    Rule,
    check_fields,
    check_override,
    contracts,
    param,
    rules,
)


@dataclass
class Inner:
    rate: float = param(0.5, "a rate", gt=0, le=1)
    free: float = 1.0  # no rule: finite only


@dataclass
class Toy:
    count: int = param(3, "how many", ge=1, le=10, also=(-1,))
    name: str = param("a", "a name", choices=("a", "b"))
    widths: list[int] = param(factory=lambda: [4, 4], doc="widths", ge=1, le=64, min_items=1)
    limit: float | None = param(None, "optional", gt=0, inf_ok=True)
    flag: bool = param(False, "a switch")
    inner: Inner = param(factory=Inner, doc="nested")


def test_contract_is_read_from_the_field():
    c = contracts(Toy)
    assert (c["count"].kind, c["count"].rule) == ("int", Rule("int", ge=1, le=10, also=(-1,)))
    assert (c["widths"].kind, c["widths"].item, c["widths"].rule.kind) == ("list", "int", "int")
    assert c["limit"].optional and c["limit"].rule.inf_ok
    assert contracts(Toy)["count"].doc == "how many"
    assert rules(Toy) == {"count": c["count"].rule, "widths": c["widths"].rule,
                          "limit": c["limit"].rule,
                          "inner.rate": Rule("float", gt=0, le=1)}  # fmt: skip
    check_fields(Toy())  # the defaults keep their own contract


@pytest.mark.parametrize(
    "values, message",
    [
        ({"count": 0}, "x.count=0 is out of range; allowed: an integer in [1, 10] or -1"),
        ({"count": 2.0}, "x.count=2.0 is not an integer"),
        ({"count": True}, "x.count=True is not an integer"),
        ({"name": "c"}, "x.name='c' is not known; allowed values: a, b"),
        ({"widths": []}, "x.widths=[] is empty"),
        ({"widths": [4, 65]}, "x.widths=[4, 65]: the item 65 is refused"),
        ({"limit": 0.0}, "x.limit=0.0 is out of range; allowed: a number (inf allowed) > 0"),
        ({"limit": math.nan}, "x.limit=nan is out of range"),
        ({"flag": "yes"}, "x.flag='yes' is not a boolean"),
        (
            {"inner": Inner(rate=1.5)},
            "x.inner.rate=1.5 is out of range; allowed: a finite number in (0, 1]",
        ),  # fmt: skip
        ({"inner": Inner(free=math.inf)}, "x.inner.free=inf is out of range; allowed: a finite"),
    ],
)
def test_the_validator_refuses_with_one_line_naming_key_and_rule(values, message):
    with pytest.raises(ConfigError) as e:
        check_fields(Toy(**values), "x.")
    assert str(e.value).startswith(message), str(e.value)


def test_allowed_values_pass():
    check_fields(Toy(count=-1, name="b", widths=[1, 64], limit=math.inf, flag=True), "x.")


@pytest.mark.parametrize(
    "key, value, ok",
    [
        ("count", 10, True), ("count", 11, False), ("count", "abc", False), ("count", 1.5, False),
        ("limit", "inf", True), ("limit", ".inf", True), ("limit", None, True),
        ("flag", "true", True), ("flag", "maybe", False), ("name", 5, False),
        ("widths", [1, 2], True), ("widths", 3, False), ("widths", [0], False),
    ],
)  # fmt: skip
def test_an_override_is_checked_against_the_same_contract(key, value, ok):
    contract = contracts(Toy)[key]
    if ok:
        check_override(key, value, contract)
    else:
        with pytest.raises(ConfigError, match=key):
            check_override(key, value, contract)


def test_a_subclass_inherits_its_parents_contracts():
    @dataclass
    class More(Inner):
        extra: int = param(2, "extra", ge=0)

    assert contracts(More)["rate"].rule == contracts(Inner)["rate"].rule
    with pytest.raises(ConfigError, match="rate=2.0 is out of range"):
        check_fields(More(rate=2.0))

    @dataclass
    class NewDefault(Inner):
        rate: float = 0.25  # a new default only: the parent's rule and doc stay

    assert contracts(NewDefault)["rate"].rule == Rule("float", gt=0, le=1)
    assert contracts(NewDefault)["rate"].doc == "a rate"
    with pytest.raises(ConfigError, match="rate=0.0 is out of range"):
        check_fields(NewDefault(rate=0.0))


def test_every_run_field_has_a_doc():
    """--help reads the docs from the contracts: no field of a run is undocumented."""
    from crowdexp.config import CHOICE_GROUPS
    from crowdexp.registry import options

    missing = [k for k, c in contracts(RunConfig).items() if not c.doc
               and k not in ("scenario", "perception", "frame", "dynamics", "reward", "model",
                             "ppo")]  # fmt: skip
    for group in (*CHOICE_GROUPS,):
        for opt in options(group).values():
            missing += [f"{group}.{k}" for k, c in contracts(opt.config).items()
                        if not c.doc and k != "kind"]  # fmt: skip
    for cls, prefix in ((RunConfig().model.__class__, "model"), (RunConfig().ppo.__class__, "ppo")):
        missing += [f"{prefix}.{k}" for k, c in contracts(cls).items() if not c.doc]
    assert missing == []


def test_one_train_command_converts_its_config_once(monkeypatch, tmp_path):
    """One job's config becomes a RunConfig once; it is validated twice: before Hydra writes
    anything (every job of a multirun first) and by ``train()`` itself, which checks whatever it
    is given (the Python API's route; under a millisecond)."""
    import crowdexp.runs.train
    from crowdexp.cli import main

    calls = []
    real = RunConfig.validate
    monkeypatch.setattr(RunConfig, "validate", lambda self: (calls.append(1), real(self))[1])

    def fake(cfg, run_dir, on_iteration=None, stop=None):
        return {"run_dir": str(run_dir), "sampled": {}}

    monkeypatch.setattr(crowdexp.runs.train, "_train", fake)
    monkeypatch.chdir(tmp_path)
    assert main(["train", "+dynamics=polar_vel", "ppo.iterations=1", "progress=false"]) == 0
    assert len(calls) == 2
