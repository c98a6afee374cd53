"""Typed run configuration, assembled from the registries (:mod:`crowdexp.registry`).

A run picks one option of each choice group (scenario, perception, frame, dynamics, reward);
each option's config dataclass lives beside its class in ``sim/``, so this module holds no
per-choice fields of its own. ``RunConfig(...)`` can be built by hand in a notebook or a test::

    RunConfig(scenario=preset("crossway50"), perception=RaysConfig(n_rays=9),
              dynamics=DynamicsConfig("cart_vel"), ppo=PPOConfig(iterations=50))

Hydra lives at the command-line edge (:mod:`crowdexp.compose`), which composes ``conf/`` with
overrides into the same dataclass. Below the edge only typed configs travel; a variant of one is
:func:`with_values` (``with_values(cfg, {"ppo.lr": 3e-4, "dynamics": "cart_vel"})``), checked by
the same field contracts (:mod:`crowdexp.params`) as the command line.
"""

from __future__ import annotations

import copy
import dataclasses
from collections.abc import Mapping
from dataclasses import asdict, dataclass, field
from typing import Any

from crowdexp.errors import ConfigError, first_lines
from crowdexp.params import (
    COUNT_MAX,
    N_JOBS,
    SEED,
    STEPS,
    Contract,
    check_device,
    check_fields,
    check_override,
    contracts,
    param,
    parse_bool,
)
from crowdexp.paths import check_path, conf_dir
from crowdexp.registry import build, config_of, option, options
from crowdexp.rl.networks import ModelConfig
from crowdexp.rl.ppo import PPOConfig
from crowdexp.sim.dynamics import DynamicsConfig
from crowdexp.sim.observations import AgentsConfig, FrameConfig, PerceptionConfig
from crowdexp.sim.reward import RewardConfig
from crowdexp.sim.scenarios import (
    CircleConfig,
    Scenario,
    ScenarioConfig,
    preset,
    preset_names,
    reference_envs,
)

CHOICE_GROUPS = ("scenario", "perception", "frame", "dynamics", "reward")  # registry groups
GROUPS = (*CHOICE_GROUPS, "model", "ppo")
NODES = {"model": ModelConfig, "ppo": PPOConfig}  # the config classes of the other groups


@dataclass
class RunConfig:
    """Everything one training run needs. The defaults are ``crowdexp train`` with no overrides
    (circle12, agent perception, egocentric polar_vel, the SPEC reward and PPO)."""

    scenario: ScenarioConfig = field(default_factory=lambda: CircleConfig(name="circle12"))
    perception: PerceptionConfig = field(default_factory=AgentsConfig)
    frame: FrameConfig = field(default_factory=FrameConfig)
    dynamics: DynamicsConfig = field(default_factory=DynamicsConfig)
    reward: RewardConfig = field(default_factory=RewardConfig)
    model: ModelConfig = field(default_factory=ModelConfig)
    ppo: PPOConfig = field(default_factory=PPOConfig)
    seed: int = param(0, "seed of the first run", **SEED)
    seeds: int = param(1, "crowdexp train: seeded copies seed, seed + 1, ... (a multirun over "
                       "seed)", ge=1, le=10_000)  # fmt: skip
    n_jobs: int = param(-1, "crowdexp train -m: jobs run at a time by the joblib launcher (-1: "
                        "cores)", **N_JOBS)  # fmt: skip
    threads: int = param(1, "torch intra-op threads per run (at most this machine's cores)",
                         ge=1, le=256)  # fmt: skip
    device: str = param("cpu", "cpu | cuda | cuda:K", check=check_device)
    max_steps: int = param(200, "decisions per episode (T_max)", **STEPS)
    out_root: str = param("outputs/runs", "run directories go under this", check=check_path)
    run_dir: str | None = param(None, "explicit run directory (single seed); default: derived",
                                check=check_path)  # fmt: skip
    resume: bool = param(False, "continue the run in its directory (a larger ppo.iterations "
                         "extends it)")  # fmt: skip
    overwrite: bool = param(False, "retrain where a run of this config already lives")
    checkpoint_every: int = param(25, "iterations between checkpoints", ge=1, le=COUNT_MAX)
    eval_episodes: int = param(4, "evaluation episodes per action mode at the end", ge=0,
                               le=10_000)  # fmt: skip
    log_every: int = param(10, "iterations between progress lines", ge=1, le=COUNT_MAX)
    progress: bool = param(True, "print progress lines")

    def __post_init__(self) -> None:
        resolve_envs(self)

    def validate(self) -> None:
        """Raise ConfigError on a bad name or value anywhere in the tree: every field against
        its contract (:mod:`crowdexp.params`), the option classes, the layout, the memory. The
        one check of a run, where the command line becomes a typed config."""
        from crowdexp.memory import check_memory
        from crowdexp.registry import option

        for group in CHOICE_GROUPS:
            node = getattr(self, group)
            opt = option(group, node.kind)
            if not isinstance(node, opt.config):
                raise ConfigError(
                    f"{group}.kind={node.kind!r} needs a {opt.config.__name__} config, got "
                    f"{type(node).__name__}"
                )
        check_fields(self)
        build_scenario(self.scenario)  # rejects layouts that cannot fit
        check_memory(self)  # sizes that cannot fit in memory, before allocating anything

    def label(self) -> str:
        """``<scenario>/<perception>-<frame>-<dynamics>``."""
        choice = f"{self.perception.kind}-{self.frame.kind}-{self.dynamics.kind}"
        return f"{self.scenario.label()}/{choice}"


