"""The contract of a parameter, kept on its config field: type, default, one-line doc and rule.

Every config dataclass of a run (and every command's options dataclass) declares its fields
with :func:`param`::

    @dataclass
    class PPOConfig:
        lr: float = param(8.75e-5, "Adam learning rate", gt=0, le=1)
        epochs: int = param(20, "passes over the live samples per iteration", ge=1, le=10_000)
        activation: str = param("tanh", "hidden activation", choices=("tanh", "relu"))
        layers: list[int] = param(factory=lambda: [64, 64], doc="hidden widths",
                                  ge=1, le=65_536, min_items=1)

The type is the annotation; the rule's bounds (``ge``/``gt``/``le``/``lt``, ``inf_ok``,
``also``) hold for a number and for each item of a list; ``choices`` (values or a function
returning them) and ``check`` (``check(key, value)``, raising ConfigError) cover names and
paths. :func:`check_fields` walks a config tree and checks every field against its contract,
so an option a user registers gets its own rules read the same way; a float field without a
rule must still be finite. :func:`check_override` checks one ``key=value`` of the command line
against the same contract before Hydra merges it (so ``ppo.lr=abc`` names the key and the
range). Every message reads ``<key>=<value> ...; allowed: ...``.
"""

from __future__ import annotations

import dataclasses
import functools
import math
import re
import typing
from collections.abc import Callable, Iterable
from dataclasses import dataclass
from typing import Any

from crowdexp.errors import ConfigError

MISSING = dataclasses.MISSING
SEED_MAX = 2**31 - 1
# Upper bounds: counts and sizes any machine can meet (memory beyond them: crowdexp.memory).
# Reward scales stay <= 1e6 and v_0 <= 10 m/s so that every term stays finite in float32:
# |v - v_0|^c_e <= 12^10 = 6.2e10, times 1e6, summed over 10^5 decisions, is < 1e22 << 3.4e38.
SCALE_MAX = 1e6
COUNT_MAX = 1_000_000
MAX_WIDTH = 65_536  # a hidden layer's width
SEED = dict(ge=0, le=SEED_MAX)  # the rule of a seed
STEPS = dict(ge=1, le=100_000)  # decisions per episode (T_max)
N_JOBS = dict(ge=1, le=4096, also=(-1,))  # parallel jobs; -1: one per core
BOOL_TEXT = {"true": True, "false": False, "yes": True, "no": False, "1": True, "0": False}
NAME_RE = re.compile(r"[A-Za-z0-9][A-Za-z0-9_.+-]*")


# ------------------------------------------------------------------------------------- rules
@dataclass(frozen=True)
class Rule:
    """A number's type and range: ``kind`` int | float, bounds ``ge``/``gt``/``le``/``lt``.

    Floats must be finite unless ``inf_ok`` (NaN never passes); ``also`` lists extra allowed
    values outside the range (``n_jobs=-1``).
    """

    kind: str = "float"
    ge: float | None = None
    gt: float | None = None
    le: float | None = None
    lt: float | None = None
    inf_ok: bool = False
    also: tuple = ()

    def allowed(self) -> str:
        what = "an integer" if self.kind == "int" else "a finite number"
        if self.inf_ok:
            what = "a number (inf allowed)"
        low = self.ge if self.ge is not None else self.gt
        high = self.le if self.le is not None else self.lt
        if low is not None and high is not None:
            left, right = "[("[self.ge is None], "])"[self.le is None]
            text = f"{what} in {left}{_g(low)}, {_g(high)}{right}"
        elif low is not None:
            text = f"{what} {'>=' if self.ge is not None else '>'} {_g(low)}"
        elif high is not None:
            text = f"{what} {'<=' if self.le is not None else '<'} {_g(high)}"
        else:
            text = what
        if self.also:
            text += " or " + ", ".join(_g(a) for a in self.also)
        return text

    def ok(self, x: float) -> bool:
        if x in self.also:
            return True
        if isinstance(x, float) and (math.isnan(x) or (math.isinf(x) and not self.inf_ok)):
            return False
        return not (
            (self.ge is not None and x < self.ge)
            or (self.gt is not None and x <= self.gt)
            or (self.le is not None and x > self.le)
            or (self.lt is not None and x >= self.lt)
        )

    def check(self, key: str, value: Any) -> None:
        """Raise ConfigError unless ``value`` (a parsed number) has this type and range."""
        if self.kind == "int" and (isinstance(value, bool) or not isinstance(value, int)):
            raise ConfigError(f"{key}={value!r} is not an integer; allowed: {self.allowed()}")
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            raise ConfigError(f"{key}={value!r} is not a number; allowed: {self.allowed()}")
        if not self.ok(value):
            raise ConfigError(f"{key}={value!r} is out of range; allowed: {self.allowed()}")


def _g(x) -> str:
    return f"{x:g}" if isinstance(x, float) else str(x)


