"""What every command's options share, around the one parser
(:func:`crowdexp.compose.parse_options`).

A command declares its options as a dataclass beside its main function: each field with its
contract (:func:`crowdexp.params.param`: default, the one-line doc of its ``--help``, the rule
of a number or of each item of a list, choices), and ``validate()`` for what involves several
fields and paths. :func:`parse_command` then reads the command line:

- each value is checked against its field's contract before Hydra merges it, so that
  ``episodes=abc`` names the key, the value and the allowed range (Hydra's merge error names
  neither), and the parsed options are checked again as a whole (defaults and values from
  Python too) before ``validate()``;
- a list option also takes one value or Hydra's sweep spelling, which a command cannot sweep:
  ``policy=orca`` is ``policy=[orca]``, ``policy=orca,social_force`` is
  ``policy=[orca,social_force]``;
- ``+key=`` of an option sets it like ``key=`` (every option exists; Hydra's ``+`` adds keys),
  ``+key=`` of an unknown key is refused like ``key=``; ``~key`` resets an option to its
  default;
- a positional list field (``render RUN_DIR [RUN_DIR ...]``) takes every leading bare argument;

Everything else (grammar, unknown keys, types, booleans, one-line errors) is
:func:`~crowdexp.compose.parse_options`'s.
"""

from __future__ import annotations

import dataclasses
import typing
from typing import Any, TypeVar

from crowdexp.errors import ConfigError, first_lines

T = TypeVar("T")


# ------------------------------------------------------------------------------------ fields
def _hints(schema: type) -> dict[str, Any]:
    return typing.get_type_hints(schema)


def _is_list(hint: Any) -> bool:
    """``list[...]`` or ``list[...] | None``."""
    if typing.get_origin(hint) in (list, tuple):
        return True
    return any(typing.get_origin(a) in (list, tuple) for a in typing.get_args(hint))


def field_names(schema: type) -> list[str]:
    return [f.name for f in dataclasses.fields(schema)]


def is_bare(arg: str) -> bool:
    """A positional argument: no ``=``, not a flag, not ``~key``."""
    return "=" not in arg and not arg.startswith(("-", "~", "+"))


def split_run_overrides(schema: type, args: list[str]) -> tuple[list[str], list[str]]:
    """``(the command's own arguments, run overrides)`` of a command that passes the rest of
    its command line on to the run config (``evaluate``, ``run``, ``show``): an argument is the
    command's when it is positional or a flag or its key (without ``+``/``~``) is an option."""
    names = set(field_names(schema))
    own, rest = [], []
    for a in args:
        key = a.split("=", 1)[0].lstrip("+~").split(".")[0]
        (own if is_bare(a) or a.startswith("-") or key in names else rest).append(a)
    return own, rest


# ------------------------------------------------------------------------------------ parsing
def parse_command(schema: type[T], args: list[str], command: str,
                  positional: tuple[str, ...] = ()) -> T:  # fmt: skip
    """The options of ``command``: ``schema`` from ``args`` (see the module docstring)."""
    from crowdexp.compose import parse_options, quote

    hints = _hints(schema)
    args = list(args)
    named = []
    for name in positional:
        if _is_list(hints.get(name)):
            items = []
            while args and is_bare(args[0]):
                items.append(quote(args.pop(0)))
            if items:
                named.append(f"{name}=[{','.join(items)}]")
        elif args and is_bare(args[0]):
            named.append(f"{name}={quote(args.pop(0))}")
    checked = [_check(a, schema, hints, command) for a in args]
    return parse_options(schema, named + checked, command)  # paths: check_paths, there


def _check(arg: str, schema: type, hints: dict, command: str) -> str:
    """One ``key=value`` argument, checked against the schema's rules and rewritten as above."""
    from hydra.core.override_parser.overrides_parser import OverridesParser
    from hydra.core.override_parser.types import OverrideType
    from hydra.errors import HydraException

    from crowdexp.compose import quote

    if "=" not in arg and not arg.startswith("~"):
        return arg  # parse_options names it and the allowed keys
    key_text, _, raw = arg.partition("=")
    names = field_names(schema)
    try:
        o = OverridesParser.create().parse_override(arg)
    except HydraException as e:
        key = key_text.lstrip("+~")
        what = _allowed(schema, key, hints) if key in names else "key=value, lists key=[a,b]"
        raise ConfigError(
            f"{command}: {key}={raw!r} cannot be read ({first_lines(e, 1)}); allowed: {what}"
        ) from None
    key = o.key_or_group
    if key.split(".")[0] not in names or o.package:
        if o.type in (OverrideType.ADD, OverrideType.FORCE_ADD):
            raise ConfigError(f"unknown key {key!r}; allowed keys of {command}: {', '.join(names)}")
        return arg  # parse_options names it and the allowed keys
    if o.type == OverrideType.DEL:
        return arg
    is_list = key in names and _is_list(hints.get(key))
    if is_list and not isinstance(o.value(), list):
        if o.is_sweep_override():  # the items as given (sweep_string_iterator escapes ':')
            items = [_as_typed(v) for v in o.sweep_iterator()]
        elif raw.strip() == "":
            items = []
        elif o.value() is None:
            items = None
        else:
            items = [str(o.value())]
        if items is not None:
            arg = f"{key}=[{','.join(quote(i) for i in items)}]"
            o = OverridesParser.create().parse_override(arg)
    elif not is_list and (o.is_sweep_override() or isinstance(o.value(), list)):
        raise ConfigError(
            f"{command}: {key}={raw!r} is a list of values; allowed: one value "
            f"({_allowed(schema, key, hints)})"
        )
    return arg if o.type == OverrideType.CHANGE else arg.lstrip("+")


