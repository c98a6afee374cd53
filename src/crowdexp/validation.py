"""Declarative checks of user input: the type, finiteness and range of every number of a run,
names that become paths, writable output roots, and the memory a run would need.

One rule per config key (:data:`RULES`, keyed like the override: ``ppo.lr``), checked twice:
on the override text before Hydra composes (:func:`check_value`, so ``ppo.lr=abc`` names the key
and the range) and on the composed :class:`~crowdexp.config.RunConfig` (:func:`check_run`, which
also catches values that come from YAML files or from Python). Every message reads
``<key>=<value> ...; allowed: ...`` and becomes one ``error:`` line with exit code 2.

The rules live here rather than in each dataclass so that the planned registry of per-choice
config classes can take them along unchanged (a test checks that every numeric field of the run
config has a rule).
"""

from __future__ import annotations

import dataclasses
import math
import os
import re
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from crowdexp.errors import ConfigError


# ------------------------------------------------------------------------------------- rules
@dataclass(frozen=True)
class Rule:
    """A number's type and range: ``kind`` int | float, bounds ``ge``/``gt``/``le``/``lt``.

    Floats must be finite unless ``inf_ok`` (NaN never passes); ``also`` lists extra allowed
    values outside the range (``n_jobs=-1``).
    """

    kind: str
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


def Int(**kw) -> Rule:  # noqa: N802 - reads like a type in the table below
    return Rule("int", **kw)


def Float(**kw) -> Rule:  # noqa: N802
    return Rule("float", **kw)


SEED_MAX = 2**31 - 1
# Upper bounds: counts and sizes any machine can meet (memory beyond them: check_memory).
# Reward scales stay <= 1e6 and v_0 <= 10 m/s so that every term stays finite in float32:
# |v - v_0|^c_e <= 12^10 = 6.2e10, times 1e6, summed over 10^5 decisions, is < 1e22 << 3.4e38.
SCALE_MAX = 1e6
COUNT_MAX = 1_000_000
RULES: dict[str, Rule] = {
    # run
    "seed": Int(ge=0, le=SEED_MAX),
    "seeds": Int(ge=1, le=10_000),
    "n_jobs": Int(ge=1, le=4096, also=(-1,)),
    "threads": Int(ge=1, le=256),  # and at most this machine's cores (crowdexp.train)
    "max_steps": Int(ge=1, le=100_000),
    "checkpoint_every": Int(ge=1, le=COUNT_MAX),
    "eval_episodes": Int(ge=0, le=10_000),
    "log_every": Int(ge=1, le=COUNT_MAX),
    # scenario (sizes beyond these bounds: see estimate_bytes and check_scenario_fits)
    "scenario.n_agents": Int(ge=1, le=COUNT_MAX),
    "scenario.radius": Float(gt=0, le=1000),
    "scenario.noise": Float(ge=0, le=1000),
    "scenario.pillars": Int(ge=0, le=100_000),
    "scenario.half_size": Float(gt=0, le=1000),
    "scenario.world_half": Float(gt=0, le=1000),
    # perception
    "perception.k_neighbours": Int(ge=1, le=1000),
    "perception.sight_radius": Float(gt=0, le=10_000),
    "perception.n_rays": Int(ge=1, le=4096),
    "perception.half_angle": Float(gt=0, le=180),
    "perception.max_dist": Float(gt=0, le=10_000),
    "perception.stack": Int(ge=1, le=64),
    # reward (SPEC section 6): scales bounded so every term stays finite (above)
    "reward.c_g": Float(ge=0, le=SCALE_MAX),
    "reward.c_p": Float(ge=0, le=SCALE_MAX),
    "reward.c_v": Float(ge=0, le=SCALE_MAX),
    "reward.c_e": Float(gt=0, le=10),
    "reward.c_c": Float(ge=0, le=SCALE_MAX),
    "reward.c_t": Float(ge=0, le=SCALE_MAX),
    "reward.v_0": Float(ge=0, le=10),
    "reward.e_s": Float(ge=0, le=SCALE_MAX),
    "reward.e_w": Float(ge=0, le=SCALE_MAX),
    # model
    "model.log_std_init": Float(ge=-20, le=5),
    # ppo
    "ppo.lr": Float(gt=0, le=1),
    "ppo.gamma": Float(gt=0, le=1),
    "ppo.gae_lambda": Float(ge=0, le=1),
    "ppo.clip_coef": Float(gt=0, le=10),
    "ppo.target_kl": Float(gt=0, inf_ok=True),  # .inf disables the early stop
    "ppo.ent_coef": Float(ge=0, le=SCALE_MAX),
    "ppo.ent_decay": Float(gt=0, le=1),
    "ppo.ent_decay_every": Int(ge=1, le=COUNT_MAX),
    "ppo.vf_coef": Float(ge=0, le=SCALE_MAX),
    "ppo.max_grad_norm": Float(gt=0, inf_ok=True),  # inf: no clipping
    "ppo.epochs": Int(ge=1, le=10_000),
    "ppo.minibatch_size": Int(ge=1, le=100_000_000),
    "ppo.iterations": Int(ge=1, le=COUNT_MAX),
    "ppo.num_envs": Int(ge=1, le=65_536),
}
LAYER_KEYS = ("proprio_layers", "neighbour_layers", "common_layers", "ray_layers")
MAX_WIDTH = 65_536
BOOL_TEXT = {"true": True, "false": False, "yes": True, "no": False, "1": True, "0": False}
NAME_RE = re.compile(r"[A-Za-z0-9][A-Za-z0-9_.+-]*")


