"""The search space of ``crowdexp sweep``: a YAML file of ``conf/sweep/``, changed by options.

The space is data, not code: ``conf/sweep/<space>.yaml`` (``space=<stem>``, default ``spec``,
SPEC section 9.1) or any YAML file (``space=path/to/file.yaml``) maps each searched name to the
config key it sets, its kind (``float`` | ``int`` | ``categorical``), its range ``low``/``high``
(``log: true`` for a log scale) or its ``choices``, and an optional ``transform``
(``one_minus``: the key gets ``1 - value``, so ``one_minus_gamma`` searches gamma near 1 on a
log scale; ``layers``: a choice ``64x64`` sets the key to ``[64, 64]``).

On the command line, in Hydra's override grammar (read by :mod:`crowdexp.commands.sweep` into
edits (:class:`Edit`) and settings: nothing here reads override text):

- ``space.<name>=[lo,hi]`` changes a range (a log range stays log), ``space.<name>=[a,b]`` the
  choices of a categorical, ``space.<name>=<value>`` fixes it (searched no more);
- ``space.<name>.<field>=<value>`` sets one field of an entry (``space.lr.log=false``),
  ``space.<name>={key: ...,kind: ...}`` replaces it, ``+space.<name>={...}`` adds one and
  ``~space.<name>`` drops one (its key keeps the value of the config);
- a run override of a searched key (``ppo.epochs=1``) pins it: searched no more, that value.

Every worker of a study must search the same space: the study stores :meth:`Space.describe`
and refuses workers that differ (:meth:`crowdexp.experiments.sweep.worker.Worker.open_study`).
"""

from __future__ import annotations

import dataclasses
import math
import re
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from crowdexp.config import Setting
from crowdexp.errors import ConfigError, first_lines

DEFAULT = "spec"  # conf/sweep/spec.yaml
KINDS = ("categorical", "float", "int")
TRANSFORMS = ("", "one_minus", "layers")
FIELDS = ("key", "kind", "low", "high", "log", "choices", "transform")
NAME_RE = re.compile(r"[A-Za-z_][A-Za-z0-9_]*")
# config keys the sweep sets itself (a searched key must not be one of them), and what to use
FORBIDDEN = {
    "dynamics": "pairs=",
    "frame": "pairs=",
    "run_dir": "dir=",
    "out_root": "dir=",
    "resume": "nothing (a trial always starts fresh)",
    "overwrite": "nothing (a trial always starts fresh)",
    "seeds": "nothing (one seed per trial)",
}


def layers(key: str) -> list[int]:
    """``"64x64x64"`` -> ``[64, 64, 64]``."""
    if not re.fullmatch(r"[1-9]\d*(x[1-9]\d*)*", str(key)):
        raise ConfigError(f"layer choice {key!r} must look like 64x64 (widths joined by x)")
    return [int(w) for w in str(key).split("x")]


