"""The one parser: Hydra's compose API and override grammar for every command.

- Runs: :func:`compose_run` composes ``conf/`` (plus any ``config_dirs``) with overrides into a
  validated :class:`~crowdexp.config.RunConfig`. The registry's options are Hydra config-group
  options (``scenario=circle``, ``perception=rays``), stored in Hydra's ConfigStore by
  :func:`store`; YAML presets in ``conf/`` name their kind and what differs from its defaults.
- Settings: :func:`settings` reads run overrides into typed settings
  (:class:`~crowdexp.config.Setting`: key, value, text), which the layers below the command line
  apply with :func:`crowdexp.config.with_values`: composition happens here, once.
- Commands: :func:`parse_options` reads a command's options (a dataclass) with the same grammar
  (``key=value``, lists ``[a,b]``, ``+key=``, ``~key``) and the same one-line errors;
  :func:`options_help` prints them for ``--help``.

Overrides are checked before Hydra sees them, so that a typo gives one line naming the key and
the allowed keys or values instead of a composition traceback.
"""

from __future__ import annotations

import dataclasses
import inspect
import re
from typing import Any, TypeVar

from omegaconf import MISSING, DictConfig, OmegaConf

from crowdexp.config import (
    CHOICE_GROUPS,
    GROUPS,
    RunConfig,
    Setting,
    group_names,
    run_config_from_dict,
)
from crowdexp.errors import ConfigError, first_lines
from crowdexp.params import check_fields, check_override, contracts
from crowdexp.paths import conf_dir
from crowdexp.registry import options

SCHEMA = "run_schema"
_STORED: dict = {}  # what store() last put into the ConfigStore
T = TypeVar("T")


# ---------------------------------------------------------------------------------- store
def store() -> None:
    """Put the run schema and every registered option into Hydra's ConfigStore (idempotent;
    call again after registering an option)."""
    from hydra.core.config_store import ConfigStore

    stored = tuple((g, n, o.config) for g in CHOICE_GROUPS for n, o in options(g).items())
    if _STORED.get("options") == stored:
        return  # nothing registered since the last call
    cs = ConfigStore.instance()
    schema = OmegaConf.structured(RunConfig)
    for group in CHOICE_GROUPS:
        schema[group] = MISSING  # typed by the option the defaults list picks
    cs.store(name=SCHEMA, node=schema)
    for group in CHOICE_GROUPS:
        for name, opt in options(group).items():
            cs.store(group=group, name=name, node=opt.default())
    store_hydra_help()
    _STORED["options"] = stored


def help_template() -> str:
    """``crowdexp train --help``: groups with their options, the main keys, the config."""
    comments = {name: _doc_line(c) for name, c in contracts(RunConfig).items()}
    keys = [f"  {k:<17} {v}" for k, v in comments.items() if k not in GROUPS]
    groups = [f"{g}: {', '.join(group_options(g))}" for g in GROUPS]
    text = "\n".join(
        [
            "crowdexp train: train shared-parameter PPO crowds (Hydra application).",
            "",
            "  crowdexp train [group=option ...] [key=value ...]",
            "  crowdexp train -m seed=0,1,2 dynamics=polar_vel,cart_vel   # -m/--multirun: joblib",
            "  crowdexp train --cfg job scenario=crossway50                # print, do not run",
            "  crowdexp train --config-dir my_conf scenario=mine           # your own presets",
            "",
            "== Configuration groups ==",
            "Compose your configuration from those groups (group=option)",
            "",
            *groups,
            "",
            "== Main keys (key=value; any key of the config below: ppo.lr=3e-4) ==",
            *keys,
            "",
            "== Config ==",
            "$CONFIG",
            "Hydra's own flags: crowdexp train --hydra-help",
        ]
    )
    return text.replace("${", "\\${")


def store_hydra_help() -> None:
    from hydra.core.config_store import ConfigStore

    node = {"app_name": "crowdexp train", "header": "", "footer": "", "template": help_template()}
    ConfigStore.instance().store(group="hydra/help", name="crowdexp_train", node=node)


def group_options(group: str, config_dirs: tuple[str, ...] = ()) -> list[str]:
    """Option names of a config group: registered options and YAML files of ``conf/<group>/``
    (and of each extra config directory)."""
    from pathlib import Path

    names = set(group_names(group))
    for root in map(Path, config_dirs):
        names |= {p.stem for p in (root / group).glob("*.yaml")}
    return sorted(names)