# ------------------------------------------------------------------------------- parsing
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


def parse_int(key: str, text: str, **bounds) -> int:
    """An integer option of a command (``episodes=4``), with ``ge``/``le`` bounds."""
    return parse_number(key, text, Int(**bounds))


def check_value(key: str, text: str, field_type: Any) -> None:
    """Check the text of override ``key=text`` for a schema field of ``field_type``."""
    if text.strip().lower() in ("null", "none", "~"):
        if key == "run_dir":
            return
        allowed = rule.allowed() if (rule := RULES.get(key)) else "a value"
        raise ConfigError(f"{key}={text!r}: a value is required here; allowed: {allowed}")
    if key in ("run_dir", "out_root"):
        check_path(key, text.strip().strip("'\""))
    rule = RULES.get(key)
    if rule is not None:
        parse_number(key, text, rule)
    elif field_type in (bool, "bool"):
        parse_bool(key, text)
    elif key.startswith("model.") and key.split(".", 1)[1] in LAYER_KEYS:
        check_layers(key, text)
    elif key == "scenario.name":
        check_name(key, text)


def check_layers(key: str, value: Any) -> list[int]:
    """A list of hidden widths, ``[64,64]`` (text or list); ConfigError naming the rule."""
    allowed = f"a non-empty list of integer widths in [1, {MAX_WIDTH}], e.g. [64,64]"
    items = value
    if isinstance(value, str):
        s = value.strip()
        if not (s.startswith("[") and s.endswith("]")):
            raise ConfigError(f"{key}={value!r} is not a list; allowed: {allowed}")
        items = [x.strip() for x in s[1:-1].split(",") if x.strip()]
    try:
        widths = [int(w) for w in items]
    except (TypeError, ValueError):
        raise ConfigError(f"{key}={value!r} is invalid; allowed: {allowed}") from None
    if not widths or any(not 1 <= w <= MAX_WIDTH for w in widths):
        raise ConfigError(f"{key}={value!r} is out of range; allowed: {allowed}")
    return widths


