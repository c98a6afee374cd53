"""Scenarios (SPEC section 2): start positions, headings, goals and pillars for a batch.

A scenario is a small class: static blocks (``boxes``) and a seeded ``sample`` that returns a
:class:`Layout` for ``B`` environments. Each kind has one config dataclass beside it and is
registered under its name (:func:`crowdexp.registry.register`), which makes it the option
``scenario=<kind>``. The experiment presets (``circle12`` ...) are the Hydra files
``conf/scenario/<name>.yaml``, each naming its kind and the values that differ from the kind's
defaults; they are the one list that both the command line (``scenario=<name>``) and
:func:`make_scenario` read (with omegaconf only: no Hydra in the simulator).
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass

import torch
from omegaconf import OmegaConf

from crowdexp.errors import ConfigError, check_choice
from crowdexp.params import COUNT_MAX, check_name, param
from crowdexp.paths import conf_dir
from crowdexp.registry import option, options, register
from crowdexp.sim import spatial
from crowdexp.sim.world import ARENA_HALF, POINT_GOAL_HALF, RADIUS

MIN_GAP = 2 * RADIUS + 0.05  # minimum centre distance between two start positions [m]
FORMATIONS = ("grid", "random")  # start formations of the corridor and crossway kinds
MAX_TRIES = 200  # rejection-sampling rounds before a layout is declared impossible


@dataclass
class Layout:
    """Initial state of ``B`` environments of ``N`` agents.

    start ``[B, N, 2]``, heading ``[B, N]``, goal ``[B, N, 2]`` (centre of the goal region),
    goal_half ``[B, N, 2]`` (half extents of the goal region per axis), pillars ``[B, P, 2]``.
    """

    start: torch.Tensor
    heading: torch.Tensor
    goal: torch.Tensor
    goal_half: torch.Tensor
    pillars: torch.Tensor


def _uniform(g: torch.Generator, shape: tuple[int, ...], low: float, high: float) -> torch.Tensor:
    return low + (high - low) * torch.rand(shape, generator=g)


def _too_close(
    pts: torch.Tensor, min_dist: float, fixed: torch.Tensor | None = None
) -> torch.Tensor:
    """Which points lie closer than ``min_dist`` to an earlier point or to a fixed point.

    Only the later point of a close pair is flagged, so redrawing the flagged ones keeps the
    earlier ones and the sampling converges like sequential placement.
    pts ``[B, n, 2]``, fixed ``[B, m, 2]`` -> ``[B, n]`` bool.
    """
    b, n, _ = pts.shape
    if n >= spatial.PAIRS_GRID_MIN:  # cell lists: the same pairs without [B, n, n]
        _, later = spatial.close_pairs(pts, min_dist)
        bad = torch.zeros(b * n, dtype=torch.bool).index_fill_(0, later, True).view(b, n)
    else:
        d = torch.cdist(pts, pts)  # [B, n, n]
        earlier = torch.ones(n, n, dtype=torch.bool).tril(-1)  # j < i
        bad = ((d < min_dist) & earlier).any(-1)
    if fixed is not None and fixed.shape[1] > 0:
        bad |= (torch.cdist(pts, fixed) < min_dist).any(-1)
    return bad


def rejection_sample(
    sample, min_dist: float, what: str, fixed: torch.Tensor | None = None, reject=None
):
    """Draw points with ``sample()`` -> ``[B, n, 2]``, redrawing the ones too close to others.

    ``reject(pts)`` -> ``[B, n]`` bool, if given, flags more points to redraw (a per-point rule).
    """
    pts = sample()
    for _ in range(MAX_TRIES):
        bad = _too_close(pts, min_dist, fixed)
        if reject is not None:
            bad |= reject(pts)
        if not bad.any():
            return pts
        pts = torch.where(bad[..., None], sample(), pts)
    raise ConfigError(f"could not place {what} {min_dist:.2f} m apart in {MAX_TRIES} tries")


def _heading_to(start: torch.Tensor, goal: torch.Tensor) -> torch.Tensor:
    d = goal - start
    return torch.atan2(d[..., 1], d[..., 0])


@dataclass
class ScenarioConfig:
    """Fields every scenario kind has; each kind's config adds its own (``scenario.<field>``)."""

    kind: str = param("circle", "the registered scenario class")
    name: str = param("", "label of the preset, used in run names (empty: the kind)",
                      check=lambda key, v: v == "" or check_name(key, v))  # fmt: skip
    n_agents: int = param(12, "N, the number of agents", ge=1, le=COUNT_MAX)
    world_half: float = param(ARENA_HALF, "the world is [-world_half, world_half]^2, walled [m]",
                              ge=1, le=1000)  # fmt: skip

    def label(self) -> str:
        return self.name or self.kind