def Int(**kw) -> Rule:  # noqa: N802 - reads like a type
    return Rule("int", **kw)


# ------------------------------------------------------------------------------ declaring
def param(default: Any = MISSING, doc: str = "", *, factory: Callable | None = None,
          ge=None, gt=None, le=None, lt=None, inf_ok: bool = False, also: tuple = (),
          choices: Iterable | Callable[[], Iterable] | None = None,
          check: Callable[[str, Any], Any] | None = None,
          min_items: int | None = None) -> Any:  # fmt: skip
    """A dataclass field with its contract in ``metadata`` (see the module docstring)."""
    bounds = dict(ge=ge, gt=gt, le=le, lt=lt)
    meta = {"doc": doc}
    if any(v is not None for v in bounds.values()) or inf_ok or also:
        meta["bounds"] = {**bounds, "inf_ok": inf_ok, "also": tuple(also)}
    if choices is not None:
        meta["choices"] = choices
    if check is not None:
        meta["check"] = check
    if min_items is not None:
        meta["min_items"] = min_items
    if factory is not None:
        return dataclasses.field(default_factory=factory, metadata=meta)
    return dataclasses.field(default=default, metadata=meta)


@dataclass(frozen=True)
class Contract:
    """What one field accepts, resolved from its annotation and :func:`param` metadata.

    ``kind``: int | float | bool | str | list | dict | other; ``item``: the kind of a list's
    items; ``optional``: null is allowed (``int | None``).
    """

    name: str
    kind: str
    item: str | None = None
    optional: bool = False
    rule: Rule | None = None
    doc: str = ""
    choices: Any = None
    check: Callable | None = None
    min_items: int | None = None

    def allowed(self) -> str:
        if self.kind == "list":
            what = f"a list {self.name}=[a,b]"
            if self.rule:
                what += f" of {self.rule.allowed()} items"
            return what + (" (not empty)" if self.min_items else "")
        if self.rule:
            return self.rule.allowed()
        if self.choices is not None:
            return ", ".join(map(str, sorted(self._choices())))
        return {"bool": "true, false", "int": "an integer", "float": "a finite number"}.get(
            self.kind, "a value"
        )

    def _choices(self) -> list:
        c = self.choices
        return list(c() if callable(c) else c)

    def validate(self, key: str, value: Any) -> None:
        """Raise ConfigError unless ``value`` (a typed value, not text) keeps the contract."""
        if value is None:
            if self.optional:
                return
            raise ConfigError(f"{key}=null: a value is required here; allowed: {self.allowed()}")
        if self.kind == "bool":
            if not isinstance(value, bool):
                raise ConfigError(f"{key}={value!r} is not a boolean; allowed: true, false")
        elif self.kind in ("int", "float"):
            (self.rule or Rule(self.kind)).check(key, value)
        elif self.kind == "list":
            if not isinstance(value, (list, tuple)):
                raise ConfigError(f"{key}={value!r} is not a list; allowed: {self.allowed()}")
            if self.min_items and len(value) < self.min_items:
                raise ConfigError(f"{key}={list(value)!r} is empty; allowed: {self.allowed()}")
            if self.item in ("int", "float"):
                rule = dataclasses.replace(self.rule or Rule(), kind=self.item)
                for v in value:
                    _item_check(key, value, v, rule)
        elif self.kind == "str" and not isinstance(value, str):
            raise ConfigError(f"{key}={value!r} is not text; allowed: {self.allowed()}")
        if self.choices is not None:
            allowed = self._choices()
            for v in value if self.kind == "list" else [value]:
                if v not in allowed:
                    raise ConfigError(
                        f"{key}={v!r} is not known; allowed values: "
                        f"{', '.join(map(str, sorted(allowed)))}"
                    )
        if self.check is not None:
            self.check(key, value)


def _item_check(key: str, value: list, item: Any, rule: Rule) -> None:
    try:
        rule.check(key, item)
    except ConfigError:
        raise ConfigError(
            f"{key}={list(value)!r}: the item {item!r} is refused; allowed: a list of "
            f"{rule.allowed()} items"
        ) from None


_KINDS = {int: "int", float: "float", bool: "bool", str: "str", list: "list", tuple: "list",
          dict: "dict"}  # fmt: skip


def _kind(hint) -> tuple[str, str | None, bool]:
    """(kind, item kind, optional) of a type hint."""
    args = typing.get_args(hint)
    optional = False
    if type(None) in args:  # X | None
        optional = True
        rest = [a for a in args if a is not type(None)]
        hint = rest[0] if len(rest) == 1 else Any
        args = typing.get_args(hint)
    origin = typing.get_origin(hint) or hint
    kind = _KINDS.get(origin, "other")
    item = _KINDS.get(args[0], "other") if kind == "list" and args else None
    return kind, item, optional