def check_name(key: str, value: str) -> str:
    """A name that becomes one path component: letters, digits, ``_ . + -``, no ``..``."""
    if not NAME_RE.fullmatch(str(value)) or ".." in str(value) or len(str(value)) > 100:
        raise ConfigError(
            f"{key}={value!r} is not a valid name; allowed: letters, digits and _ . + - "
            "(one path component, no '..', at most 100 characters)"
        )
    return str(value)


# ---------------------------------------------------------------------------------- paths
def check_writable_dir(key: str, path: str | Path) -> Path:
    """Raise ConfigError unless ``path`` is, or can be created as, a writable directory.

    Nothing is created: the nearest existing ancestor must be a writable directory.
    """
    p = check_path(key, path)
    if p.exists() and not p.is_dir():
        raise ConfigError(f"{key}={str(path)!r} is not a directory; allowed: a directory path")
    probe = p
    while not probe.exists():
        if probe.parent == probe:
            break
        probe = probe.parent
    if not probe.is_dir():
        raise ConfigError(
            f"{key}={str(path)!r}: {probe} is a file, not a directory; allowed: a directory path"
        )
    if not os.access(probe, os.W_OK | os.X_OK):
        raise ConfigError(f"{key}={str(path)!r}: {probe} is not writable; allowed: a writable path")
    return p


NAME_MAX, PATH_MAX = 255, 4000  # bytes of one path component and of a whole path (Linux)
SYSTEM_ROOTS = ("/proc", "/sys", "/dev")


def check_path(key: str, path: str | Path) -> Path:
    """A path the file system can hold: not empty, components of at most 255 bytes, at most
    4000 bytes in all, no NUL, not under /proc, /sys or /dev, no symlink loop."""
    text = str(path)
    allowed = "a path of names up to 255 bytes, not under /proc, /sys or /dev"
    if not text.strip():
        raise ConfigError(f"{key}={text!r} is empty; allowed: {allowed}")
    if "\0" in text or len(text.encode(errors="replace")) > PATH_MAX:
        raise ConfigError(f"{key}={text[:60]!r}... is too long or not a path; allowed: {allowed}")
    long = [c for c in Path(text).parts if len(c.encode(errors="replace")) > NAME_MAX]
    if long:
        raise ConfigError(
            f"{key}={text[:60]!r}: the name {long[0][:20]!r}... has {len(long[0])} characters; "
            f"allowed: {allowed}"
        )
    p = Path(text).expanduser()
    try:
        resolved = p.resolve(strict=False)
    except (OSError, RuntimeError) as e:  # a symlink loop
        raise ConfigError(f"{key}={text!r} cannot be resolved ({e}); allowed: {allowed}") from None
    if any(resolved == Path(r) or Path(r) in resolved.parents for r in SYSTEM_ROOTS):
        raise ConfigError(f"{key}={text!r} is a system directory; allowed: {allowed}")
    return p


def check_under(key: str, root: Path, path: Path) -> Path:
    """``path`` resolved must lie inside ``root`` resolved (``..`` and symlinks followed)."""
    if not inside(root, path):
        raise ConfigError(
            f"{key}={str(path)!r} leaves {str(root)!r}; allowed: a path inside {str(root)!r} "
            "(no '..' out of it, no symlink out of it)"
        )
    return path


def inside(root: Path, path: Path) -> bool:
    """Whether ``path`` lies inside ``root`` (both resolved, no symlink escape)."""
    try:
        path.resolve().relative_to(root.resolve())
        return True
    except ValueError:
        return False


# ---------------------------------------------------------------------------- run config
def check_run(cfg) -> None:
    """Every numeric field of a RunConfig against :data:`RULES`, the names, pillar room."""
    for key, value in _leaves(cfg):
        rule = RULES.get(key)
        if rule is not None:
            rule.check(key, value)
        elif isinstance(value, float) and not math.isfinite(value):
            raise ConfigError(f"{key}={value!r} is not finite; allowed: a finite number")
    for name in LAYER_KEYS:
        check_layers(f"model.{name}", list(getattr(cfg.model, name)))
    check_name("scenario.name", cfg.scenario.label())
    check_scenario_fits(cfg)