def _as_typed(value: Any) -> str:
    """A parsed item of a comma list as the user typed it (``true`` stays ``true``)."""
    from hydra.core.override_parser.types import Transformer

    if isinstance(value, bool):
        return str(value).lower()
    return value if isinstance(value, str) else Transformer.str(value)


def _allowed(schema: type, key: str, hints: dict) -> str:
    from crowdexp.params import contracts

    contract = contracts(schema)[key]
    if contract.kind in ("list", "int", "float", "bool") or contract.rule or contract.choices:
        return contract.allowed()
    return f"{key}=<value>"


# ------------------------------------------------------------------------------------- values
def check_list(key: str, values: list, allowed: str) -> None:
    """A list option must not be empty."""
    if not values:
        raise ConfigError(f"{key}=[] is empty; allowed: {allowed}")


# ------------------------------------------------------------------------ baseline parameters
POLICY_PARAM = "policy."  # prefix of a baseline's parameter on a command line


def split_policy_params(args: list[str]) -> tuple[list[str], list[str]]:
    """``(policy.<param>=value arguments, the others)`` of a command that runs baselines
    (``evaluate``, ``validate``); ``+policy.<param>=`` sets it like ``policy.<param>=``."""
    mine = [a.lstrip("+") for a in args if a.lstrip("+").startswith(POLICY_PARAM)]
    return mine, [a for a in args if not a.lstrip("+").startswith(POLICY_PARAM)]


def baseline_configs(policies: list[str], args: list[str], command: str) -> dict[str, Any]:
    """``{name: config}`` of the baselines among ``policies`` (names of
    :func:`crowdexp.baselines.evaluate.policy_names`, or run directories), each with the
    ``policy.<param>=value`` arguments ``args`` over its defaults, checked against the
    parameters' contracts. Every policy must have every parameter set (a trained run has none):
    one-line ConfigError naming the key and the allowed keys otherwise."""
    from crowdexp.baselines.evaluate import policy_config, policy_names
    from crowdexp.registry import parameters

    defaults = {p: policy_config(p) for p in policies if p in policy_names()}
    params = {p: list(parameters(defaults[p])) if p in defaults else [] for p in policies}
    common = [k for k in params[policies[0]] if all(k in params[p] for p in policies)]
    for arg in args:
        key = arg.split("=", 1)[0]
        if "=" not in arg:
            raise ConfigError(f"{command}: {arg!r} is not of the form policy.<param>=value")
        lacking = [p for p in policies if key.removeprefix(POLICY_PARAM) not in params[p]]
        if lacking:
            allowed = ", ".join(POLICY_PARAM + k for k in common) or "none"
            if len(policies) == 1:
                where = f"policy={policies[0]}" + ("" if defaults else " (a trained run)")
                raise ConfigError(f"{command}: unknown key {key!r} of {where}; allowed keys: "
                                  f"{allowed}")  # fmt: skip
            raise ConfigError(
                f"{command}: {key!r} is not a parameter of {', '.join(lacking)}; allowed keys "
                f"(the parameters of every policy of policy=[{','.join(policies)}]): {allowed}"
            )
    return {p: _with_params(cfg, args, command) for p, cfg in defaults.items()}


def _with_params(cfg: Any, args: list[str], command: str) -> Any:
    """``cfg`` with the ``policy.<param>=value`` arguments (the one parser's checks and errors:
    :func:`crowdexp.compose.parse_options` of a schema whose one field ``policy`` is ``cfg``)."""
    from hydra.core.override_parser.overrides_parser import OverridesParser
    from hydra.errors import HydraException

    from crowdexp.compose import parse_options
    from crowdexp.params import contracts

    for arg in args:
        try:
            sweep = OverridesParser.create().parse_override(arg).is_sweep_override()
        except HydraException:
            continue  # parse_options names the grammar error
        if sweep:
            key, _, raw = arg.partition("=")
            allowed = contracts(type(cfg))[key.removeprefix(POLICY_PARAM)].allowed()
            raise ConfigError(f"{command}: {key}={raw!r} is a list of values; allowed: one value "
                              f"({allowed})")  # fmt: skip
    schema = dataclasses.make_dataclass(
        "BaselineParams", [("policy", type(cfg), dataclasses.field(default_factory=lambda: cfg))]
    )
    return parse_options(schema, args, command).policy


def policy_params_help() -> str:
    """The ``--help`` lines of the baselines' parameters: ``policy.<param>=<default>``, its doc
    and what it allows (from the contracts, :mod:`crowdexp.params`)."""
    from crowdexp.baselines.evaluate import policy_config, policy_names
    from crowdexp.params import contracts
    from crowdexp.registry import parameters

    lines = ["baseline parameters (policy.<param>=value; with several policies, a parameter "
             "that every one of them has):"]  # fmt: skip
    for name in policy_names():
        cfg = policy_config(name)
        lines.append(f"  policy={name}:")
        for key, value in parameters(cfg).items():
            c = contracts(type(cfg))[key]
            lines.append(f"    {POLICY_PARAM + key + '=' + str(value):<30} {c.doc} [{c.allowed()}]")
    return "\n".join(lines)