def resolve_envs(cfg: RunConfig) -> RunConfig:
    """``ppo.num_envs=null`` becomes the scenario's reference count
    (:func:`crowdexp.sim.scenarios.reference_envs`), in place; a number given is kept. Called on
    construction, so ``RunConfig(scenario=preset("circle6"))`` and ``crowdexp train
    scenario=circle6`` train with the same environments (a later ``dataclasses.replace`` of the
    scenario keeps the resolved number)."""
    if cfg.ppo.num_envs is None:
        cfg.ppo.num_envs = reference_envs(cfg.scenario)
    return cfg


# ---------------------------------------------------------------------------- variants
def with_values(cfg: RunConfig, values: Mapping[str, Any]) -> RunConfig:
    """A validated copy of ``cfg`` with ``values`` (``cfg`` is left as it is), the typed way to
    derive a variant of a config below the command line::

        with_values(cfg, {"ppo.lr": 3e-4, "model.common_layers": [64, 64], "dynamics": "cart_vel"})

    A group name (:data:`GROUPS`) takes an option name, or a config of that group, and replaces
    the group's node: for ``scenario`` a preset of ``conf/scenario/*.yaml``
    (:func:`crowdexp.sim.scenarios.preset`) or a registered kind; for the other groups a
    registered option (:func:`crowdexp.registry.option`) or a preset file ``conf/<group>/*.yaml``
    (``reward=energy``). Any other key (``seed``, ``ppo.lr``) sets one field. The order is the
    command line's: every group first, then every key (so ``{"scenario.n_agents": 20,
    "scenario": "circle30"}`` is circle30 with 20 agents).

    Each value keeps its field's contract (:func:`crowdexp.params.check_override`, as a
    command-line value does) and is stored as the field's type (an int in a float field becomes
    a float), and the result is validated (:meth:`RunConfig.validate`); a bad key or value raises a
    one-line ConfigError naming the key and what is allowed.

    ``ppo.num_envs`` that ``values`` do not give is kept, unless the scenario's name (its
    :meth:`label`) changes: then it is the new scenario's reference count again, as composing
    ``scenario=<name>`` on the command line gives it (:func:`resolve_envs`).
    """
    if not isinstance(values, Mapping) or not all(isinstance(k, str) for k in values):
        raise ConfigError(f"values: {values!r} is not a mapping of keys to values")
    out = copy.deepcopy(cfg)
    groups = {k: v for k, v in values.items() if k in GROUPS}
    keys = {k: v for k, v in values.items() if k not in GROUPS}
    label = out.scenario.label()
    for group, value in groups.items():
        setattr(out, group, group_config(group, value))
    for key, value in keys.items():
        set_value(out, key, value)
    renamed = out.scenario.label() != label
    if "ppo.num_envs" not in values and "ppo" not in groups and renamed:
        out.ppo.num_envs = None  # the new scenario's reference count, as composing gives it
    resolve_envs(out)
    out.validate()
    return out


def group_names(group: str) -> list[str]:
    """The option names a group takes: registered options and files ``conf/<group>/*.yaml``."""
    names = set(options(group)) if group in CHOICE_GROUPS else set()
    names |= {p.stem for p in (conf_dir() / group).glob("*.yaml")}
    return sorted(names)