def _leaves(node, prefix: str = ""):
    for f in dataclasses.fields(node):
        value = getattr(node, f.name)
        key = f"{prefix}{f.name}"
        if dataclasses.is_dataclass(value):
            yield from _leaves(value, key + ".")
        else:
            yield key, value


def check_scenario_fits(cfg) -> None:
    """Pillars of a circle scenario must fit in its [-R/2, R/2]^2 square (random packing)."""
    from crowdexp.sim.scenarios import MIN_GAP
    from crowdexp.sim.world import ARENA_HALF, RADIUS

    s = cfg.scenario
    half = getattr(s, "world_half", ARENA_HALF)
    if s.kind == "circle" and s.radius + s.noise + RADIUS > half:
        raise ConfigError(
            f"scenario.radius={s.radius:g} with scenario.noise={s.noise:g} does not fit in the "
            f"arena; allowed: radius + noise <= {half - RADIUS:g} m (scenario.world_half={half:g})"
        )
    if s.kind == "circle" and s.pillars > 0:
        capacity = int(0.3 * s.radius**2 / (math.pi * (MIN_GAP / 2) ** 2))
        if s.pillars > capacity:
            raise ConfigError(
                f"scenario.pillars={s.pillars} does not fit in the [-{s.radius / 2:g}, "
                f"{s.radius / 2:g}]^2 square of a circle of radius {s.radius:g} m; allowed: "
                f"0..{capacity}"
            )


# --------------------------------------------------------------------------------- memory
GB = 1e9


# Calibrated on peak RSS over the RSS after imports (one CPU thread, 5 steps after a reset;
# tests/test_memory_estimate.py): a fixed first-use cost, a cost per agent, and per pair or
# per neighbour where the dense [B, N, N + P] searches or the cell lists run.
SIM_OVERHEAD = 32e6  # allocator pools and first-use buffers of torch (measured 29-38 MB)
AGENT_BYTES = 2_000  # state, physics through cell lists, rewards (measured 1.75-1.85 kB)
PAIR_BYTES = 64  # per agent pair of a dense search (16 float32 temporaries)
KNN_GRID_BYTES = 400  # per agent and neighbour through cell lists (measured ~3.8 kB at K = 10)
RAY_BYTES = 100  # per agent and ray
RAY_PAIR_BYTES = 60  # per agent and disc (or wall) a ray fan is tested against


def sim_bytes(batch: int, agents: int, pillars: int = 0, k: int = 0, rays: int = 0,
              segments: int = 4, ray_agents: bool = True) -> float:  # fmt: skip
    """Peak bytes of a simulator reset and step (float32, temporaries included), within a
    factor of two of the measured peak from 12 to 10,000 agents (tests/test_memory_estimate).

    Dense searches (``[B, N, N + P]``) run below :data:`crowdexp.sim.spatial.PAIRS_GRID_MIN`
    (contacts, layouts) and :data:`~crowdexp.sim.spatial.KNN_GRID_MIN` agents (K nearest);
    above them cell lists cost per agent (and per neighbour). ``rays``: rays per agent (one
    decision), cast at the agents' discs (``ray_agents``, perception ``rays``) or at pillars and
    walls only (``hybrid``).
    """
    from crowdexp.sim.spatial import KNN_GRID_MIN, PAIRS_GRID_MIN

    a, m = batch * agents, agents + pillars
    total = SIM_OVERHEAD + a * AGENT_BYTES
    if agents < PAIRS_GRID_MIN:
        total += a * m * PAIR_BYTES + batch * m * m * 16  # contacts, layout sampling
    if k:
        total += a * m * PAIR_BYTES if agents < KNN_GRID_MIN else a * k * KNN_GRID_BYTES
    if rays:
        discs = m if ray_agents else pillars
        total += a * rays * RAY_BYTES + a * (discs + segments) * RAY_PAIR_BYTES
    return float(total)