# ------------------------------------------------------------------------------- one entry
@dataclass(frozen=True)
class Param:
    """One entry of the space: the config ``key`` it sets and how it is searched."""

    name: str
    key: str
    kind: str
    low: float | int | None = None
    high: float | int | None = None
    log: bool = False
    choices: tuple = ()
    transform: str = ""

    @classmethod
    def from_dict(cls, name: str, entry: Any, where: str) -> Param:
        """A checked Param from a YAML entry; one-line ConfigError naming ``where`` otherwise."""
        if not NAME_RE.fullmatch(name):
            raise ConfigError(f"{where}: name {name!r} is not valid; allowed: letters, digits, _")
        if not isinstance(entry, dict):
            raise ConfigError(
                f"{where}: {name}={entry!r} is not an entry; allowed: {{key: ..., kind: ..., "
                "low: ..., high: ...}} or {key: ..., kind: categorical, choices: [...]}"
            )
        unknown = [k for k in entry if k not in FIELDS]
        if unknown:
            raise ConfigError(
                f"{where}: unknown field {name}.{unknown[0]}; allowed fields: {', '.join(FIELDS)}"
            )
        key, kind = entry.get("key"), entry.get("kind")
        if not isinstance(key, str) or not re.fullmatch(r"\w+(\.\w+)*", key):
            raise ConfigError(
                f"{where}: {name}.key={key!r} is not a config key; allowed: e.g. ppo.lr"
            )
        if key.split(".")[0] in FORBIDDEN:
            raise ConfigError(
                f"{where}: {name}.key={key}: the sweep sets {key} itself; allowed: any other key "
                f"({FORBIDDEN[key.split('.')[0]]})"
            )
        if kind not in KINDS:
            raise ConfigError(
                f"{where}: {name}.kind={kind!r} is not known; allowed values: {', '.join(KINDS)}"
            )
        transform = entry.get("transform") or ""
        if transform not in TRANSFORMS:
            raise ConfigError(
                f"{where}: {name}.transform={transform!r} is not known; allowed values: "
                "one_minus, layers (or none)"
            )
        log = entry.get("log", False)
        if not isinstance(log, bool):
            raise ConfigError(f"{where}: {name}.log={log!r} is not a boolean; allowed: true, false")
        if kind == "categorical":
            choices = entry.get("choices")
            if not isinstance(choices, (list, tuple)) or not choices:
                raise ConfigError(
                    f"{where}: {name}.choices={choices!r} is not a list; allowed: a non-empty "
                    "list of values, e.g. [relu, tanh]"
                )
            if transform == "one_minus":
                raise ConfigError(
                    f"{where}: {name}.transform=one_minus needs a float; allowed: layers or none"
                )
            if transform == "layers":
                choices = [str(c) for c in choices]
                for c in choices:
                    _layer_choice(where, name, c)
            param = cls(name, key, kind, choices=tuple(choices), transform=transform)
        else:
            if transform == "layers":
                raise ConfigError(
                    f"{where}: {name}.transform=layers needs a categorical; allowed: one_minus "
                    "or none"
                )
            if transform == "one_minus" and kind != "float":
                raise ConfigError(
                    f"{where}: {name}.transform=one_minus needs a float; allowed: none"
                )
            low, high = (_number(where, f"{name}.{b}", entry.get(b), kind) for b in ("low", "high"))
            param = cls(name, key, kind, low=low, high=high, log=log, transform=transform)
        param.distribution(where)  # Optuna's own checks (low <= high, log needs low > 0)
        return param

    def distribution(self, where: str = "space"):
        """The Optuna distribution this entry searches."""
        from optuna.distributions import (
            CategoricalDistribution,
            FloatDistribution,
            IntDistribution,
        )

        try:
            if self.kind == "categorical":
                return CategoricalDistribution(list(self.choices))
            if self.kind == "int":
                return IntDistribution(self.low, self.high, log=self.log)
            return FloatDistribution(self.low, self.high, log=self.log)
        except ValueError as e:
            raise ConfigError(
                f"{where}: {self.name}=[{self.low},{self.high}]: {first_lines(e, 1)}; allowed: "
                "low <= high (and low > 0 on a log scale)"
            ) from None

    def fixed_value(self, where: str, value: Any) -> Any:
        """A value this entry may be fixed to (``space.<name>=<value>``), checked."""
        if self.kind == "categorical":
            if isinstance(value, (dict, list)) or value is None:
                raise ConfigError(f"{where}={value!r} is not one value; allowed: one value")
            if self.transform == "layers":
                layers(value)
                return str(value)
            return value
        return _number(where, where, value, self.kind)

    def value(self, value: Any) -> Any:
        """The config value that one value of this entry stands for (``one_minus``: 1 - value,
        ``layers``: ``64x64`` -> ``[64, 64]``, a float: a float)."""
        if self.transform == "one_minus":
            return 1.0 - float(value)
        if self.transform == "layers":
            return layers(value)
        if self.kind == "float":
            return float(value)
        return value

    def override(self, value: Any) -> str:
        """The override text that one value of this entry stands for (the trial's record)."""
        if self.transform == "one_minus":
            return f"{self.key}={1.0 - float(value)!r}"
        if self.transform == "layers":
            return f"{self.key}=[{','.join(str(w) for w in layers(value))}]"
        if self.kind == "float":
            return f"{self.key}={float(value)!r}"
        return f"{self.key}={value}"

    def as_dict(self) -> dict:
        out = {f.name: getattr(self, f.name) for f in dataclasses.fields(self) if f.name != "name"}
        out["choices"] = list(out["choices"])
        return out


