"""The Hydra edge: compose ``conf/`` with command-line overrides into a typed RunConfig.

Overrides are checked before Hydra sees them, so that a typo gives one line naming the key and
the allowed values instead of a composition traceback. Both ``dynamics=polar_vel`` and
``+dynamics=polar_vel`` select a group option.
"""

from __future__ import annotations

import dataclasses

from omegaconf import DictConfig, OmegaConf

from crowdexp.config import GROUPS, RunConfig
from crowdexp.errors import ConfigError
from crowdexp.paths import conf_dir
from crowdexp.validation import check_value

SCHEMA = "run_schema"


def group_options(group: str) -> list[str]:
    """Option names of a config group (the YAML files in ``conf/<group>/``)."""
    return sorted(p.stem for p in (conf_dir() / group).glob("*.yaml"))


def _field_names(node) -> list[str]:
    return [f.name for f in dataclasses.fields(node)]


def check_override(override: str) -> str:
    """Validate one ``key=value`` override against conf/ and the schema; return it normalised."""
    if "=" not in override:
        raise ConfigError(f"override {override!r} is not of the form key=value")
    key, value = override.split("=", 1)
    bare = key.lstrip("+~")
    if bare in GROUPS or bare in ("experiment",):
        options = group_options(bare)
        if value not in options:
            raise ConfigError(
                f"{bare}={value!r} is not known; allowed values: {', '.join(options)}"
            )
        return f"{'+' if bare == 'experiment' else ''}{bare}={value}"
    node: object = RunConfig
    parts = bare.split(".")
    for i, part in enumerate(parts):
        if not dataclasses.is_dataclass(node):
            raise ConfigError(
                f"{bare}={value}: {'.'.join(parts[:i])} has no sub-keys; allowed: "
                f"{'.'.join(parts[:i])}=<value>"
            )
        fields = {f.name: f for f in dataclasses.fields(node)}
        if part not in fields:
            where = ".".join(parts[:i]) or "the run config"
            raise ConfigError(
                f"unknown key {bare!r}; allowed keys of {where}: {', '.join(_field_names(node))}"
            )
        f = fields[part]
        node = f.default_factory() if f.default_factory is not dataclasses.MISSING else f.type
        if isinstance(node, str) or not dataclasses.is_dataclass(node):
            node = None if i < len(parts) - 1 else node
        if i == len(parts) - 1 and not dataclasses.is_dataclass(node):
            check_value(bare, value, f.type)  # type, finiteness and range, before Hydra
            if value.strip().lower() in (".inf", "+.inf", "-.inf"):  # YAML spelling of inf
                override = f"{key}={value.strip().lower().replace('.inf', 'inf')}"
    return f"{key.lstrip('+')}={value}" if key.startswith("+") else override


def compose(overrides: list[str], config_name: str = "config") -> DictConfig:
    """Compose the Hydra config with checked overrides (no working-directory change)."""
    from hydra import compose as hydra_compose
    from hydra import initialize_config_dir
    from hydra.core.config_store import ConfigStore
    from hydra.errors import HydraException
    from omegaconf.errors import OmegaConfBaseException

    ConfigStore.instance().store(name=SCHEMA, node=RunConfig)
    checked = [check_override(o) for o in overrides]
    try:
        with initialize_config_dir(config_dir=str(conf_dir()), version_base="1.3"):
            return hydra_compose(config_name=config_name, overrides=checked)
    except (HydraException, OmegaConfBaseException) as e:
        raise ConfigError(_first_line(e)) from None


def to_run_config(cfg: DictConfig) -> RunConfig:
    """The typed, validated RunConfig of a composed config (``experiment`` keys dropped)."""
    from omegaconf.errors import OmegaConfBaseException

    try:
        plain = OmegaConf.to_container(cfg, resolve=True)
        plain.pop("experiment", None)
        run = OmegaConf.to_object(OmegaConf.merge(OmegaConf.structured(RunConfig), plain))
    except OmegaConfBaseException as e:
        raise ConfigError(_first_line(e)) from None
    run.validate()
    return run


def compose_run(overrides: list[str]) -> RunConfig:
    return to_run_config(compose(overrides))


def _first_line(e: Exception) -> str:
    text = str(e).strip().splitlines()
    return " ".join(line.strip() for line in text[:2] if line.strip()) or type(e).__name__