# ------------------------------------------------------------------------ checking overrides
def parse_overrides(overrides: list[str]):
    from hydra.core.override_parser.overrides_parser import OverridesParser
    from hydra.errors import HydraException

    parser = OverridesParser.create()
    out = []
    for o in overrides:
        if "=" not in o and not o.startswith("~"):
            raise ConfigError(f"override {o!r} is not of the form key=value")
        try:
            out.append(parser.parse_override(o))
        except HydraException as e:
            raise ConfigError(f"override {o!r}: {first_lines(e)}") from None
    return out


def _contract(node, name: str):
    """The :class:`~crowdexp.params.Contract` of field ``name`` of a typed config node, or None
    for untyped nodes."""
    cls = OmegaConf.get_type(node) if isinstance(node, DictConfig) else None
    if cls is None or not dataclasses.is_dataclass(cls):
        return None
    return contracts(cls).get(name)


def check_keys(overrides, typed: DictConfig, groups: tuple[str, ...] = (),
               resettable: bool = False) -> None:  # fmt: skip
    """Every value override's key exists in ``typed`` (the composed config its groups chose)
    and its value keeps the field's contract (:mod:`crowdexp.params`); one-line ConfigError
    otherwise. ``~key`` of a structured config is refused unless ``resettable`` (a command's
    options, where it sets the key back to its default)."""
    from hydra.core.override_parser.types import OverrideType

    for o in overrides:
        key = o.key_or_group
        if key in groups or key.split(".")[0] == "hydra" or o.package:
            continue
        adding = o.type in (OverrideType.ADD, OverrideType.FORCE_ADD)
        node: Any = typed
        parts = key.split(".")
        for i, part in enumerate(parts):
            where = ".".join(parts[:i])
            last = i == len(parts) - 1
            if not isinstance(node, DictConfig):
                raise ConfigError(f"{key}: {where} has no sub-keys; allowed: {where}=<value>")
            removed = last and o.type == OverrideType.DEL and not resettable
            if removed and _structured(node) and part in _fields(node):
                raise ConfigError(
                    f"~{key}: a key of the run config cannot be removed (every key has a "
                    f"default); allowed: set it, {key}=<value>"
                )
            if last and adding and part not in node:
                break  # +key=v left no key: a user's config group (+mine=x), Hydra checks it
            if part not in node or last and adding and part not in _fields(node):
                kind = node.get("kind") if "kind" in node else None
                of = f"{where} ({where}={kind})" if kind else (where or "the config")
                raise ConfigError(
                    f"unknown key {key!r}; allowed keys of {of}: {', '.join(_fields(node))}"
                )
            if last and o.type != OverrideType.DEL and not o.is_sweep_override():
                contract = _contract(node, part)
                if contract is not None and not isinstance(node._get_node(part), DictConfig):
                    check_override(key, o.value(), contract)
            node = node._get_node(part) if isinstance(node, DictConfig) else None


def _structured(node: DictConfig) -> bool:
    """A node of a config dataclass (its keys are fixed), not a free dict."""
    cls = OmegaConf.get_type(node)
    return cls is not None and dataclasses.is_dataclass(cls)


def _fields(node: DictConfig) -> list[str]:
    """The keys a node may hold: its dataclass's fields (a free dict: the keys it has)."""
    if not _structured(node):
        return [str(k) for k in node]
    return [f.name for f in dataclasses.fields(OmegaConf.get_type(node))]


def _keys(cfg: DictConfig, prefix: str = "") -> set[str]:
    out = set()
    for k in cfg:
        v = cfg._get_node(k)
        out.add(f"{prefix}{k}")
        if isinstance(v, DictConfig):
            out |= _keys(v, f"{prefix}{k}.")
    return out


def check_groups(overrides, config_dirs: tuple[str, ...] = ()) -> None:
    """Every group override names a known option of a known group."""
    for o in overrides:
        bare = o.key_or_group
        if bare == "experiment":
            raise ConfigError(
                "experiment= is not a train option: a preset is a grid of runs; run it with "
                f"`crowdexp run experiment=<name>`; allowed names: "
                f"{', '.join(group_options('experiment'))}"
            )
        if bare in GROUPS:
            if o.is_sweep_override():
                values = [str(v) for v in o.sweep_string_iterator()]
            else:
                values = [o.get_value_element_as_str()]
            known = group_options(bare, config_dirs)
            for v in values:
                if v not in known:
                    raise ConfigError(
                        f"{bare}={v!r} is not known; allowed values: {', '.join(known)}"
                    )


