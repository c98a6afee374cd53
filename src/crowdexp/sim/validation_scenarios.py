"""Measurement scenarios of pedestrian science: a closed ring at fixed density (fundamental
diagram), one walker in a corridor (RiMEA test 1, a Juelich-style speed check, optionally
rotated), and a room emptying through a bottleneck.

Each is a :class:`~crowdexp.sim.scenarios.Scenario` (or a
:class:`~crowdexp.sim.scenarios.FixedLayout`) with the geometry the measurement needs; the
measurements themselves live in :mod:`crowdexp.analysis.pedestrian.validation`.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch

from crowdexp.errors import ConfigError
from crowdexp.params import COUNT_MAX, param
from crowdexp.registry import register
from crowdexp.sim.scenarios import (
    MIN_GAP,
    FixedLayout,
    Layout,
    Scenario,
    ScenarioConfig,
    rejection_sample,
)
from crowdexp.sim.world import ARENA_HALF, COMFORT_SPEED, DT, RADIUS

MAX_DENSITY = 5.4  # [1/m^2] Weidmann's jam density; a denser fill would overlap
MAX_RING_DENSITY = 5.0  # [1/m^2] about the densest start of the default ring


class Ring(Scenario):
    """A closed annular corridor (``inner`` to ``inner + width`` m from the origin, both walls
    regular polygons of ``sides`` free segments with their corners on the circles) holding
    ``round(density * area)`` agents, everyone walking counter-clockwise for ever.

    Nobody arrives: :meth:`move_goals` puts each agent's goal ``GOAL_LEAD`` m ahead along the
    ring after every decision (the goal region is a 0.1 m square, ``GOAL_LEAD`` m away, and a
    decision moves an agent at most 0.17 m), so the density stays what it was set to.

    Random starts: rows around the ring (``round(width sqrt(density))`` of them, each in the
    middle of its strip of the width, at most as many as fit 2 r + 1 cm apart), each row with its
    share of the agents (in proportion to its length) evenly spaced from a random phase, and
    every agent moved by uniform noise as large as keeps all bodies 1 cm apart (at 0.5 /m^2
    about +-0.45 m along and +-0.5 m across, at 4 /m^2 +-0.05 m); agent ids are shuffled.
    Uniform random placement cannot reach 4 /m^2 with bodies 2 r apart (random sequential
    adsorption jams at about 4.1 /m^2 for r = 0.205 m). The measurement's warm-up lets the crowd
    leave the start's arrangement; a model may keep a structure from it, which the spread over
    seeds shows.
    """

    name = "ring"
    GOAL_LEAD = 3.0  # [m] distance of the goal ahead of the agent
    CLEAR = 2 * RADIUS + 0.01  # [m] minimum centre distance of the starts

    def __init__(
        self, density: float, inner: float = 2.5, width: float = 3.0, sides: int = 48,
        world_half: float = ARENA_HALF,
    ):  # fmt: skip
        if not 0 < density < MAX_DENSITY:
            raise ConfigError(f"density={density} must lie in (0, {MAX_DENSITY}) persons/m^2")
        outer = inner + width
        if inner <= 1 or width <= self.CLEAR or outer + self.GOAL_LEAD >= world_half + 1:
            raise ConfigError(f"a ring {inner}-{outer} m does not fit a {2 * world_half} m world")
        self.inner, self.outer, self.width, self.sides = inner, outer, width, sides
        half = math.pi / sides
        # walkable annulus between the two polygons [m^2]
        self.area = sides * math.sin(half) * math.cos(half) * (outer**2 - inner**2)
        # agent centres stay RADIUS from the walls: the inner polygon's corners, the outer's sides
        self.lo, self.hi = inner + RADIUS + 0.005, outer * math.cos(half) - RADIUS - 0.005
        n = round(density * self.area)
        fit = int((self.hi - self.lo) / self.CLEAR) + 1  # most rows CLEAR apart
        rows = min(max(1, round(width * math.sqrt(density))), fit)
        # row k at the middle of the k-th of `rows` equal strips across the ring (rows about as
        # far apart as the agents along them), kept RADIUS clear of the walls
        strip = width / rows
        self.radii = [min(max(inner + (k + 0.5) * strip, self.lo), self.hi) for k in range(rows)]
        gaps = [b - a for a, b in zip(self.radii, self.radii[1:], strict=False)] or [math.inf]
        # radial noise: rows stay CLEAR apart (a single row: anywhere across)
        s_r = (min(gaps) - self.CLEAR) / 2 if rows > 1 else (self.hi - self.lo) / 2
        across = [min(s_r, r - self.lo + s_r, self.hi - r + s_r) for r in self.radii]
        self.counts = _shares(n, self.radii)
        # angular noise: two neighbours of a row, both at most `across` inside it, stay CLEAR
        # apart (their chord at the smaller radius)
        self.across, self.along = across, []
        for r, c, s_r in zip(self.radii, self.counts, across, strict=True):
            least = 2 * math.asin(min(1.0, self.CLEAR / (2 * (r - s_r))))  # [rad]
            if c * least > 2 * math.pi + 1e-9:
                raise ConfigError(
                    f"density={density} is too high for a {width} m ring (at most about "
                    f"{MAX_RING_DENSITY} persons/m^2)"
                )
            self.along.append((2 * math.pi / max(c, 1) - least) / 2 if c > 1 else math.pi)
        super().__init__(n, world_half)
        self.density = density

    def walls(self) -> torch.Tensor:
        return torch.cat([polygon_segments(self.inner, self.sides),
                          polygon_segments(self.outer, self.sides)])  # fmt: skip

    def sample(self, batch: int, g: torch.Generator) -> Layout:
        parts = []  # per row: radius, angle, radial and angular noise [B, c] each
        for r, c, s_r, s_a in zip(self.radii, self.counts, self.across, self.along, strict=True):
            phase = torch.rand(batch, 1, generator=g) * 2 * math.pi
            ang = phase + 2 * math.pi * torch.arange(c) / c
            parts.append((torch.full((batch, c), r), ang, s_r, s_a))
        r0 = torch.cat([p[0] for p in parts], 1)
        a0 = torch.cat([p[1] for p in parts], 1)
        s_r = torch.cat([torch.full((c,), p[2]) for p, c in zip(parts, self.counts, strict=True)])
        s_a = torch.cat([torch.full((c,), p[3]) for p, c in zip(parts, self.counts, strict=True)])
        rad = (r0 + s_r * (2 * torch.rand(r0.shape, generator=g) - 1)).clamp(self.lo, self.hi)
        ang = a0 + s_a * (2 * torch.rand(a0.shape, generator=g) - 1)
        perm = torch.argsort(torch.rand(batch, self.n_agents, generator=g), 1)  # shuffled ids
        rad, ang = rad.gather(1, perm), ang.gather(1, perm)
        start = torch.stack([rad * ang.cos(), rad * ang.sin()], -1)  # [B, N, 2]
        goal = ring_goals(start, self.GOAL_LEAD)
        half = torch.full((batch, self.n_agents, 2), 0.05)
        return Layout(start, ang + math.pi / 2, goal, half, torch.zeros(batch, 0, 2))

    def move_goals(self, state) -> None:
        """Put every agent's goal ``GOAL_LEAD`` m ahead of it along the ring (in place)."""
        state.goal = ring_goals(state.pos, self.GOAL_LEAD)


