"""The registry of choices: each option of a config group is one class and one config dataclass.

A simulator or learner module registers its classes where they are defined::

    @dataclass
    class CircleConfig(ScenarioConfig):
        kind: str = "circle"
        radius: float = 6.0

    @register("scenario", "circle", CircleConfig)
    class Circle(Scenario): ...

The registry feeds both :func:`build` (``build("scenario", cfg)`` -> ``Circle(n_agents=...,
radius=...)``) and, at the command-line edge (:mod:`crowdexp.compose`), Hydra's ConfigStore,
where the option appears as ``scenario=circle``. A config carries its option's name in its
``kind`` field, so a saved config says which class it builds. Plain Python: no Hydra here.

Options that share their parameters may share one config class; the stored node then is
``config(kind=name)``.
"""

from __future__ import annotations

import dataclasses
import importlib
from collections.abc import Callable
from dataclasses import dataclass

from crowdexp.errors import ConfigError
from crowdexp.params import check_fields

# the groups whose options are classes built from a config, and the modules that register them
GROUP_MODULES = {
    "scenario": "crowdexp.sim.scenarios",
    "dynamics": "crowdexp.sim.dynamics",
    "perception": "crowdexp.sim.observations",
    "frame": "crowdexp.sim.observations",
    "reward": "crowdexp.sim.reward",
    "policy": "crowdexp.baselines.evaluate",  # the classical baselines (not a run's group)
}
META_FIELDS = ("kind", "name")  # fields that name a config, not parameters of its class


@dataclass(frozen=True)
class Option:
    """One registered choice: ``group=name`` builds ``target`` from a ``config`` instance."""

    group: str
    name: str
    config: type
    target: Callable

    def default(self):
        """The option's config with its defaults (``kind`` set to the option's name)."""
        return self.config(kind=self.name)


_OPTIONS: dict[str, dict[str, Option]] = {}


def register(group: str, name: str, config: type) -> Callable:
    """Class decorator: register ``cls`` as option ``name`` of ``group``, configured by
    ``config`` (a dataclass with a ``kind: str`` field). Registering a name again replaces it."""
    if not dataclasses.is_dataclass(config) or "kind" not in _field_names(config):
        raise TypeError(f"{config!r} must be a dataclass with a `kind` field")

    def decorate(target):
        _OPTIONS.setdefault(group, {})[name] = Option(group, name, config, target)
        return target

    return decorate


def unregister(group: str, name: str) -> None:
    """Remove an option (tests that register a toy option clean up with this)."""
    _OPTIONS.get(group, {}).pop(name, None)


def options(group: str) -> dict[str, Option]:
    """The registered options of ``group`` by name (importing the module that registers them)."""
    if group in GROUP_MODULES:
        importlib.import_module(GROUP_MODULES[group])
    return dict(_OPTIONS.get(group, {}))


def option(group: str, kind: str) -> Option:
    """The option ``kind`` of ``group``; ConfigError naming the allowed values otherwise."""
    known = options(group)
    if kind not in known:
        raise ConfigError(
            f"{group}.kind={kind!r} is not known; allowed values: {', '.join(sorted(known))}"
        )
    return known[kind]


def config_of(group: str, kind: str, **values):
    """The config of option ``kind`` with ``values`` over its defaults."""
    return dataclasses.replace(option(group, kind).default(), **values)


def parameters(cfg) -> dict:
    """The constructor arguments of a config: its fields except ``kind`` and ``name``."""
    return {f: getattr(cfg, f) for f in _field_names(type(cfg)) if f not in META_FIELDS}


def build(group: str, cfg, **context):
    """Instantiate the class registered for ``cfg.kind`` in ``group``: ``target(**parameters,
    **context)``; a class with a ``from_config(cfg, **context)`` classmethod builds itself.
    Every field of ``cfg`` is checked against its contract first, whatever route the config came
    by (the command line's, or one built in Python: ``CrowdEnv(reward=RewardConfig(c_c=nan))``
    is one ConfigError naming ``reward.c_c``)."""
    opt = option(group, cfg.kind)
    if not isinstance(cfg, opt.config):
        raise ConfigError(
            f"{group}.kind={cfg.kind!r} needs a {opt.config.__name__}, got {type(cfg).__name__}"
        )
    check_fields(cfg, f"{group}.")
    if isinstance(opt.target, str):  # a choice without parameters, built as its name (frames)
        return opt.target
    if hasattr(opt.target, "from_config"):
        return opt.target.from_config(cfg, **context)
    try:
        return opt.target(**parameters(cfg), **context)
    except TypeError as e:
        raise ConfigError(f"{group}={cfg.kind}: {e}") from None


def _field_names(cls) -> list[str]:
    return [f.name for f in dataclasses.fields(cls)]