def group_config(group: str, value: Any):
    """The config node of option ``value`` (a name, or a config of the group itself) of
    ``group``, every field stored as its type; ConfigError naming the allowed names."""
    if dataclasses.is_dataclass(value) and not isinstance(value, type):
        node = copy.deepcopy(value)
    elif not isinstance(value, str) or value not in group_names(group):
        known = ", ".join(group_names(group))
        raise ConfigError(f"{group}={value!r} is not known; allowed values: {known}")
    elif group == "scenario" and value in preset_names():
        node = preset(value)
    elif (conf_dir() / group / f"{value}.yaml").is_file():
        node = _preset_file(group, value)
    else:
        node = option(group, value).default()
    expected = option(group, node.kind).config if group in CHOICE_GROUPS else NODES[group]
    if not isinstance(node, expected):
        raise ConfigError(f"{group}: a {type(node).__name__} is not a {expected.__name__}")
    for f in dataclasses.fields(node):
        contract = contracts(type(node))[f.name]
        setattr(node, f.name, _as_field(f"{group}.{f.name}", getattr(node, f.name), contract))
    return node


def _preset_file(group: str, name: str):
    """The node of ``conf/<group>/<name>.yaml`` (not the scenario's, whose presets are
    :func:`crowdexp.sim.scenarios.preset`): the option its ``defaults`` name first (a choice
    group's), or the group's defaults, with the file's values over it."""
    from omegaconf import OmegaConf

    raw = OmegaConf.to_container(OmegaConf.load(conf_dir() / group / f"{name}.yaml")) or {}
    base = [d for d in raw.pop("defaults", []) if isinstance(d, str) and d != "_self_"]
    if group in CHOICE_GROUPS:
        if len(base) != 1:
            raise ConfigError(f"conf/{group}/{name}.yaml must name its option in `defaults`")
        node = group_config(group, base[0])
    else:
        node = NODES[group]()
    for key, value in raw.items():
        _set_field(node, f"{group}.{key}", key, value)
    return node


def set_value(cfg: RunConfig, key: str, value: Any) -> None:
    """Set the field ``key`` (``seed``, ``ppo.lr``) of ``cfg`` in place, checked against its
    contract; ConfigError naming the key and the allowed keys or values otherwise."""
    *path, leaf = key.split(".")
    node: Any = cfg
    for i, part in enumerate(path):
        where = ".".join(path[:i])
        if part not in _field_names(node):
            raise ConfigError(_unknown(key, node, where))
        node = getattr(node, part)
        if not dataclasses.is_dataclass(node):
            where = ".".join(path[: i + 1])
            raise ConfigError(f"{key}: {where} has no sub-keys; allowed: {where}=<value>")
    _set_field(node, key, leaf, value)


def _set_field(node, key: str, name: str, value: Any) -> None:
    where = key.rpartition(".")[0]
    if name not in _field_names(node):
        raise ConfigError(_unknown(key, node, where))
    if dataclasses.is_dataclass(getattr(node, name)):
        raise ConfigError(
            f"{key} is a group of keys; allowed: {key}=<option> or {key}.<key>=<value>"
        )
    contract = contracts(type(node))[name]
    check_override(key, value, contract)  # the contract, as a command-line value meets it
    setattr(node, name, _as_field(key, value, contract))


def _as_field(key: str, value: Any, contract: Contract) -> Any:
    """``value`` as field ``contract`` stores it (what a merge into the typed config makes of
    it): an int in a float field is a float, a number in a text field its text, ``yes`` in a
    boolean field true, a tuple a list."""
    if value is None:
        return None
    if contract.kind == "float" and isinstance(value, int) and not isinstance(value, bool):
        return float(value)
    if contract.kind == "bool" and isinstance(value, str):
        return parse_bool(key, value)
    if contract.kind == "str" and not isinstance(value, (str, list, dict)):
        return str(value)
    if contract.kind == "list" and isinstance(value, (list, tuple)):
        if contract.item == "float":
            return [float(v) if isinstance(v, int) and not isinstance(v, bool) else v
                    for v in value]  # fmt: skip
        return [str(v) for v in value] if contract.item == "str" else list(value)
    return value


def _field_names(node) -> list[str]:
    return [f.name for f in dataclasses.fields(node)] if dataclasses.is_dataclass(node) else []


def _unknown(key: str, node, where: str) -> str:
    kind = getattr(node, "kind", None)
    of = f"{where} ({where}={kind})" if where and kind else (where or "the config")
    return f"unknown key {key!r}; allowed keys of {of}: {', '.join(_field_names(node))}"


