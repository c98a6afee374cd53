"""Observation models (SPEC section 5): reference frames x perception models.

An observation is a dict of per-agent tensors with fixed keys:

- ``self`` ``[B, N, 8]``: proprioception in the chosen frame, every entry of order 1
  (positions divided by the world's half size, offsets by ``POS_SCALE`` = 10 m, so that what
  an agent sees around it means the same in every world size);
- ``neighbours`` ``[B, N, K, 4]`` and ``neighbour_mask`` ``[B, N, K]`` (perception ``agents``,
  ``hybrid``): the K nearest live agents (and pillars) within the sight radius, nearest first;
- ``rays`` ``[B, N, stack * R * 2]`` (perception ``rays``, ``hybrid``): per ray (hit flag,
  1 - distance / max distance), the last ``stack`` decisions, newest first.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch

from crowdexp.errors import check_choice
from crowdexp.params import param
from crowdexp.registry import build, option, options, register
from crowdexp.sim import spatial
from crowdexp.sim.physics import const
from crowdexp.sim.rays import cast_rays, ray_features
from crowdexp.sim.world import ARENA_HALF, RADIUS, V_MAX

FRAMES = ("absolute", "relative", "egocentric")
POS_SCALE = ARENA_HALF  # offsets (goal, neighbours) are divided by this, in every world
VEL_SCALE = V_MAX  # velocities are divided by this


# ------------------------------------------------------------------------------ frames
@dataclass
class FrameConfig:
    """Reference frame of every observation part; a frame has no parameters."""

    kind: str = param("egocentric", "the reference frame of every observation part")


for _frame in FRAMES:  # a frame is built as its name, which the functions below take
    register("frame", _frame, FrameConfig)(_frame)


# ---------------------------------------------------------------------- perception models
class Perception:
    """What an agent perceives besides itself (SPEC section 5). Subclasses set which parts
    they use; the :class:`Observer` computes the parts."""

    uses_agents = False  # the K nearest agents (neighbours, neighbour_mask)
    uses_rays = False  # ray features (rays)
    pillars_as_neighbours = False  # pillars are among the K nearest
    rays_hit_agents = False  # rays stop at agents (else only at walls and pillars)
    k_neighbours: int = 0
    sight_radius: float = 0.0
    n_rays: int = 0
    half_angle: float = 0.0
    max_dist: float = 1.0
    stack: int = 1

    @classmethod
    def from_config(cls, cfg) -> Perception:
        p = cls()
        p.cfg = cfg
        for key, value in vars(cfg).items():
            if key != "kind":
                setattr(p, key, value)
        return p


@dataclass
class PerceptionConfig:
    """Base of every perception model's config: only its name (each model adds its fields)."""

    kind: str = param("agents", "the registered perception model")


@dataclass
class AgentsConfig(PerceptionConfig):
    """Agent perception: the K nearest agents and pillars within the sight radius."""

    kind: str = "agents"
    k_neighbours: int = param(10, "K nearest agents/pillars perceived", ge=1, le=1000)
    sight_radius: float = param(10.0, "neighbours farther than this are not perceived [m]",
                                gt=0, le=10_000)  # fmt: skip


@register("perception", "agents", AgentsConfig)
class AgentsPerception(Perception):
    uses_agents = True
    pillars_as_neighbours = True


N_RAYS, STACK = dict(ge=1, le=4096), dict(ge=1, le=64)  # rules shared by rays and hybrid
HALF_ANGLE, MAX_DIST = dict(gt=0, le=180), dict(gt=0, le=10_000)


@dataclass
class RaysConfig(PerceptionConfig):
    """Ray perception: rays hitting walls, pillars and agents, the last decisions stacked."""

    kind: str = "rays"
    n_rays: int = param(21, "rays", **N_RAYS)
    half_angle: float = param(90.0, "rays spread over +- this around the heading [deg]",
                              **HALF_ANGLE)  # fmt: skip
    max_dist: float = param(4.0, "ray length [m]", **MAX_DIST)
    stack: int = param(4, "decisions of rays stacked so that motion can be perceived", **STACK)