def _layer_choice(where: str, name: str, choice: str) -> None:
    try:
        layers(choice)
    except ConfigError as e:
        raise ConfigError(f"{where}: {name}: {e}; allowed: e.g. 64x64") from None


def _number(where: str, key: str, value: Any, kind: str) -> float | int:
    """An int or a finite float; ConfigError naming ``key`` and what is allowed."""
    what = "an integer" if kind == "int" else "a finite number"
    ok = isinstance(value, int) if kind == "int" else isinstance(value, (int, float))
    if isinstance(value, str):  # text of the command line or a quoted YAML number
        try:
            value, ok = (int(value) if kind == "int" else float(value)), True
        except ValueError:
            ok = False
    if isinstance(value, bool) or not ok or not math.isfinite(value):
        prefix = "" if where == key else f"{where}: "
        raise ConfigError(f"{prefix}{key}={value!r} is not {what}; allowed: {what}")
    return int(value) if kind == "int" else float(value)


# ------------------------------------------------------------------------------------ files
def space_path(space: str) -> Path:
    """The YAML file of ``space=``: a file stem of ``conf/sweep/`` or a path to a YAML file."""
    from crowdexp.paths import conf_dir

    text = str(space).strip()
    if text.endswith((".yaml", ".yml")) or "/" in text:
        path = Path(text).expanduser()
        if not path.is_file():
            raise ConfigError(f"space={text!r}: no such file; allowed: a YAML file or {_stems()}")
        return path
    path = conf_dir() / "sweep" / f"{text}.yaml"
    if not re.fullmatch(r"[\w.+-]+", text) or not path.is_file():
        raise ConfigError(
            f"space={text!r} is not known; allowed values: {_stems()} or a .yaml path"
        )
    return path


def _stems() -> str:
    from crowdexp.paths import conf_dir

    return ", ".join(sorted(p.stem for p in (conf_dir() / "sweep").glob("*.yaml"))) or "none"


def load_space(space: str = DEFAULT) -> dict[str, Param]:
    """The entries of a space file, checked (name -> Param, in the file's order)."""
    from omegaconf import OmegaConf
    from omegaconf.errors import OmegaConfBaseException

    path = space_path(space)
    where = f"space file {path}"
    try:
        table = OmegaConf.to_container(OmegaConf.load(path), resolve=True)
    except (OSError, OmegaConfBaseException, ValueError) as e:  # yaml errors are ValueErrors
        raise ConfigError(f"{where} cannot be read: {first_lines(e, 1)}") from None
    if not isinstance(table, dict) or not table:
        raise ConfigError(f"{where}: no entries; allowed: name: {{key: ..., kind: ..., ...}}")
    params = {str(n): Param.from_dict(str(n), e, where) for n, e in table.items()}
    _check_unique(params, where)
    return params


def _check_unique(params: dict[str, Param], where: str) -> None:
    seen: dict[str, str] = {}
    for name, p in params.items():
        if p.key in seen:
            raise ConfigError(
                f"{where}: {name} and {seen[p.key]} both set {p.key}; allowed: one entry per key"
            )
        seen[p.key] = name


