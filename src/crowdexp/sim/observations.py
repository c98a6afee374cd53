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

from crowdexp.errors import ConfigError, check_choice
from crowdexp.sim import spatial
from crowdexp.sim.rays import cast_rays, ray_features
from crowdexp.sim.world import ARENA_HALF, RADIUS, V_MAX

FRAMES = ("absolute", "relative", "egocentric")
PERCEPTIONS = ("agents", "rays", "hybrid")
POS_SCALE = ARENA_HALF  # offsets (goal, neighbours) are divided by this, in every world
VEL_SCALE = V_MAX  # velocities are divided by this


@dataclass
class ObservationConfig:
    """Frame and perception model; the ray and neighbour settings of each model."""

    frame: str = "egocentric"  # absolute | relative | egocentric
    perception: str = "agents"  # agents | rays | hybrid
    k_neighbours: int = 10  # K nearest agents/pillars perceived (agents, hybrid)
    sight_radius: float = 10.0  # neighbours farther than this are not perceived [m]
    n_rays: int = 21  # rays of the `rays` model
    ray_half_angle: float = 90.0  # rays spread over +- this around the heading [deg]
    ray_max_dist: float = 4.0  # ray length [m]
    ray_stack: int = 4  # decisions of rays stacked so that motion can be perceived
    hybrid_n_rays: int = 21  # wall/pillar rays of the `hybrid` model
    hybrid_half_angle: float = 80.0  # [deg]
    hybrid_max_dist: float = 16.0  # [m]
    hybrid_stack: int = 1  # walls and pillars do not move: one decision is enough

    def __post_init__(self):
        check_choice("frame", self.frame, FRAMES)
        check_choice("perception", self.perception, PERCEPTIONS)
        for key in ("k_neighbours", "n_rays", "ray_stack", "hybrid_n_rays", "hybrid_stack"):
            if getattr(self, key) < 1:
                raise ConfigError(f"perception.{key}={getattr(self, key)} must be >= 1")
        for key in ("sight_radius", "ray_max_dist", "hybrid_max_dist"):
            if getattr(self, key) <= 0:
                raise ConfigError(f"perception.{key}={getattr(self, key)} must be > 0")


def _cplx(v: torch.Tensor) -> torch.Tensor:
    """``[..., 2]`` real -> ``[...]`` complex (a view when contiguous)."""
    return torch.view_as_complex(v.contiguous())


def _facing(heading: torch.Tensor) -> torch.Tensor:
    """exp(-i phi) ``[B, N]``: multiplying a world vector (as x + iy) by it applies R_phi."""
    return torch.complex(heading.cos(), -heading.sin())


def proprioception(
    frame: str, pos, heading, vel, goal, world_half: float = ARENA_HALF
) -> torch.Tensor:
    """``[B, N, 8]``: position, (cos, sin) heading, goal (absolute) or goal offset, velocity.

    Absolute positions (own, goal) are divided by ``world_half``, offsets by ``POS_SCALE``.
    """
    angle = torch.stack([heading.cos(), heading.sin()], -1)
    here = pos / world_half
    if frame == "absolute":
        parts = [here, goal / world_half, angle, vel / VEL_SCALE]
    elif frame == "relative":
        parts = [here, angle, (goal - pos) / POS_SCALE, vel / VEL_SCALE]
    else:  # R_phi (g - p), R_phi v as complex products with exp(-i phi)
        rot = torch.complex(angle[..., 0], -angle[..., 1])
        offset = (_cplx(goal) - _cplx(pos)) * (rot * (1 / POS_SCALE))
        v = _cplx(vel) * (rot * (1 / VEL_SCALE))
        parts = [here, angle, torch.view_as_real(offset), torch.view_as_real(v)]
    return torch.cat(parts, -1)