@register("perception", "rays", RaysConfig)
class RaysPerception(Perception):
    uses_rays = True
    rays_hit_agents = True


@dataclass
class HybridConfig(AgentsConfig):
    """Hybrid perception: the K nearest agents (pillars only through the rays), plus rays that
    see only walls and pillars."""

    kind: str = "hybrid"
    n_rays: int = param(21, "wall/pillar rays", **N_RAYS)
    half_angle: float = param(80.0, "rays spread over +- this around the heading [deg]",
                              **HALF_ANGLE)  # fmt: skip
    max_dist: float = param(16.0, "ray length [m]", **MAX_DIST)
    stack: int = param(1, "decisions of rays stacked (walls and pillars do not move: one is "
                       "enough)", **STACK)  # fmt: skip


@register("perception", "hybrid", HybridConfig)
class HybridPerception(Perception):
    uses_agents = True
    uses_rays = True


def perception_names() -> list[str]:
    """The registered perception models."""
    return sorted(options("perception"))


def make_perception(perception: str | object | Perception | None = None) -> Perception:
    """A perception model from its name (default parameters), its config, or itself."""
    if perception is None:
        perception = "agents"
    if isinstance(perception, Perception):
        return perception
    if isinstance(perception, str):
        perception = option("perception", perception).default()
    return build("perception", perception)


def _cplx(v: torch.Tensor) -> torch.Tensor:
    """``[..., 2]`` real -> ``[...]`` complex (a view when contiguous)."""
    return torch.view_as_complex(v.contiguous())


def _facing(heading: torch.Tensor) -> torch.Tensor:
    """exp(-i phi) ``[B, N]``: multiplying a world vector (as x + iy) by it applies R_phi."""
    return torch.complex(heading.cos(), -heading.sin())


def proprioception(
    frame: str, pos, heading, vel, goal, world_half: float = ARENA_HALF, facing=None
) -> torch.Tensor:
    """``[B, N, 8]``: position, (cos, sin) heading, goal (absolute) or goal offset, velocity.

    Absolute positions (own, goal) are divided by ``world_half``, offsets by ``POS_SCALE``.
    facing: ``_facing(heading)`` when already at hand (egocentric frame).
    """
    angle = torch.stack([heading.cos(), heading.sin()], -1)
    here = pos / const(world_half, pos)
    if frame == "absolute":
        parts = [here, goal / world_half, angle, vel / VEL_SCALE]
    elif frame == "relative":
        parts = [here, angle, (goal - pos) / POS_SCALE, vel / VEL_SCALE]
    else:  # R_phi (g - p), R_phi v as complex products with exp(-i phi)
        rot = _facing(heading) if facing is None else facing
        offset = (_cplx(goal) - _cplx(pos)) * (rot * const(1 / POS_SCALE, rot))
        v = _cplx(vel) * (rot * const(1 / VEL_SCALE, rot))
        parts = [here, angle, torch.view_as_real(offset), torch.view_as_real(v)]
    return torch.cat(parts, -1)