# ------------------------------------------------------------------------------------ space
@dataclass
class Space:
    """The searched hyperparameters (Optuna distributions) and the ones held fixed."""

    searched: dict = field(default_factory=dict)  # name -> optuna distribution
    fixed: dict = field(default_factory=dict)  # name -> value, from space.<name>=<value>
    pinned: list = field(default_factory=list)  # settings of searched keys (ppo.epochs=1)
    params: dict = field(default_factory=dict)  # name -> Param: every entry, in file order
    source: str = DEFAULT  # the space= it was loaded from

    def suggest(self, trial) -> dict[str, Any]:
        from optuna.distributions import CategoricalDistribution, IntDistribution

        out = {}
        for name, d in self.searched.items():
            if isinstance(d, CategoricalDistribution):
                out[name] = trial.suggest_categorical(name, d.choices)
            elif isinstance(d, IntDistribution):
                out[name] = trial.suggest_int(name, d.low, d.high, log=d.log)
            else:
                out[name] = trial.suggest_float(name, d.low, d.high, log=d.log)
        return out

    def corner(self) -> dict[str, Any]:
        """One point of the space (lower bounds, first choices), to check a composition."""
        return {
            n: d.choices[0] if hasattr(d, "choices") else d.low for n, d in self.searched.items()
        }

    def point(self, values: dict[str, Any]) -> dict[str, Any]:
        """The point of the space whose overrides set each searched key to ``values[key]`` (a
        config's values: ``{"ppo.lr": 8.75e-5, "model.common_layers": [128, 128], ...}``),
        the inverse of :meth:`hparams`; one-line ConfigError if a value lies outside its range
        or choices."""
        out = {}
        for name, d in self.searched.items():
            p = self.params[name]
            value = values[p.key]
            if p.transform == "one_minus":
                value = 1.0 - float(value)
            elif p.transform == "layers":
                value = "x".join(str(int(w)) for w in value)
            elif p.kind == "float":
                value = float(value)
            if not d._contains(d.to_internal_repr(value)):
                raise ConfigError(
                    f"space.{name}: the config's {p.key}={values[p.key]!r} lies outside the "
                    f"searched {_bounds(p)}; allowed: a space that contains it (or no enqueue=)"
                )
            out[name] = value
        return out

    def hparams(self, params: dict[str, Any]) -> dict[str, Any]:
        """The config values of every searched key (``{"ppo.lr": 0.0003, ...}``, for
        :func:`crowdexp.config.with_values`): the trial's values, the fixed and pinned ones."""
        chosen = {**params, **self.fixed}
        values = {p.key: p.value(chosen[n]) for n, p in self.params.items() if n in chosen}
        return {**values, **{s.key: s.value for s in self.pinned}}

    def hparams_text(self, params: dict[str, Any]) -> list[str]:
        """The same as overrides (``ppo.lr=0.0003``), the trial's readable record."""
        chosen = {**params, **self.fixed}
        entries = self.params.items()
        texts = [p.override(chosen[n]) for n, p in entries if n in chosen]
        return texts + [s.override() for s in self.pinned]

    def pinned_keys(self) -> set[str]:
        """The config keys pinned by run overrides (searched no more)."""
        return {s.key for s in self.pinned}

    def describe(self) -> dict:
        """JSON form, stored on each study so that all workers of a study agree."""
        from optuna.distributions import distribution_to_json

        return {
            "searched": {n: distribution_to_json(d) for n, d in self.searched.items()},
            "fixed": {n: str(v) for n, v in self.fixed.items()},
            "pinned": [s.override() for s in self.pinned],
        }


def _bounds(p: Param) -> str:
    return f"choices {list(p.choices)}" if p.kind == "categorical" else f"range [{p.low}, {p.high}]"


@dataclass(frozen=True)
class Edit:
    """One ``space.*`` option, as the command line read it: ``action`` ``set``
    (``space.<name>=<value>``: a range, choices, a fixed value or a whole entry; with ``part``:
    one field, ``space.<name>.<part>=<value>``), ``add`` / ``force_add`` (``+space.<name>=``,
    ``++space.<name>=``) or ``drop`` (``~space.<name>``); ``text``: the value as typed."""

    name: str
    part: str = ""
    action: str = "set"
    value: Any = None
    text: str = ""