def estimate_bytes(cfg) -> dict[str, float]:
    """Peak bytes of a training run, per part: ``sim``, ``rollout``, ``values``, ``update``;
    within a factor of two of the measured peak RSS of training circle12 (8 environments),
    crowd1000 and crowd10000 (tests/test_memory_estimate.py)."""
    s, p, m, ppo = cfg.scenario, cfg.perception, cfg.model, cfg.ppo
    pillars = getattr(s, "pillars", 0)
    k = getattr(p, "k_neighbours", 0)
    rays = getattr(p, "n_rays", 0)
    r = rays * getattr(p, "stack", 1)
    obs = 8 + 5 * k + r  # floats per agent and step: self, neighbours (+ mask), rays
    samples = cfg.max_steps * ppo.num_envs * s.n_agents
    width = max(max(getattr(m, name)) for name in LAYER_KEYS)
    depth = sum(len(getattr(m, name)) for name in LAYER_KEYS)
    minibatch = min(ppo.minibatch_size, samples)
    return {
        "sim": sim_bytes(
            ppo.num_envs, s.n_agents, pillars, k, rays, ray_agents=p.kind == "rays"
        ),  # fmt: skip
        "rollout": samples * (obs + 16) * 4.0 * 2,  # the buffer and its flattened live copy
        # the values of every visited observation in one pass (crowdexp.rl.ppo.collect_rollout):
        # [samples, K + 1, width] (the factors 1.5 and 1.25 are fitted to the measured peaks)
        "values": samples * (k + 1) * width * 4.0 * 1.5,
        # activations, kept for backward: [minibatch, K + 1, width] per layer
        "update": minibatch * (k + 1) * width * depth * 4.0 * 1.25,
    }


_KEYS_OF_PART = {
    "sim": "ppo.num_envs={num_envs}, scenario.n_agents={n}, scenario.pillars={pillars}",
    "rollout": "max_steps={max_steps}, ppo.num_envs={num_envs}, scenario.n_agents={n}, "
    "perception.k_neighbours={k}",
    "values": "max_steps={max_steps}, ppo.num_envs={num_envs}, scenario.n_agents={n}, "
    "perception.k_neighbours={k}, model widths up to {w}",
    "update": "ppo.minibatch_size={mb}, perception.k_neighbours={k}, model widths up to {w}",
}


def memory_limit(device: str = "cpu") -> float:
    """Bytes a run may plan to use: 90 % of the device's (or this machine's) memory."""
    if device.startswith("cuda"):
        import torch

        if torch.cuda.is_available():
            return 0.9 * torch.cuda.get_device_properties(torch.device(device)).total_memory
    try:
        return 0.9 * os.sysconf("SC_PAGE_SIZE") * os.sysconf("SC_PHYS_PAGES")
    except (ValueError, OSError, AttributeError):
        return 64 * GB


def check_memory(cfg) -> None:
    """Refuse, before allocating anything, a run whose estimate exceeds the memory limit."""
    parts = estimate_bytes(cfg)
    total, limit = sum(parts.values()), memory_limit(cfg.device)
    if total <= limit:
        return
    worst = max(parts, key=parts.get)
    s, p, ppo = cfg.scenario, cfg.perception, cfg.ppo
    keys = _KEYS_OF_PART[worst].format(
        num_envs=ppo.num_envs, n=s.n_agents, pillars=getattr(s, "pillars", 0),
        max_steps=cfg.max_steps, k=getattr(p, "k_neighbours", 0), mb=ppo.minibatch_size,
        w=max(max(getattr(cfg.model, name)) for name in LAYER_KEYS),
    )  # fmt: skip
    raise ConfigError(
        f"{keys}: the run would need about {total / GB:.1f} GB ({worst} {parts[worst] / GB:.1f} "
        f"GB); allowed: at most {limit / GB:.1f} GB (90 % of {cfg.device} memory)"
    )