# ------------------------------------------------------------------------------ settings
@dataclass(frozen=True)
class Setting:
    """One ``key=value`` of a run config as data: the key (a group or a dotted key), its typed
    value, and the value as it was spelled (``1e-3``, ``circle12``), for run names, dry-run
    listings and records. The command line makes these (:func:`crowdexp.compose.setting`);
    nothing below it reads the text back."""

    key: str
    value: Any
    text: str

    @classmethod
    def of(cls, key: str, value: Any) -> Setting:
        """The setting of a typed value, spelled as the command line would spell it."""
        return cls(key, value, value_text(value))

    def override(self) -> str:
        """``key=text``, as on the command line."""
        return f"{self.key}={self.text}"


def value_text(value: Any) -> str:
    """A typed value as command-line text: ``true``, ``null``, ``0.0003`` (floats as
    ``repr``), ``[64,64]``."""
    if isinstance(value, bool):
        return str(value).lower()
    if value is None:
        return "null"
    if isinstance(value, float):
        return repr(value)
    if isinstance(value, (list, tuple)):
        return "[" + ",".join(value_text(v) for v in value) + "]"
    return str(value)


def values_of(settings) -> dict[str, Any]:
    """``{key: value}`` of settings in order (a later setting of a key wins)."""
    return {s.key: s.value for s in settings}


def flat(cfg: RunConfig) -> dict:
    """The config as flat ``{"ppo.lr": 8.75e-05, ...}``."""

    def walk(tree, prefix=""):
        for k, v in tree.items():
            if isinstance(v, dict):
                yield from walk(v, f"{prefix}{k}.")
            else:
                yield f"{prefix}{k}", v

    return dict(walk(asdict(cfg)))


def run_config_from_dict(plain: dict) -> RunConfig:
    """A RunConfig from plain nested values (a saved ``config.yaml``, a composed config): each
    choice group's ``kind`` picks its registered config class. Unknown keys are errors."""
    from omegaconf import OmegaConf
    from omegaconf.errors import OmegaConfBaseException

    plain = dict(plain)
    envs = (plain.get("ppo") or {}).get("num_envs")  # null: resolved once the scenario is set
    typed = {}
    for group in CHOICE_GROUPS:
        node = plain.pop(group, None)
        if node is None:
            continue
        if not isinstance(node, dict) or "kind" not in node:
            raise ConfigError(f"{group}: needs a `kind` (one of the registered {group} options)")
        typed[group] = _typed(group, node)
    try:
        rest = OmegaConf.to_object(OmegaConf.merge(OmegaConf.structured(RunConfig), plain))
    except OmegaConfBaseException as e:
        raise ConfigError(first_lines(e)) from None
    for group, value in typed.items():
        setattr(rest, group, value)
    rest.ppo.num_envs = envs
    return resolve_envs(rest)


def _typed(group: str, node: dict):
    from omegaconf import OmegaConf
    from omegaconf.errors import ConfigKeyError, OmegaConfBaseException

    default = config_of(group, node["kind"])
    try:
        merged = OmegaConf.merge(OmegaConf.structured(default), node)
        return OmegaConf.to_object(merged)
    except ConfigKeyError as e:
        key = getattr(e, "key", None) or first_lines(e)
        allowed = ", ".join(f for f in asdict(default) if f != "kind")
        raise ConfigError(
            f"unknown key {group}.{key} for {group} kind {node['kind']!r}; allowed keys: {allowed}"
        ) from None
    except OmegaConfBaseException as e:
        raise ConfigError(f"{group}: {first_lines(e)}") from None


def build_scenario(cfg: ScenarioConfig) -> Scenario:
    return build("scenario", cfg)


def build_env(cfg: RunConfig, num_envs: int | None = None):
    """The batched simulator of a run (``ppo.num_envs`` environments unless given)."""
    from crowdexp.sim.env import CrowdEnv

    return CrowdEnv(
        build_scenario(cfg.scenario),
        cfg.dynamics,
        num_envs=num_envs or cfg.ppo.num_envs,
        reward=cfg.reward,
        perception=cfg.perception,
        frame=cfg.frame.kind,
        max_steps=cfg.max_steps,
        device=cfg.device,
        seed=cfg.seed,
    )


def flat_choices(cfg: RunConfig) -> dict:
    """The design choices of a run as flat columns (for tables and figures)."""
    out = {
        "scenario": cfg.scenario.label(),
        "perception": cfg.perception.kind,
        "frame": cfg.frame.kind,
        "dynamics": cfg.dynamics.kind,
        "seed": cfg.seed,
        "n_agents": cfg.scenario.n_agents,
    }
    out.update({f"reward.{k}": v for k, v in vars(cfg.reward).items() if k != "kind"})
    return out