def build_space(edits: list[Edit], run: list[Setting],
                space: str = DEFAULT) -> tuple[Space, list[Setting]]:  # fmt: skip
    """The search space of file ``space`` after ``space.*`` options (``edits``) and the run
    settings that pin a searched key (``ppo.epochs=1``). Returns the space and the run settings
    that pin nothing."""
    params = load_space(space)
    fixed: dict[str, Any] = {}
    for edit in edits:
        _apply(params, fixed, edit)
    _check_unique(params, "space.* options")
    out = Space(params=params, source=str(space))
    by_key = {p.key: n for n, p in params.items()}
    rest = []
    for s in run:
        if s.key in by_key:
            fixed.pop(by_key[s.key], None)
            out.pinned.append(s)
        else:
            rest.append(s)
    pinned = {by_key[s.key] for s in out.pinned}
    out.fixed = {n: fixed[n] for n in params if n in fixed}
    out.searched = {n: p.distribution() for n, p in params.items()
                    if n not in fixed and n not in pinned}  # fmt: skip
    check_points(out)
    return out, rest


def check_points(space: Space) -> None:
    """Before any trial runs: every choice of each searched categorical, both ends of each
    searched range and each fixed value keep the contract of the key it sets
    (:mod:`crowdexp.params`: ``model.activation``: the known activations), without composing.
    One-line ConfigError naming the entry, the value and what is allowed; so
    ``space.activation=[tanh,gelu]`` is refused at once, not found when every trial fails."""
    from crowdexp.config import RunConfig
    from crowdexp.params import check_override, contracts

    base = RunConfig()
    for name, p in space.params.items():
        if name in space.fixed:
            values = [space.fixed[name]]
        elif name in space.searched:
            values = list(p.choices) if p.kind == "categorical" else [p.low, p.high]
        else:
            continue
        for v in values:
            try:
                *path, leaf = p.key.split(".")
                node = base
                for part in path:
                    node = getattr(node, part, None)
                if dataclasses.is_dataclass(node) and leaf in contracts(type(node)):
                    check_override(p.key, p.value(v), contracts(type(node))[leaf])
            except ConfigError as e:
                raise ConfigError(f"space.{name}: the value {v!r} is refused: {e}") from None


def _apply(params: dict[str, Param], fixed: dict[str, Any], edit: Edit) -> None:
    """Apply one ``space.*`` option to ``params`` and ``fixed``."""
    allowed = "[low,high], a choice list or one value"
    name, part, value, text = edit.name, edit.part, edit.value, edit.text
    where = f"space.{name}"
    known = ", ".join(params)
    if edit.action in ("add", "force_add") and not part:
        if name in params and edit.action == "add":
            raise ConfigError(
                f"+{where}: {name} is in the space already; allowed: {where}=... to change it"
            )
        params[name] = Param.from_dict(name, value, f"+{where}")
        fixed.pop(name, None)
        return
    if name not in params:
        raise ConfigError(
            f"unknown search-space key {where}; allowed keys: {known} (or +{where}={{...}} to "
            "add one)"
        )
    param = params[name]
    if edit.action == "drop":
        if part:
            raise ConfigError(f"~{where}.{part}: allowed: ~{where} (the whole entry)")
        del params[name]
        fixed.pop(name, None)
        return
    if part:
        entry = {**param.as_dict(), part: value} if part in FIELDS else {part: value}
        params[name] = Param.from_dict(name, entry, f"{where}.{part}={text}")
        fixed.pop(name, None)
        return
    if isinstance(value, dict):
        params[name] = Param.from_dict(name, value, f"{where}={text}")
        fixed.pop(name, None)
        return
    if not isinstance(value, list):
        fixed[name] = param.fixed_value(where, value)
        return
    try:
        if param.kind == "categorical":
            if param.transform == "layers":
                value = [str(v) for v in value]
                for item in value:
                    layers(item)
            if not value:
                raise ValueError("a choice list needs at least one value")
            params[name] = dataclasses.replace(param, choices=tuple(value))
        else:
            if len(value) != 2:
                raise ValueError("a range needs two numbers [low,high]")
            lo, hi = (_number(where, where, v, param.kind) for v in value)
            params[name] = dataclasses.replace(param, low=lo, high=hi)
        params[name].distribution(where)
    except ConfigError:
        raise
    except ValueError as e:
        raise ConfigError(f"{where}={text}: {first_lines(e, 1)}; allowed: {allowed}") from None
    fixed.pop(name, None)