@functools.cache
def contracts(cls: type) -> dict[str, Contract]:
    """``{field: Contract}`` of a dataclass (its annotations and :func:`param` metadata)."""
    try:
        hints = typing.get_type_hints(cls)
    except Exception:  # noqa: BLE001 - unresolvable forward references: no type checks
        hints = {}
    out = {}
    for f in dataclasses.fields(cls):
        kind, item, optional = _kind(hints.get(f.name, Any))
        meta = f.metadata or _inherited(cls, f.name)
        rule = None
        if "bounds" in meta:
            rule = Rule(item if kind == "list" else kind, **meta["bounds"])
        out[f.name] = Contract(
            f.name, kind, item, optional, rule, meta.get("doc", ""), meta.get("choices"),
            meta.get("check"), meta.get("min_items"),
        )  # fmt: skip
    return out


def _inherited(cls: type, name: str):
    """The contract of field ``name`` in the nearest base class that declares one: a subclass
    that only changes a default (``n_agents: int = 50``) keeps its parent's rule."""
    for base in cls.__mro__[1:]:
        if dataclasses.is_dataclass(base):
            f = {f.name: f for f in dataclasses.fields(base)}.get(name)
            if f is not None and f.metadata:
                return f.metadata
    return {}


def rules(cls: type, prefix: str = "") -> dict[str, Rule]:
    """``{key: Rule}`` of every numeric field with a rule, nested dataclasses walked."""
    out = {}
    for f in dataclasses.fields(cls):
        c = contracts(cls)[f.name]
        default = f.default_factory() if f.default_factory is not MISSING else f.default
        if dataclasses.is_dataclass(default):
            out.update(rules(type(default), f"{prefix}{f.name}."))
        elif c.rule is not None:
            out[f"{prefix}{f.name}"] = c.rule
    return out


# ------------------------------------------------------------------------------- checking
def check_fields(obj: Any, prefix: str = "") -> None:
    """Every field of the dataclass ``obj`` (nested dataclasses walked) against its contract."""
    table = contracts(type(obj))
    for f in dataclasses.fields(obj):
        value = getattr(obj, f.name)
        key = f"{prefix}{f.name}"
        if dataclasses.is_dataclass(value):
            check_fields(value, key + ".")
        else:
            table[f.name].validate(key, value)


def check_override(key: str, value: Any, contract: Contract) -> None:
    """One ``key=value`` of a command line, as Hydra's grammar parsed it (``1.5``, ``abc``,
    ``[1,2]``, ``null``), against the field's contract, before Hydra merges it."""
    if contract.kind == "bool" and isinstance(value, str):
        value = parse_bool(key, value)
    elif contract.kind == "float" and isinstance(value, str):
        value = _float_text(value)
    elif contract.kind == "str" and value is not None and not isinstance(value, (list, dict)):
        value = str(value)  # Hydra reads `name=5` as 5; the field holds text
    elif contract.kind == "list" and contract.item == "str" and isinstance(value, list):
        value = [str(v) for v in value]
    contract.validate(key, value)


def _float_text(text: str):
    s = text.strip().lower().lstrip("+")
    if s in ("inf", ".inf", "nan", ".nan", "-inf", "-.inf"):
        return float(s.replace(".", ""))
    return text


def parse_bool(key: str, text: str) -> bool:
    """``true``/``false`` (also yes/no, 1/0, any case); ConfigError on anything else."""
    value = BOOL_TEXT.get(str(text).strip().lower())
    if value is None:
        raise ConfigError(f"{key}={text!r} is not a boolean; allowed: true, false")
    return value


def parse_number(key: str, text: str, rule: Rule):
    """The number ``text`` stands for, checked against ``rule`` (ConfigError naming both)."""
    s = str(text).strip()
    try:
        if rule.kind == "int":
            value = int(s)
        else:
            value = float(s.lstrip("+").replace(".inf", "inf").replace(".nan", "nan"))
    except ValueError:
        what = "an integer" if rule.kind == "int" else "a number"
        raise ConfigError(f"{key}={text!r} is not {what}; allowed: {rule.allowed()}") from None
    rule.check(key, value)
    return value


def check_name(key: str, value: str) -> str:
    """A name that becomes one path component: letters, digits, ``_ . + -``, no ``..``."""
    if not NAME_RE.fullmatch(str(value)) or ".." in str(value) or len(str(value)) > 100:
        raise ConfigError(
            f"{key}={value!r} is not a valid name; allowed: letters, digits and _ . + - "
            "(one path component, no '..', at most 100 characters)"
        )
    return str(value)


def check_device(key: str, device: str) -> None:
    """``cpu``, ``cuda`` or ``cuda:K``, and CUDA only where a device is available."""
    if not re.fullmatch(r"cpu|cuda(:\d+)?", str(device)):
        raise ConfigError(f"{key}={device!r} is not known; allowed values: cpu, cuda, cuda:K")
    if device.startswith("cuda"):
        import torch

        if not torch.cuda.is_available():
            raise ConfigError(f"{key}={device!r} but no CUDA device is available; allowed: cpu")