# the densities the fundamental diagram measures [1/m^2] (its rule's range,
# crowdexp.analysis.pedestrian.validation.FD_RULE_RANGE), drawn per episode by the ring training
# scenario
RING_DENSITIES = (0.5, 4.0)


def ring_area(inner: float, width: float, sides: int) -> float:
    """The walkable area between the ring's two wall polygons [m^2] (:class:`Ring`'s)."""
    half = math.pi / sides
    return sides * math.sin(half) * math.cos(half) * ((inner + width) ** 2 - inner**2)


RING_MAX_AGENTS = round(RING_DENSITIES[1] * ring_area(2.5, 3.0, 48))  # 301


@dataclass
class RingConfig(ScenarioConfig):
    """Config of the ``ring`` kind (:class:`RingTraining`): the closed ring of ``crowdexp
    validate fd`` as a training scenario, its density drawn per episode."""

    kind: str = "ring"
    n_agents: int = param(
        RING_MAX_AGENTS,
        "the most agents, at density_max: round(density_max x area), 301 for the defaults (an "
        "episode holds round(density x area) of them)",
        ge=1, le=COUNT_MAX,
    )  # fmt: skip
    density_min: float = param(RING_DENSITIES[0], "lowest density drawn per episode [1/m^2]",
                               gt=0, le=MAX_RING_DENSITY)  # fmt: skip
    density_max: float = param(RING_DENSITIES[1], "highest density drawn per episode [1/m^2]",
                               gt=0, le=MAX_RING_DENSITY)  # fmt: skip
    inner: float = param(2.5, "inner radius of the ring [m]", gt=1, le=100)
    width: float = param(3.0, "width of the ring [m]", gt=2 * RADIUS + 0.01, le=100)
    sides: int = param(48, "sides of each wall polygon", ge=8, le=1000)