class Scenario:
    """Base class. Subclasses set ``name`` and implement :meth:`sample`.

    ``world_half``: the world is the square [-world_half, world_half]^2 closed by walls
    (default 10 m: the 20 m x 20 m arena of SPEC section 1).
    """

    name = "base"

    def __init__(self, n_agents: int, world_half: float = ARENA_HALF):
        self.n_agents = n_agents
        self.world_half = float(world_half)

    def boxes(self) -> torch.Tensor:
        """Solid axis-aligned blocks ``[M, 4]`` as (xmin, ymin, xmax, ymax)."""
        return torch.zeros(0, 4)

    def walls(self) -> torch.Tensor:
        """Free wall segments ``[W, 4]`` (x1, y1, x2, y2) besides the arena and the blocks."""
        return torch.zeros(0, 4)

    def sample(self, batch: int, g: torch.Generator) -> Layout:  # pragma: no cover - abstract
        raise NotImplementedError

    # A scenario whose goals move defines ``update_goals(state)``: the environment calls it after
    # every decision (rewards taken), before it observes (the ring: goals ahead of every agent).


def _random_pillars(g, batch, count, half, avoid: torch.Tensor | None = None) -> torch.Tensor:
    if count == 0:
        return torch.zeros(batch, 0, 2)
    return rejection_sample(
        lambda: _uniform(g, (batch, count, 2), -half, half), MIN_GAP, f"{count} pillars", avoid
    )


@dataclass
class CircleConfig(ScenarioConfig):
    kind: str = "circle"
    radius: float = param(6.0, "radius of the start circle [m]", gt=0, le=1000)
    noise: float = param(0.5, "uniform start/goal noise per axis [m]", ge=0, le=1000)
    pillars: int = param(0, "random pillars in the [-R/2, R/2]^2 square", ge=0, le=100_000)


@register("scenario", "circle", CircleConfig)
class Circle(Scenario):
    """Agents on a circle of radius R walk to the antipodal point (noise +-noise m per axis)."""

    name = "circle"

    def __init__(
        self, n_agents: int, radius: float = 6.0, noise: float = 0.5, pillars: int = 0,
        world_half: float = ARENA_HALF,
    ):  # fmt: skip
        super().__init__(n_agents, world_half)
        half = self.world_half
        if radius + noise + RADIUS > half:
            raise ConfigError(
                f"scenario.radius={radius:g} with scenario.noise={noise:g} does not fit in the "
                f"arena; allowed: radius + noise <= {half - RADIUS:g} m (scenario.world_half="
                f"{half:g})"
            )
        capacity = int(0.3 * radius**2 / (math.pi * (MIN_GAP / 2) ** 2))
        if pillars > capacity:
            raise ConfigError(
                f"scenario.pillars={pillars} does not fit in the [-{radius / 2:g}, "
                f"{radius / 2:g}]^2 square of a circle of radius {radius:g} m; allowed: "
                f"0..{capacity}"
            )
        spacing = 2 * radius * math.sin(math.pi / n_agents) if n_agents > 1 else math.inf
        if spacing < MIN_GAP:
            n_max = int(math.pi / math.asin(min(1.0, MIN_GAP / (2 * radius))))
            raise ConfigError(
                f"scenario.n_agents={n_agents} does not fit on a circle of radius {radius} m "
                f"(at most {n_max})"
            )
        self.radius, self.noise, self.n_pillars = radius, noise, pillars

    def sample(self, batch: int, g: torch.Generator) -> Layout:
        n, r, e = self.n_agents, self.radius, self.noise
        angle = 2 * math.pi * torch.arange(n) / n
        ring = r * torch.stack([angle.cos(), angle.sin()], -1).expand(batch, n, 2)
        start = rejection_sample(
            lambda: ring + _uniform(g, (batch, n, 2), -e, e), MIN_GAP, "starts"
        )
        goal = rejection_sample(lambda: -ring + _uniform(g, (batch, n, 2), -e, e), MIN_GAP, "goals")
        pillars = _random_pillars(g, batch, self.n_pillars, r / 2, torch.cat([start, goal], 1))
        half = torch.full((batch, n, 2), POINT_GOAL_HALF)
        return Layout(start, _heading_to(start, goal), goal, half, pillars)