def nearest_neighbours(
    frame: str, pos, heading, vel, live, pillars, k: int, sight_radius: float,
    world_half: float = ARENA_HALF, facing=None,
) -> tuple[torch.Tensor, torch.Tensor]:  # fmt: skip
    """The K nearest other live agents and pillars within ``sight_radius``, nearest first.

    pos, vel ``[B, N, 2]``, heading ``[B, N]``, live ``[B, N]``, pillars ``[B, P, 2]``.
    Returns features ``[B, N, K, 4]`` (position and velocity in the frame) and mask ``[B, N, K]``.
    Absolute positions are divided by ``world_half``, offsets by ``POS_SCALE``. facing:
    ``_facing(heading)`` when already at hand (egocentric frame).

    Offsets are complex ``[B, N, M]`` (M = N + P); the K nearest come from a top-k of the squared
    distance, with +inf for done agents and for oneself. From ``spatial.KNN_GRID_MIN`` agents on,
    cell lists find the same K nearest without the ``[B, N, M]`` tensor.
    """
    b, n = live.shape
    dt = pos.dtype
    n_pillars = pillars.shape[1]
    me = _cplx(pos)  # [B, N]
    others = torch.cat([me, _cplx(pillars.to(dt))], 1) if n_pillars else me  # [B, M]
    m = others.shape[1]
    kk = min(k, m)
    if n >= spatial.KNN_GRID_MIN:  # cell lists: the same K nearest (see crowdexp.sim.spatial)
        d2k, idx = _grid_nearest(pos, live, pillars.to(dt), kk, sight_radius)
        rel = others.gather(1, idx.view(b, -1)).view(b, n, kk) - me[:, :, None]  # [B, N, kk]
    else:
        offset = others[:, None] - me[:, :, None]  # [B, N, M]
        # 0, or inf for done agents, who are not perceived [B, M]
        if n_pillars:
            hidden = torch.zeros(b, m, dtype=dt, device=pos.device)
            hidden[:, :n].masked_fill_(~live, math.inf)
        else:
            hidden = torch.where(live, const(0.0, pos), const(math.inf, pos))
        d2 = torch.addcmul(hidden[:, None], offset.real, offset.real).addcmul_(
            offset.imag, offset.imag
        )  # [B, N, M]
        d2.diagonal(dim1=1, dim2=2).fill_(math.inf)  # not oneself
        d2k, idx = d2.topk(kk, dim=-1, largest=False, sorted=True)  # [B, N, kk]
        rel = offset.gather(2, idx)  # [B, N, kk]
    mask = d2k <= const(sight_radius**2, d2k)
    # velocities of the K nearest (pillars stand still) [B, N, kk]
    others_vel = (
        torch.cat([_cplx(vel), torch.zeros_like(others[:, n:])], 1) if n_pillars else _cplx(vel)
    )
    v = others_vel[:, None].expand(b, n, m).gather(2, idx)
    pos_scale = world_half if frame == "absolute" else POS_SCALE
    if frame == "absolute":
        rel = rel + me[:, :, None]
    elif frame == "egocentric":
        rot = (_facing(heading) if facing is None else facing)[:, :, None]
        rel, v = rel * rot, v * rot
    # 1 / scale where perceived, else 0
    zero = const(0.0, pos)
    pos_weight = torch.where(mask, const(1 / pos_scale, pos), zero)
    vel_weight = torch.where(mask, const(1 / VEL_SCALE, pos), zero)
    feat = torch.cat([torch.view_as_real(rel * pos_weight), torch.view_as_real(v * vel_weight)], -1)
    if kk < k:  # pad empty slots
        feat = torch.cat([feat, feat.new_zeros(b, n, k - kk, 4)], 2)
        mask = torch.cat([mask, mask.new_zeros(b, n, k - kk)], 2)
    return feat, mask


def _grid_nearest(pos, live, pillars, k: int, sight_radius: float):
    """:func:`crowdexp.sim.spatial.knn` over live agents and pillars: squared distances and
    indices into ``cat([agents, pillars])`` ``[B, N, k]``, as the dense top-k gives them."""
    b, n, _ = pos.shape
    points = torch.cat([pos.masked_fill(~live[..., None], math.nan), pillars], 1)  # [B, M, 2]
    seen = points.reshape(-1, 2)
    seen = seen[seen[:, 0].isfinite()]
    count = max(seen.shape[0], 1)
    if seen.shape[0] > 1:
        span = (seen.amax(0) - seen.amin(0)).clamp_min(1.0).tolist()
        density = count / (b * span[0] * span[1])
    else:
        density = 1e-3
    cell = spatial.knn_cell(k, density, sight_radius)
    own = torch.arange(n, device=pos.device)
    return spatial.knn(points, pos, own, k, sight_radius, cell)