def nearest_neighbours(
    frame: str, pos, heading, vel, live, pillars, k: int, sight_radius: float,
    world_half: float = ARENA_HALF,
) -> tuple[torch.Tensor, torch.Tensor]:  # fmt: skip
    """The K nearest other live agents and pillars within ``sight_radius``, nearest first.

    pos, vel ``[B, N, 2]``, heading ``[B, N]``, live ``[B, N]``, pillars ``[B, P, 2]``.
    Returns features ``[B, N, K, 4]`` (position and velocity in the frame) and mask ``[B, N, K]``.
    Absolute positions are divided by ``world_half``, offsets by ``POS_SCALE``.

    Offsets are complex ``[B, N, M]`` (M = N + P); the K nearest come from a top-k of the squared
    distance, with +inf for done agents and for oneself. From ``spatial.KNN_GRID_MIN`` agents on,
    cell lists find the same K nearest without the ``[B, N, M]`` tensor.
    """
    b, n = live.shape
    dt = pos.dtype
    me = _cplx(pos)  # [B, N]
    others = torch.cat([me, _cplx(pillars.to(dt))], 1)  # [B, M]
    m = others.shape[1]
    kk = min(k, m)
    if n >= spatial.KNN_GRID_MIN:  # cell lists: the same K nearest (see crowdexp.sim.spatial)
        d2k, idx = _grid_nearest(pos, live, pillars.to(dt), kk, sight_radius)
    else:
        offset = others[:, None] - me[:, :, None]  # [B, N, M]
        hidden = torch.zeros(b, m, dtype=dt, device=pos.device)
        hidden[:, :n].masked_fill_(~live, math.inf)  # done agents are not perceived
        d2 = torch.addcmul(hidden[:, None], offset.real, offset.real).addcmul_(
            offset.imag, offset.imag
        )  # [B, N, M]
        d2.diagonal(dim1=1, dim2=2).fill_(math.inf)  # not oneself
        d2k, idx = d2.topk(kk, dim=-1, largest=False, sorted=True)  # [B, N, kk]
    mask = d2k <= sight_radius**2
    rel = others.gather(1, idx.view(b, -1)).view(b, n, kk) - me[:, :, None]  # [B, N, kk]
    flat = (idx + torch.arange(b, device=pos.device)[:, None, None] * m).view(-1)
    others_vel = torch.cat([_cplx(vel), torch.zeros_like(others[:, n:])], 1)  # [B, M]
    v = others_vel.view(-1).index_select(0, flat).view(b, n, kk)
    scale = mask.to(dt)
    pos_scale = world_half if frame == "absolute" else POS_SCALE
    if frame == "absolute":
        rel = rel + me[:, :, None]
    elif frame == "egocentric":
        rot = _facing(heading)[:, :, None]
        rel, v = rel * rot, v * rot
    feat = torch.cat(
        [
            torch.view_as_real(rel * (scale * (1 / pos_scale))),
            torch.view_as_real(v * (scale * (1 / VEL_SCALE))),
        ],
        -1,
    )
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


class Observer:
    """Builds observations for one :class:`~crowdexp.sim.env.CrowdEnv`; keeps the ray history."""

    def __init__(self, cfg: ObservationConfig, env):
        self.cfg, self.env = cfg, env
        self.uses_agents = cfg.perception in ("agents", "hybrid")
        self.uses_rays = cfg.perception in ("rays", "hybrid")
        if cfg.perception == "rays":
            self.ray_params = (cfg.n_rays, cfg.ray_half_angle, cfg.ray_max_dist, cfg.ray_stack)
        else:
            self.ray_params = (
                cfg.hybrid_n_rays, cfg.hybrid_half_angle, cfg.hybrid_max_dist, cfg.hybrid_stack
            )  # fmt: skip
        self.shapes: dict[str, tuple[int, ...]] = {"self": (8,)}
        if self.uses_agents:
            self.shapes["neighbours"] = (cfg.k_neighbours, 4)
            self.shapes["neighbour_mask"] = (cfg.k_neighbours,)
        if self.uses_rays:
            n_rays, _, _, stack = self.ray_params
            self.shapes["rays"] = (stack * n_rays * 2,)
        self.history: torch.Tensor | None = None  # [B, N, stack, R * 2]

    def _rays(self, s) -> torch.Tensor:
        """Ray features of this decision ``[B, N, R * 2]``."""
        n_rays, half_angle, max_dist, _ = self.ray_params
        live = ~s.done
        if self.cfg.perception == "rays":  # agents and pillars, never oneself or done agents
            centres = torch.cat([s.pos, s.pillars], 1)
            n = live.shape[1]
            seen = torch.cat([live, torch.ones_like(s.pillars[..., 0], dtype=torch.bool)], 1)
            valid = seen[:, None].expand(-1, n, -1).clone()
            valid[:, torch.arange(n), torch.arange(n)] = False
        else:  # hybrid: walls and pillars only
            centres = s.pillars
            valid = torch.ones(
                *live.shape, s.pillars.shape[1], dtype=torch.bool, device=live.device
            )
        dist = cast_rays(
            s.pos, s.heading, n_rays, math.radians(half_angle), max_dist,
            self.env.segments, centres, RADIUS, valid,
        )  # fmt: skip
        return ray_features(dist, max_dist).flatten(-2)

    def reset(self, s) -> None:
        self.history = None

    def observe(self, s) -> dict[str, torch.Tensor]:
        cfg = self.cfg
        obs = {
            "self": proprioception(cfg.frame, s.pos, s.heading, s.vel, s.goal, self.env.world_half)
        }
        if self.uses_agents:
            pillars = s.pillars if cfg.perception == "agents" else s.pillars[:, :0]
            obs["neighbours"], obs["neighbour_mask"] = nearest_neighbours(
                cfg.frame, s.pos, s.heading, s.vel, ~s.done, pillars,
                cfg.k_neighbours, cfg.sight_radius, self.env.world_half,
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
