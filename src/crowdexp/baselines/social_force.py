"""Social force model (Helbing & Molnar 1995), batched over environments and agents.

Each agent i feels, as an acceleration [m/s^2]:

- goal attraction ``(v0 e_i - v_i) / tau``: relax towards the preferred velocity (desired speed
  ``v0`` towards the goal, slowed down within ``slow_radius`` of it, see
  :func:`crowdexp.baselines.orca.preferred_velocity`) within the relaxation time ``tau``;
- agent repulsion ``A exp((2 r - d_ij) / B) n_ij`` from every other live agent j, ``d_ij`` the
  centre distance, ``n_ij`` the unit vector from j to i: ``A`` is the strength at contact, ``B``
  the range over which it decays by a factor e;
- obstacle repulsion ``A_wall exp((r - d_iw) / B_wall) n_iw`` from the nearest point of every wall
  segment and of every pillar's surface (``d_iw`` the distance from the centre to that point,
  ``n_iw`` the unit vector from it to the agent): ``A_wall`` is the strength at contact,
  ``B_wall`` the decay range.

The velocity is integrated explicitly over one decision, ``v <- v + f dt``, and clipped to
``max_speed``. From ``spatial.PAIRS_GRID_MIN`` agents on, the agent pairs come from cell lists
(within ``GRID_CUTOFF``) instead of all pairs. There are no contact (body/friction) forces;
``anisotropy`` (Helbing's lambda, 1 = isotropic, the default) weights agent repulsion by
``lambda + (1 - lambda) (1 + cos phi) / 2``, phi the angle between the goal direction and the
direction to the other agent.

Defaults, chosen on the circle swap (12 agents, radius 4 m and 6 m, +-0.5 m noise, 16
environments each, with a disc-projection integrator): ``A=10, B=0.2, tau=0.3`` reach every goal
(mean 106 / 142 decisions, worst 139 / 182) with about one contact per agent per episode (contacts
counted per substep); the textbook-like ``A=2, B=0.3, tau=0.5`` also arrive but with ~120 contacts
per agent.
``A_wall=10, B_wall=0.15`` stop an agent pushing straight at a wall about 3.5 cm short of it
(``B_wall=0.1`` lets it touch). Like every social force model it can jam: symmetric head-on
counterflow in a narrow corridor, or a pillar pocket, may hold agents until the time limit.
"""

from __future__ import annotations

import torch

from crowdexp.baselines.orca import SLOW_RADIUS, preferred_velocity
from crowdexp.sim import spatial
from crowdexp.sim.world import COMFORT_SPEED

RELAXATION_TIME = 0.3  # tau [s]
AGENT_STRENGTH, AGENT_RANGE = 10.0, 0.2  # A [m/s^2], B [m]
WALL_STRENGTH, WALL_RANGE = 10.0, 0.15  # A_wall [m/s^2], B_wall [m] (walls and pillars)

# Large crowds (from spatial.PAIRS_GRID_MIN agents on) find the agent pairs with the simulator's
# cell lists, within this distance [m]: the repulsion there is A exp((2 r - 3) / B) = 2e-5 m/s^2
# at the defaults (A = 10, B = 0.2), below float32's resolution of the goal term.
GRID_CUTOFF = 3.0


def _exp_repulsion(
    away: torch.Tensor, gap: torch.Tensor, weight: torch.Tensor | None, strength: float, rng: float
) -> torch.Tensor:
    """Sum over the third axis of ``strength * exp(gap / rng)`` along the unit vector ``away``.

    Args:
        away: ``[B, N, K, 2]`` vectors pointing from the source to the agent.
        gap: ``[B, N, K]`` ``contact distance - distance`` (positive when overlapping).
        weight: ``[B, N, K]`` weight of each source (0 for sources that do not count), or None.
    Returns:
        ``[B, N, 2]``.
    """
    unit = away / away.norm(dim=-1, keepdim=True).clamp_min(1e-9)
    mag = strength * torch.exp((gap / rng).clamp_min(-80.0))  # no float32 denormals far away
    if weight is not None:
        mag = mag * weight
    return (mag[..., None] * unit).sum(2)