# ----------------------------------------------------------------------------- composing
def normalise(overrides: list[str]) -> list[str]:
    """The overrides as Hydra composes them: ``+dynamics=polar_vel`` (the design's spelling)
    selects the group option like ``dynamics=polar_vel`` (every group already has a default, so
    Hydra's own ``+group`` would append a second one); YAML's ``.inf`` spelling of infinity is
    accepted. ``crowdexp train`` hands these, not the raw command line, to Hydra."""
    out = []
    for o in overrides:
        key, _, value = o.partition("=")
        bare = key.lstrip("+~")
        if bare in GROUPS and key.startswith("+"):
            o = f"{bare}={value}"
        elif value.strip().lower() in (".inf", "+.inf", "-.inf"):
            o = f"{key}={value.strip().lower().replace('.inf', 'inf')}"
        out.append(o)
    return out


def compose(
    overrides: list[str], config_dirs: tuple[str, ...] = (), config_name: str = "config"
) -> DictConfig:
    """The Hydra config of ``conf/`` (and ``config_dirs``, searched first) with checked
    overrides; one-line ConfigError on any bad key, value or option."""
    overrides = normalise(list(overrides))
    parsed = parse_overrides(overrides)
    check_groups(parsed, config_dirs)
    chosen = GROUPS
    values = [p for p in parsed if p.key_or_group not in chosen]
    try:
        cfg = _compose(overrides, config_dirs, config_name)
    except ConfigError:  # name the bad key against what the chosen groups hold, if it is one
        choices = [o for o, p in zip(overrides, parsed, strict=True) if p.key_or_group in chosen]
        check_keys(values, _compose(choices, config_dirs, config_name), GROUPS)
        raise
    check_keys(values, cfg, GROUPS)  # types and ranges of the values, as the user wrote them
    return cfg


def check_hydra_choices(overrides: list[str], config_dirs: tuple[str, ...] = ()) -> None:
    """Hydra's own config-group choices (``hydra/launcher=joblib``, ``hydra/sweeper=...``) name
    options that exist, among the installed plugins': composed once with Hydra's config, so that
    a wrong one is one line naming the available options before anything runs."""
    if overrides:
        _compose(overrides, config_dirs, "config", hydra_config=True)


def hydra_settings(overrides: list[str], config_dirs: tuple[str, ...] = ()) -> dict:
    """Hydra's own config (``hydra.*``) as composed from ``conf/`` (or ``$CROWDEXP_CONF``),
    ``config_dirs`` and ``overrides``, unresolved (an interpolation stays its text): what a
    preset or a config tree sets for Hydra's output keys, to check before Hydra uses them."""
    from omegaconf import OmegaConf

    cfg = _compose(overrides, config_dirs, "config", hydra_config=True)
    return OmegaConf.to_container(cfg.hydra, resolve=False)


def _compose(overrides: list[str], config_dirs: tuple[str, ...], config_name: str,
             hydra_config: bool = False) -> DictConfig:  # fmt: skip
    from hydra import compose as hydra_compose
    from hydra import initialize_config_dir
    from hydra.core.global_hydra import GlobalHydra
    from hydra.errors import HydraException
    from omegaconf.errors import OmegaConfBaseException

    store()
    search = [f"hydra.searchpath=[{','.join('file://' + _abs(d) for d in config_dirs)}]"]
    GlobalHydra.instance().clear()
    try:
        with initialize_config_dir(config_dir=str(conf_dir()), version_base="1.3"):
            return hydra_compose(
                config_name=config_name, overrides=(search if config_dirs else []) + overrides,
                return_hydra_config=hydra_config,
            )  # fmt: skip
    except (HydraException, OmegaConfBaseException) as e:
        raise ConfigError(first_lines(e)) from None


def _abs(path: str) -> str:
    from pathlib import Path

    p = Path(path).expanduser().resolve()
    if not p.is_dir():
        raise ConfigError(f"--config-dir {path!r} is not a directory")
    return str(p)


def plain_values(cfg: DictConfig) -> dict:
    """The values of a composed config as plain nested data, interpolations resolved, without
    Hydra's own ``hydra`` key (left unresolved: its run directory is resolved from these values)."""
    from omegaconf.errors import OmegaConfBaseException

    if "hydra" in cfg:
        cfg = OmegaConf.masked_copy(cfg, [k for k in cfg if k != "hydra"])
    try:
        return OmegaConf.to_container(cfg, resolve=True)
    except OmegaConfBaseException as e:
        raise ConfigError(first_lines(e)) from None