@dataclass
class TwoGroupsConfig(ScenarioConfig):
    """Config of the corridor and crossway kinds (shared: they take the same parameters)."""

    kind: str = "corridor"
    n_agents: int = param(50, "N, the number of agents", ge=1, le=COUNT_MAX)
    formation: str = param("grid", "start formation", choices=FORMATIONS)


class _TwoGroups(Scenario):
    """Shared code of Corridor and Crossway: two groups, each starting in a 3 m x 3 m square."""

    side = 3.0  # start square side [m]

    def __init__(self, n_agents: int, formation: str = "grid", world_half: float = ARENA_HALF):
        super().__init__(n_agents, world_half)
        self.formation = formation
        self.group_sizes = ((n_agents + 1) // 2, n_agents // 2)
        n = self.group_sizes[0]
        per_side = math.ceil(math.sqrt(n))
        max_grid = int(self.side / MIN_GAP) + 1
        # random sequential packing jams near 55 % area coverage; stay well below it
        max_random = int(0.3 * (self.side + MIN_GAP) ** 2 / (math.pi * (MIN_GAP / 2) ** 2))
        if formation == "grid" and per_side > max_grid:
            raise ConfigError(
                f"scenario.n_agents={n_agents} does not fit: a grid start holds at most "
                f"{2 * max_grid**2} agents"
            )
        if formation == "random" and n > max_random:
            raise ConfigError(
                f"scenario.n_agents={n_agents} does not fit: a random start holds at most "
                f"{2 * max_random} agents (use scenario.formation=grid)"
            )

    def _square(self, g, batch: int, n: int) -> torch.Tensor:
        """``[B, n, 2]`` positions in the unit-centred square [-side/2, side/2]^2."""
        h = self.side / 2
        if self.formation == "random":
            return rejection_sample(lambda: _uniform(g, (batch, n, 2), -h, h), MIN_GAP, "starts")
        k = math.ceil(math.sqrt(n))
        ticks = torch.linspace(-h, h, k) if k > 1 else torch.zeros(1)
        gx, gy = torch.meshgrid(ticks, ticks, indexing="ij")
        cells = torch.stack([gx.flatten(), gy.flatten()], -1)[:n]
        return cells.expand(batch, n, 2).clone()

    def _group(self, g, batch, n, centre, heading, goal) -> tuple[torch.Tensor, ...]:
        start = self._square(g, batch, n) + torch.tensor(centre)
        return (
            start,
            torch.full((batch, n), heading),
            torch.tensor(goal).expand(batch, n, 2),
        )

    def sample(self, batch: int, g: torch.Generator) -> Layout:
        (na, nb), groups = self.group_sizes, self.groups()
        a = self._group(g, batch, na, *groups[0])
        b = self._group(g, batch, nb, *groups[1])
        start, heading, goal = (torch.cat([x, y], 1) for x, y in zip(a, b, strict=True))
        half = torch.full((batch, self.n_agents, 2), 2.0)  # 4 m x 4 m goal boxes
        return Layout(start, heading, goal.clone(), half, torch.zeros(batch, 0, 2))


@register("scenario", "corridor", TwoGroupsConfig)
class Corridor(_TwoGroups):
    """A 4 m wide corridor along x spanning the world; two groups walk towards each other's end
    (starts centred 2.5 m from the ends, goal boxes at the ends)."""

    name = "corridor"

    def boxes(self) -> torch.Tensor:
        h = self.world_half
        return torch.tensor([[-h, 2.0, h, h], [-h, -h, h, -2.0]])

    def groups(self):
        h = self.world_half
        return ((2.5 - h, 0.0), 0.0, (h, 0.0)), ((h - 2.5, 0.0), math.pi, (-h, 0.0))


@register("scenario", "crossway", TwoGroupsConfig)
class Crossway(_TwoGroups):
    """Two 4 m wide corridors crossing at right angles; group A walks +x, group B walks +y."""

    name = "crossway"

    def boxes(self) -> torch.Tensor:
        h = self.world_half
        return torch.tensor(
            [[2.0, 2.0, h, h], [-h, 2.0, -2.0, h], [-h, -h, -2.0, -2.0], [2.0, -h, h, -2.0]]
        )

    def groups(self):
        h = self.world_half
        return ((2.5 - h, 0.0), 0.0, (h, 0.0)), ((0.0, 2.5 - h), math.pi / 2, (0.0, h))


@dataclass
class RandomConfig(ScenarioConfig):
    kind: str = "random"
    n_agents: int = param(20, "N, the number of agents", ge=1, le=COUNT_MAX)
    half_size: float = param(4.0, "starts and goals uniform in [-S, S]^2 [m]", gt=0, le=1000)
    pillars: int = param(18, "random pillars in the same square", ge=0, le=100_000)


@register("scenario", "random", RandomConfig)
class RandomScenario(Scenario):
    """Starts and goals uniform in [-S, S]^2, 0.5 m apart from each other and from pillars.

    Each goal is also redrawn until its own agent's start lies outside the goal region as the
    env tests it (the 0.75 m square enlarged by the agent radius, so more than 0.575 m away on
    some axis, plus ``goal_margin``) and at least ``min_sep`` from it: no agent is done at reset
    or collects the goal reward without walking.
    """

    name = "random"
    min_sep = 0.5
    goal_margin = 1e-3  # [m] beyond the enlarged goal region, against float rounding

    def __init__(
        self, n_agents: int, half_size: float = 4.0, pillars: int = 0,
        world_half: float = ARENA_HALF,
    ):  # fmt: skip
        super().__init__(n_agents, world_half)
        if not 0 < half_size <= self.world_half - RADIUS:
            raise ConfigError(
                f"scenario.half_size={half_size} must lie in (0, {self.world_half - RADIUS}]"
            )
        capacity = int(0.3 * (2 * half_size) ** 2 / (math.pi * (self.min_sep / 2) ** 2))
        if n_agents + pillars > capacity:
            raise ConfigError(
                f"scenario.n_agents={n_agents} with {pillars} pillars does not fit in "
                f"[-{half_size}, {half_size}]^2 (at most {capacity} in all)"
            )
        self.half_size, self.n_pillars = half_size, pillars

    def sample(self, batch: int, g: torch.Generator) -> Layout:
        n, s = self.n_agents, self.half_size
        pillars = _random_pillars(g, batch, self.n_pillars, s)

        def draw():
            return _uniform(g, (batch, n, 2), -s, s)

        def near_own_start(goal):  # [B, n]
            off = goal - start
            inside = (off.abs() <= POINT_GOAL_HALF + RADIUS + self.goal_margin).all(-1)
            return inside | (off.norm(dim=-1) < self.min_sep)

        start = rejection_sample(draw, self.min_sep, "starts", pillars)
        goal = rejection_sample(draw, self.min_sep, "goals", pillars, near_own_start)
        heading = _uniform(g, (batch, n), -math.pi, math.pi)
        half = torch.full((batch, n, 2), POINT_GOAL_HALF)
        return Layout(start, heading, goal, half, pillars)


class FixedLayout(Scenario):
    """A hand-placed layout, the same in every environment (for hand-worked tests and demos).

    start, goal: ``[N, 2]``; heading ``[N]``; pillars ``[P, 2]``; boxes ``[M, 4]``; walls
    ``[W, 4]`` free segments; goal_half: half size of every goal region, a number or per axis.
    """

    name = "fixed"

    def __init__(
        self, start, goal, heading=None, pillars=(), boxes=(), goal_half=POINT_GOAL_HALF,
        world_half: float = ARENA_HALF, walls=(),
    ):  # fmt: skip
        self.start = torch.as_tensor(start, dtype=torch.float32).reshape(-1, 2)
        super().__init__(self.start.shape[0], world_half)
        self._walls = torch.as_tensor(walls, dtype=torch.float32).reshape(-1, 4)
        self.goal = torch.as_tensor(goal, dtype=torch.float32).reshape(-1, 2)
        self.heading = torch.zeros(self.n_agents) if heading is None else torch.as_tensor(heading)
        self.pillars = torch.as_tensor(pillars, dtype=torch.float32).reshape(-1, 2)
        self._boxes = torch.as_tensor(boxes, dtype=torch.float32).reshape(-1, 4)
        self.goal_half = goal_half

    def boxes(self) -> torch.Tensor:
        return self._boxes

    def walls(self) -> torch.Tensor:
        return self._walls

    def sample(self, batch: int, g: torch.Generator) -> Layout:
        def rep(x):
            return x.float().expand(batch, *x.shape).clone()

        half = torch.as_tensor(self.goal_half, dtype=torch.float32).expand(self.n_agents, 2)
        return Layout(
            rep(self.start), rep(self.heading), rep(self.goal), rep(half), rep(self.pillars)
        )


def scenarios() -> dict[str, type[Scenario]]:
    """The registered scenario classes by kind."""
    return {name: opt.target for name, opt in options("scenario").items()}


# environments per iteration of a scenario's reference runs (SPEC 8: 4,800 to 10,000 samples per
# iteration), by preset name; any other scenario gets DEFAULT_ENVS. The one place both the Python
# API (RunConfig) and the command line (crowdexp train scenario=...) read: ppo.num_envs=null
# (the default) means this number, a value given means itself.
REFERENCE_ENVS = {"circle12": 2, "circle12_r4": 2, "random20": 2, "circle30": 1, "crossway50": 1,
                  "corridor50": 1, "crowd1000": 1, "crowd10000": 1,
                  "circle6": 4,  # circle6: a small circle for quick learning checks
                  "ring": 1}  # ring: 38-301 agents, 7,600-60,200 samples  # fmt: skip
DEFAULT_ENVS = 2


def reference_envs(scenario: ScenarioConfig) -> int:
    """The reference number of environments per iteration of ``scenario``, by its name."""
    return REFERENCE_ENVS.get(scenario.label(), DEFAULT_ENVS)


def preset_names() -> list[str]:
    """Names of the scenario presets: the files ``conf/scenario/<name>.yaml``."""
    return sorted(p.stem for p in (conf_dir() / "scenario").glob("*.yaml"))


def preset(name: str) -> ScenarioConfig:
    """The config of preset ``conf/scenario/<name>.yaml``: its kind (or the preset it extends,
    first in its defaults list) with its ``scenario`` values over that kind's defaults."""
    raw = OmegaConf.load(conf_dir() / "scenario" / f"{name}.yaml")
    base = [d.split("@")[0].removeprefix("/scenario/") for d in raw.get("defaults", [])
            if isinstance(d, str) and d != "_self_"]  # fmt: skip
    if len(base) != 1:
        raise ConfigError(f"conf/scenario/{name}.yaml must name its kind first in `defaults`")
    values = OmegaConf.to_container(raw.get("scenario", {}), resolve=True)
    if base[0] in preset_names():
        parent = preset(base[0])
    else:
        parent = option("scenario", base[0]).default()
    try:
        return dataclasses.replace(parent, **values)
    except TypeError as e:
        raise ConfigError(f"conf/scenario/{name}.yaml: {e}") from None


def make_scenario(kind: str, **params) -> Scenario:
    """Build a scenario by kind (``circle``) with its parameters, or by preset name
    (``circle12``, any ``conf/scenario/*.yaml``; ``params`` override the preset's values).
    The parameters are checked against their contracts (:mod:`crowdexp.params`) first, by
    :func:`crowdexp.registry.build`."""
    from crowdexp.registry import build, config_of, parameters

    known = scenarios()
    if kind not in known and kind in preset_names():
        cfg = preset(kind)
        return make_scenario(cfg.kind, **{**parameters(cfg), **params})
    check_choice("scenario", kind, list(known) + preset_names())
    try:
        cfg = config_of("scenario", kind, **params)
    except TypeError as e:
        raise ConfigError(f"scenario {kind!r}: {e}") from None
    return build("scenario", cfg)


# the pedestrian-science scenarios; ``ring`` (the fundamental diagram's closed ring) registers here
from crowdexp.sim import validation_scenarios  # noqa: E402, F401