def social_force_velocity(
    pos: torch.Tensor,
    vel: torch.Tensor,
    goal: torch.Tensor,
    live: torch.Tensor,
    segments: torch.Tensor | None,
    pillars: torch.Tensor | None,
    radius: float,
    desired_speed: float | torch.Tensor = COMFORT_SPEED,
    relaxation_time: float = RELAXATION_TIME,
    A: float = AGENT_STRENGTH,
    B: float = AGENT_RANGE,
    A_wall: float = WALL_STRENGTH,
    B_wall: float = WALL_RANGE,
    dt: float = 1.0 / 12.0,
    max_speed: float = 2.0,
    *,
    anisotropy: float = 1.0,
    slow_radius: float = SLOW_RADIUS,
    pillar_radius: float | None = None,
) -> torch.Tensor:
    """Social-force velocities of every agent of a batch of environments.

    Args:
        pos: ``[B, N, 2]`` positions [m].
        vel: ``[B, N, 2]`` current velocities [m/s].
        goal: ``[B, N, 2]`` goal points [m].
        live: ``[B, N]`` bool; agents that are not live get velocity 0 and repel nobody.
        segments: ``[S, 4]`` wall segments (x1, y1, x2, y2) shared by all environments, or None.
        pillars: ``[B, P, 2]`` pillar centres per environment, or None.
        radius: agent radius [m].
        desired_speed: v0, cruising speed towards the goal [m/s], a number or per agent
            ``[B, N, 1]``.
        relaxation_time: tau, time to relax to the preferred velocity [s].
        A: agent-agent repulsion at contact [m/s^2].
        B: agent-agent repulsion range [m].
        A_wall: wall and pillar repulsion at contact [m/s^2].
        B_wall: wall and pillar repulsion range [m].
        dt: integration step, one decision [s].
        max_speed: speed limit [m/s].
        anisotropy: Helbing's lambda in [0, 1], weight of agents behind (1: isotropic).
        slow_radius: distance to the goal [m] within which the desired speed decreases linearly.
        pillar_radius: pillar radius [m]; defaults to ``radius``.
    Returns:
        ``[B, N, 2]`` new velocities, ``|v| <= max_speed``.
    """
    n = pos.shape[1]
    pillar_radius = radius if pillar_radius is None else pillar_radius
    force = (preferred_velocity(pos, goal, desired_speed, slow_radius) - vel) / relaxation_time

    # agents: every pair [B, N(i), N(j)], or the cell lists' candidates [B, N(i), L]
    if n >= spatial.PAIRS_GRID_MIN:
        others, mask = _grid_candidates(pos, live, GRID_CUTOFF)
        away = pos[:, :, None, :] - others
        mask = mask & live[:, :, None]
    else:
        away = pos[:, :, None, :] - pos[:, None, :, :]  # [B, N(i), N(j), 2] p_i - p_j
        eye = torch.eye(n, dtype=torch.bool, device=pos.device)
        mask = live[:, :, None] & live[:, None, :] & ~eye
    dist = away.norm(dim=-1)
    weight = mask.to(pos.dtype)
    if anisotropy < 1.0:  # w = lambda + (1 - lambda) (1 + cos phi) / 2, phi: e_i vs direction to j
        e = goal - pos
        e = e / e.norm(dim=-1, keepdim=True).clamp_min(1e-9)
        cos_phi = -(e[:, :, None, :] * away).sum(-1) / dist.clamp_min(1e-9)
        weight = weight * (anisotropy + (1 - anisotropy) * 0.5 * (1 + cos_phi))
    force = force + _exp_repulsion(away, 2 * radius - dist, weight, A, B)

    # walls: nearest point of each segment
    if segments is not None and segments.shape[0] > 0:
        seg = segments.to(pos)
        a, ab = seg[:, :2], seg[:, 2:] - seg[:, :2]  # [S, 2]
        t = ((pos[:, :, None, :] - a) * ab).sum(-1) / (ab * ab).sum(-1).clamp_min(1e-12)
        away = pos[:, :, None, :] - (a + t.clamp(0, 1)[..., None] * ab)  # [B, N, S, 2]
        force = force + _exp_repulsion(away, radius - away.norm(dim=-1), None, A_wall, B_wall)

    # pillars: nearest point of each pillar's surface
    if pillars is not None and pillars.shape[1] > 0:
        away = pos[:, :, None, :] - pillars.to(pos)[:, None, :, :]  # [B, N, P, 2]
        gap = radius + pillar_radius - away.norm(dim=-1)
        force = force + _exp_repulsion(away, gap, None, A_wall, B_wall)

    new_vel = vel + force * dt
    speed = new_vel.norm(dim=-1, keepdim=True)
    new_vel = new_vel * (max_speed / speed.clamp_min(1e-12)).clamp(max=1.0)
    return torch.where(live[..., None], new_vel, 0.0)


def _grid_candidates(pos: torch.Tensor, live: torch.Tensor, cutoff: float):
    """Other live agents within ``cutoff`` from the cell lists: positions ``[B, N, L, 2]`` and
    validity ``[B, N, L]``."""
    b, n, _ = pos.shape
    cells = spatial.build_grid(torch.where(live[..., None], pos, torch.nan), cutoff, pos)
    idx, ok = spatial.near_points(cells, pos, 1)  # [B * N, L] flat indices b * N + j
    others = pos.reshape(-1, 2)[idx].view(b, n, -1, 2)
    own = torch.arange(b * n, device=pos.device)[:, None]
    near = (others - pos[:, :, None, :]).norm(dim=-1) <= cutoff
    return others, ok.view(b, n, -1) & (idx != own).view(b, n, -1) & near