@register("scenario", "ring", RingConfig)
class RingTraining(Scenario):
    """The closed ring of the fundamental-diagram check (:class:`Ring`: same walls, starts and
    goals) for training: each reset draws one density uniform in ``[density_min,
    density_max]`` (shared by the reset's environments) and places ``round(density x area)``
    agents as the check does; after every decision each agent's goal is put
    :attr:`Ring.GOAL_LEAD` m ahead of it along the ring (:meth:`update_goals`, called by the
    environment before it observes), so nobody arrives and an episode runs to ``max_steps``.
    The number of agents changes from reset to reset; ``n_agents`` is the most, at
    ``density_max``. Success rate, time to goal and the energy bound mean nothing here (no
    goal is ever reached); reward, energy, speed and contacts do.
    """

    name = "ring"

    def __init__(
        self, n_agents: int = RING_MAX_AGENTS, density_min: float = RING_DENSITIES[0],
        density_max: float = RING_DENSITIES[1], inner: float = 2.5, width: float = 3.0,
        sides: int = 48, world_half: float = ARENA_HALF,
    ):  # fmt: skip
        if density_min > density_max:
            raise ConfigError(
                f"scenario.density_min={density_min:g} exceeds scenario.density_max="
                f"{density_max:g}; allowed: density_min <= density_max"
            )
        self.geometry = (inner, width, sides, world_half)
        self.densest = Ring(density_max, *self.geometry)  # checks the fit of the densest start
        lowest = Ring(density_min, *self.geometry)
        if lowest.n_agents < 2:
            raise ConfigError(
                f"scenario.density_min={density_min:g} puts {lowest.n_agents} agents in the "
                f"{lowest.area:.1f} m^2 ring; allowed: at least 2 agents"
            )
        most = self.densest.n_agents
        if n_agents != most:
            raise ConfigError(
                f"scenario.n_agents={n_agents} is not the ring's most agents, round(density_max "
                f"{density_max:g} x {self.densest.area:.1f} m^2) = {most}; allowed: "
                f"scenario.n_agents={most}"
            )
        super().__init__(most, world_half)
        self.density_min, self.density_max = density_min, density_max
        self.area = self.densest.area
        self.density = density_max  # the density of the last reset

    def walls(self) -> torch.Tensor:
        return self.densest.walls()

    def draw_density(self, g: torch.Generator) -> float:
        """One density, uniform in ``[density_min, density_max]``, from ``g``."""
        u = float(torch.rand((), generator=g))
        return self.density_min + (self.density_max - self.density_min) * u

    def sample(self, batch: int, g: torch.Generator) -> Layout:
        self.density = self.draw_density(g)
        return Ring(self.density, *self.geometry).sample(batch, g)

    def update_goals(self, state) -> None:
        """Every agent's goal :attr:`Ring.GOAL_LEAD` m ahead of it along the ring (in place)."""
        state.goal = ring_goals(state.pos, Ring.GOAL_LEAD)


def _shares(n: int, radii: list[float]) -> list[int]:
    """``n`` split over rows in proportion to their radii (largest remainders)."""
    exact = [n * r / sum(radii) for r in radii]
    counts = [math.floor(e) for e in exact]
    for k in sorted(range(len(radii)), key=lambda k: counts[k] - exact[k])[: n - sum(counts)]:
        counts[k] += 1
    return counts


def polygon_segments(radius: float, sides: int) -> torch.Tensor:
    """A regular polygon with ``sides`` corners on the circle of ``radius`` about the origin, as
    ``[sides, 4]`` segments (x1, y1, x2, y2), counter-clockwise."""
    a = 2 * math.pi * torch.arange(sides + 1, dtype=torch.float64) / sides
    pts = torch.stack([radius * a.cos(), radius * a.sin()], -1).float()
    return torch.cat([pts[:-1], pts[1:]], 1)


# a decision's step at the free speed, for the inward turn of the ring goals [m]
_STEP = COMFORT_SPEED * DT