def ray_pairs(
    centres: torch.Tensor, n: int, seen: torch.Tensor, reach: float
) -> tuple[torch.Tensor, torch.Tensor]:
    """(agent, disc) pairs for :func:`crowdexp.sim.rays.cast_rays` from cell lists: every seen
    disc of ``centres [B, M, 2]`` (the ``n`` agents first, then pillars; ``seen [B, M]``) closer
    than ``reach`` to an agent, never the agent itself. Returns flat agent indices ``b * n + i``
    ``[P]`` and flat disc indices ``b * M + j`` ``[P]``."""
    m = centres.shape[1]
    # a little beyond reach, so that rounding never drops a pair the dense mask would keep
    i, j = spatial.close_pairs(centres, reach * (1 + 1e-4))
    origin, disc = torch.cat([i, j]), torch.cat([j, i])  # both directions
    keep = ((origin % m) < n) & seen.reshape(-1).index_select(0, disc)
    origin, disc = origin[keep], disc[keep]
    return origin // m * n + origin % m, disc


class Observer:
    """Builds observations for one :class:`~crowdexp.sim.env.CrowdEnv` in reference frame
    ``frame`` with a :class:`Perception` model; keeps the ray history."""

    def __init__(self, frame: str, perception: Perception, env):
        check_choice("frame", frame, options("frame"))
        self.frame, self.perception, self.env = frame, perception, env
        self.cfg = perception  # its parameters (k_neighbours, sight_radius, n_rays, ...)
        self.uses_agents, self.uses_rays = perception.uses_agents, perception.uses_rays
        p = perception
        self.ray_params = (p.n_rays, p.half_angle, p.max_dist, p.stack)
        self.shapes: dict[str, tuple[int, ...]] = {"self": (8,)}
        if self.uses_agents:
            self.shapes["neighbours"] = (p.k_neighbours, 4)
            self.shapes["neighbour_mask"] = (p.k_neighbours,)
        if self.uses_rays:
            self.shapes["rays"] = (p.stack * p.n_rays * 2,)
        self.history: torch.Tensor | None = None  # [B, N, stack, R * 2]

    def _rays(self, s) -> torch.Tensor:
        """Ray features of this decision ``[B, N, R * 2]``."""
        n_rays, half_angle, max_dist, _ = self.ray_params
        live = ~s.done
        pairs = None
        if self.perception.rays_hit_agents:  # agents and pillars, never oneself or done agents
            centres = torch.cat([s.pos, s.pillars], 1)
            n = live.shape[1]
            seen = torch.cat([live, torch.ones_like(s.pillars[..., 0], dtype=torch.bool)], 1)
            if n >= spatial.PAIRS_GRID_MIN:  # cell lists: the discs in reach, not [B, N, M]
                valid, pairs = None, ray_pairs(centres, n, seen, max_dist + RADIUS)
            else:
                valid = seen[:, None].expand(-1, n, -1).clone()
                valid[:, torch.arange(n), torch.arange(n)] = False
        else:  # walls and pillars only
            centres = s.pillars
            valid = torch.ones(
                *live.shape, s.pillars.shape[1], dtype=torch.bool, device=live.device
            )
        dist = cast_rays(
            s.pos, s.heading, n_rays, math.radians(half_angle), max_dist,
            self.env.segments, centres, RADIUS, valid, pairs,
        )  # fmt: skip
        return ray_features(dist, max_dist).flatten(-2)

    def reset(self, s) -> None:
        self.history = None

    def observe(self, s) -> dict[str, torch.Tensor]:
        p, frame, world_half = self.perception, self.frame, self.env.world_half
        facing = _facing(s.heading) if frame == "egocentric" else None  # shared by both parts
        obs = {"self": proprioception(frame, s.pos, s.heading, s.vel, s.goal, world_half, facing)}
        if self.uses_agents:
            pillars = s.pillars if p.pillars_as_neighbours else s.pillars[:, :0]
            obs["neighbours"], obs["neighbour_mask"] = nearest_neighbours(
                frame, s.pos, s.heading, s.vel, ~s.done, pillars,
                p.k_neighbours, p.sight_radius, world_half, facing,
            )  # fmt: skip
        if self.uses_rays:
            now = self._rays(s)
            stack = self.ray_params[3]
            if self.history is None:  # first decision: repeat the current rays
                self.history = now[:, :, None].expand(-1, -1, stack, -1).clone()
            else:
                self.history = torch.cat([now[:, :, None], self.history[:, :, :-1]], 2)
            obs["rays"] = self.history.flatten(-2)
        return obs
