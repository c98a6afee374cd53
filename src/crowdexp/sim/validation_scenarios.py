"""Measurement scenarios of pedestrian science: a filled corridor (fundamental diagram), one
walker in a corridor (RiMEA test 1, a Juelich-style speed check, optionally rotated), and a
room emptying through a bottleneck.

Each is a :class:`~crowdexp.sim.scenarios.Scenario` (or a
:class:`~crowdexp.sim.scenarios.FixedLayout`) with the geometry the measurement needs; the
measurements themselves live in :mod:`crowdexp.analysis.validation`.
"""

from __future__ import annotations

import math

import torch

from crowdexp.errors import ConfigError
from crowdexp.sim.scenarios import MIN_GAP, FixedLayout, Layout, Scenario, _rejection_sample
from crowdexp.sim.world import RADIUS

MAX_DENSITY = 5.4  # [1/m^2] Weidmann's jam density; a denser fill would overlap


class FlowCorridor(Scenario):
    """A straight corridor along x, ``width`` wide, filled over ``fill_length`` (centred on
    x = 0) at ``density`` agents/m^2; everyone heads +x to a goal box at the far end.

    The fill is a staggered lattice (rows across the corridor, ``round(width sqrt(density))``
    of them, columns spaced to give the density) with ``jitter`` m of uniform noise per axis.
    """

    name = "flow_corridor"

    def __init__(
        self, density: float, width: float = 3.0, fill_length: float = 30.0,
        world_half: float = 30.0, jitter: float = 0.02,
    ):  # fmt: skip
        if not 0 < density < MAX_DENSITY:
            raise ConfigError(f"density={density} must lie in (0, {MAX_DENSITY}) persons/m^2")
        if fill_length / 2 + 1 > world_half or width / 2 >= world_half:
            raise ConfigError(f"fill_length={fill_length} does not fit a {2 * world_half} m world")
        self.rows = max(1, round(width * math.sqrt(density)))
        self.dy = width / self.rows
        self.dx = 1.0 / (density * self.dy)  # one agent per dx * dy
        if min(math.hypot(self.dx / 2, self.dy), self.dx) < 2 * RADIUS + 2 * jitter:
            raise ConfigError(f"density={density} is too high for a corridor {width} m wide")
        self.cols = max(1, round(fill_length / self.dx))
        super().__init__(self.rows * self.cols, world_half)
        self.density, self.width, self.fill_length, self.jitter = (
            density, width, fill_length, jitter
        )  # fmt: skip

    def boxes(self) -> torch.Tensor:
        h, w = self.world_half, self.width / 2
        return torch.tensor([[-h, w, h, h], [-h, -h, h, -w]])

    def sample(self, batch: int, g: torch.Generator) -> Layout:
        col, row = torch.meshgrid(torch.arange(self.cols), torch.arange(self.rows), indexing="ij")
        x = (col + 0.5 + 0.5 * (row % 2)) * self.dx - self.cols * self.dx / 2 - self.dx / 4
        y = (row + 0.5) * self.dy - self.width / 2
        lattice = torch.stack([x.flatten(), y.flatten()], -1).float()  # [N, 2]
        noise = (torch.rand(batch, self.n_agents, 2, generator=g) * 2 - 1) * self.jitter
        start = lattice + noise
        goal = torch.tensor([self.world_half - 1.0, 0.0]).expand(batch, self.n_agents, 2)
        half = torch.tensor([1.0, self.width / 2]).expand(batch, self.n_agents, 2)
        zeros = torch.zeros(batch, self.n_agents)
        return Layout(start, zeros, goal.clone(), half.clone(), torch.zeros(batch, 0, 2))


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

        start = _rejection_sample(draw, MIN_GAP, "starts")
        goal = torch.tensor([h - 1.5, 0.0]).expand(batch, n, 2)
        half = torch.tensor([1.0, 3.0]).expand(batch, n, 2)
        heading = torch.zeros(batch, n)
        return Layout(start, heading, goal.clone(), half.clone(), torch.zeros(batch, 0, 2))