def to_run_config(cfg: DictConfig, validate: bool = True) -> RunConfig:
    """The typed RunConfig of a composed config (the ``hydra`` key dropped), validated unless
    the caller already validated the same composition."""
    run = run_config_from_dict(plain_values(cfg))
    if validate:
        run.validate()
    return run


def compose_run(overrides: list[str], config_dirs: tuple[str, ...] = ()) -> RunConfig:
    """``crowdexp train``'s config for these overrides, as a validated RunConfig."""
    return to_run_config(compose(overrides, config_dirs))


# ------------------------------------------------------------------------ typed settings
def settings(overrides: list[str]) -> list[Setting]:
    """Run overrides as typed settings, in order (:func:`setting` each)."""
    return [setting(o) for o in overrides]


def setting(override: str) -> Setting:
    """One run override (``key=value`` text) as a typed :class:`~crowdexp.config.Setting`, for
    :func:`crowdexp.config.with_values`, which checks the key and the value: Hydra's grammar
    reads the value (``1e-3``, ``[64,64]``, ``null``, ``'quoted text'``), ``+key=`` is
    ``key=`` and ``.inf`` is infinity, as :func:`compose` reads them. One value: a comma list
    (a sweep) or ``~key`` is a one-line ConfigError."""
    from hydra.core.override_parser.types import OverrideType

    (parsed,) = parse_overrides(normalise([override]))
    key = parsed.key_or_group
    if parsed.type == OverrideType.DEL or parsed.package:
        raise ConfigError(f"{override!r}: allowed here: a value, {key}=<value>")
    if parsed.is_sweep_override():
        raise ConfigError(
            f"{override!r} is a comma list of values; allowed here: one value, {key}=<value>"
        )
    return Setting(key, parsed.value(), override.split("=", 1)[1])


def axis_settings(override: str) -> tuple[str, list[Setting]]:
    """The key of an override and each of its values as a setting: a sweep ``key=a,b`` (also
    ``range(...)``) and a list ``key=[a,b]`` give one setting per item, any other one. The
    values of a study's grid axis (:mod:`crowdexp.experiments.study`)."""
    from hydra.core.override_parser.overrides_parser import OverridesParser
    from hydra.errors import HydraException

    if "=" not in override:
        raise ConfigError(f"override {override!r} is not of the form key=value")
    try:
        o = OverridesParser.create().parse_override(override)
    except HydraException as e:
        line = str(e).strip().splitlines()[0]
        raise ConfigError(f"override {override!r}: {line}; allowed: key=value, key=a,b") from None
    if o.is_sweep_override():
        texts = [str(v) for v in o.sweep_string_iterator()]
    elif isinstance(o.value(), list):
        texts = [str(v) for v in o.value()]
    else:
        texts = [override.split("=", 1)[1].strip()]
    key = o.key_or_group
    return key, [setting(f"{key}={text}") for text in texts]


# ------------------------------------------------------------------------ command options
def parse_options(schema: type[T], args: list[str], command: str,
                  positional: tuple[str, ...] = ()) -> T:  # fmt: skip
    """A command's options: ``schema`` (a dataclass) with ``args`` in Hydra's override grammar.

    Leading arguments without ``=`` fill the ``positional`` fields in order (``evaluate RUN_DIR``
    is ``evaluate run_dir=RUN_DIR``). Returns a ``schema`` instance; its ``validate()`` runs if
    it has one. Errors are one-line :class:`ConfigError` naming the key and what is allowed.
    """
    from hydra.errors import HydraException
    from omegaconf.errors import OmegaConfBaseException

    args = list(args)
    named = []
    for name in positional:
        if args and "=" not in args[0] and not args[0].startswith(("-", "~", "+")):
            named.append(f"{name}={quote(args.pop(0))}")
    extra = [a for a in args if "=" not in a and not a.startswith("~")]
    if extra:
        allowed = ", ".join(f.name for f in dataclasses.fields(schema))
        raise ConfigError(
            f"{command}: argument {extra[0]!r} is not of the form key=value; allowed keys: "
            f"{allowed}"
        )
    overrides = named + args
    parsed = parse_overrides(overrides)
    check_paths(overrides, {f.name for f in dataclasses.fields(schema)})  # before validate()
    cfg = OmegaConf.structured(schema)
    check_keys(parsed, cfg, resettable=True)  # ~key: back to the default
    try:
        apply_values(parsed, cfg)
        opts = OmegaConf.to_object(cfg)
    except (HydraException, OmegaConfBaseException) as e:
        raise ConfigError(f"{command}: {first_lines(e)}") from None
    check_fields(opts)
    if hasattr(opts, "validate"):
        opts.validate()
    return opts