def ring_goals(pos: torch.Tensor, lead: float) -> torch.Tensor:
    """Goals ``lead`` m ahead of ``pos [..., 2]`` along the counter-clockwise ring about the
    origin: along the tangent turned inwards by ``asin(step / 2 r)`` (step: one decision at the
    comfort speed), so that walking one decision towards the goal ends on the circle it started
    on (straight along the tangent would drift outwards by ``step^2 / 2 r`` per decision)."""
    r = pos.norm(dim=-1, keepdim=True).clamp_min(1e-6)
    radial = pos / r
    tangent = torch.stack([-radial[..., 1], radial[..., 0]], -1)
    turn = torch.asin((_STEP / (2 * r)).clamp(max=1.0))
    return pos + lead * (turn.cos() * tangent - turn.sin() * radial)


def walker_corridor(
    measured: float, width: float, angle_deg: float = 0.0, lead: float = 1.0
) -> tuple[FixedLayout, torch.Tensor, torch.Tensor]:
    """One walker in a corridor of ``width`` whose measured section is ``measured`` m long,
    rotated by ``angle_deg`` about the origin; ``lead`` m of corridor before and after it.

    The walker starts at the start of the measured section heading along the corridor; its goal
    (a small square) lies ``lead / 2`` beyond the end, so it walks through the end at full
    speed. Returns the scenario, the start point ``[2]`` and the unit axis ``[2]`` of the
    corridor (travel time = time until ``(p - start) . axis`` reaches ``measured``).
    """
    a = math.radians(angle_deg)
    axis = torch.tensor([math.cos(a), math.sin(a)])
    normal = torch.tensor([-math.sin(a), math.cos(a)])
    half_len, w = measured / 2 + lead, width / 2

    def at(u: float, v: float) -> list[float]:
        return (u * axis + v * normal).tolist()

    walls = [
        at(-half_len, -w) + at(half_len, -w), at(half_len, w) + at(-half_len, w),
        at(-half_len, w) + at(-half_len, -w), at(half_len, -w) + at(half_len, w),
    ]  # fmt: skip
    start = at(-measured / 2, 0.0)
    goal = at(measured / 2 + lead / 2, 0.0)
    world = math.ceil(half_len + w) + 1.0
    scenario = FixedLayout(
        [start], [goal], heading=[a], walls=walls, world_half=world, goal_half=0.1
    )
    scenario.name = "walker_corridor"
    return scenario, torch.tensor(start), axis


class Bottleneck(Scenario):
    """A room (x < 0) emptying through a bottleneck ``width`` wide and ``depth`` long in a
    wall at x in [0, depth]; agents start uniform in x in [-h + 0.5, -1], |y| <= 4.5 and head
    for a goal box on the far side (x in [h - 2.5, h - 0.5])."""

    name = "bottleneck"

    def __init__(
        self, n_agents: int = 100, width: float = 1.2, depth: float = 0.4,
        world_half: float = 10.0,
    ):  # fmt: skip
        super().__init__(n_agents, world_half)
        if not 2 * RADIUS < width < 2 * world_half - 1:
            raise ConfigError(f"width={width} must lie in ({2 * RADIUS}, {2 * world_half - 1}) m")
        room = (world_half - 1.5) * 9.0  # [m^2] start area
        if n_agents > int(0.3 * room / (math.pi * (MIN_GAP / 2) ** 2)):
            raise ConfigError(f"n_agents={n_agents} do not fit in the room")
        self.width, self.depth = width, depth

    def boxes(self) -> torch.Tensor:
        h, w, d = self.world_half, self.width / 2, self.depth
        return torch.tensor([[0.0, w, d, h], [0.0, -h, d, -w]])

    def sample(self, batch: int, g: torch.Generator) -> Layout:
        n, h = self.n_agents, self.world_half
        lo = torch.tensor([-h + 0.5, -4.5])
        hi = torch.tensor([-1.0, 4.5])

        def draw():
            return lo + (hi - lo) * torch.rand(batch, n, 2, generator=g)

        start = rejection_sample(draw, MIN_GAP, "starts")
        goal = torch.tensor([h - 1.5, 0.0]).expand(batch, n, 2)
        half = torch.tensor([1.0, 3.0]).expand(batch, n, 2)
        heading = torch.zeros(batch, n)
        return Layout(start, heading, goal.clone(), half.clone(), torch.zeros(batch, 0, 2))