# options that name files or directories: each value is checked as a path
# (crowdexp.paths.check_path: not too long, not under /proc, /sys or /dev, no symlink loop)
# before the command's validate() touches the file system; URLs and empty values (defaults) pass
PATH_OPTIONS = ("out", "out_dir", "tables", "results", "dir", "storage", "roots", "run_dir",
                "run_dirs", "out_root", "hparams")  # fmt: skip


def check_paths(args: list[str], names: set[str]) -> None:
    """Every value of a :data:`PATH_OPTIONS` option among ``args`` (``key=value`` text) is a
    path the file system can hold (called by :func:`parse_options`)."""
    from hydra.core.override_parser.overrides_parser import OverridesParser
    from hydra.errors import HydraException

    from crowdexp.paths import check_path

    for arg in args:
        key = arg.split("=", 1)[0].lstrip("+~")
        if key not in PATH_OPTIONS or key not in names or "=" not in arg:
            continue
        try:
            value = OverridesParser.create().parse_override(arg).value()
        except HydraException:
            continue  # parse_options names the grammar error
        items = value if isinstance(value, list) else [value]
        for item in items:
            text = "" if item is None else str(item)
            if "://" in text or (not text and not isinstance(value, list)):
                continue
            check_path(key, text)


def apply_values(overrides, cfg: DictConfig) -> None:
    """Hydra's meaning of value overrides on a config without groups (a command's options):
    ``key=v`` sets, ``+key=v`` and ``++key=v`` add or set, ``~key`` (``~key=v``: if it holds v)
    deletes, so the option falls back to its default. OmegaConf's public API only, in place."""
    from omegaconf import open_dict

    for o in overrides:
        key, value = o.key_or_group, o.value()
        if o.package is not None:
            raise ConfigError(f"{o.input_line}: options have no config groups; allowed: key=value")
        if not o.is_delete():
            OmegaConf.update(cfg, key, value, merge=True, force_add=o.is_add() or o.is_force_add())
            continue
        held = OmegaConf.select(cfg, key, throw_on_missing=False)
        if held is None:
            raise ConfigError(f"~{key}: there is no {key} to delete")
        if value is not None and value != held:
            raise ConfigError(f"~{o.input_line[1:]}: {key} is {held}, not {value}")
        parent, _, leaf = key.rpartition(".")
        with open_dict(cfg):
            del (OmegaConf.select(cfg, parent) if parent else cfg)[leaf]


def quote(text: str) -> str:
    """A value as Hydra text, taken literally (paths may hold characters of the grammar, and a
    path named ``null`` or ``true`` is still a path)."""
    if re.fullmatch(r"[\w./:@-]+", text) and text.lower() not in ("null", "true", "false"):
        return text
    return "'" + text.replace("\\", "\\\\").replace("'", "\\'") + "'"


def _doc_line(contract) -> str:
    """A field's ``--help`` text: its doc, then what it allows where a rule or choices say."""
    if contract.rule is None and contract.choices is None:
        return contract.doc
    return f"{contract.doc} [{contract.allowed()}]".strip()


def options_help(schema: type, command: str, doc: str = "",
                 positional: tuple[str, ...] = ()) -> str:  # fmt: skip
    """The ``--help`` text of a command: usage, ``doc``, then each option with its default."""
    comments = {name: _doc_line(c) for name, c in contracts(schema).items()}
    usage = " ".join([f"crowdexp {command}", *(p.upper() for p in positional), "[key=value ...]"])
    lines = [f"usage: {usage}", ""]
    if doc:
        lines += [inspect.cleandoc(doc), ""]
    lines.append("options (Hydra override grammar: key=value, lists [a,b]):")
    for f in dataclasses.fields(schema):
        if f.default is not dataclasses.MISSING:
            default = f.default
        elif f.default_factory is not dataclasses.MISSING:
            default = f.default_factory()
        else:
            default = "???"
        lines.append(f"  {f.name + '=' + _show(default):<32} {comments.get(f.name, '')}".rstrip())
    return "\n".join(lines)


def _show(value) -> str:
    if isinstance(value, bool):
        return str(value).lower()
    if isinstance(value, (list, tuple)):
        return "[" + ",".join(map(str, value)) + "]"
    return "null" if value is None else str(value)
