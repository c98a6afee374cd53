"""World constants and static geometry (SPEC section 1).

Static obstacles are line segments ``[S, 4]`` as ``(x1, y1, x2, y2)``, shared by every
environment of a batch; solid blocks are axis-aligned boxes ``(xmin, ymin, xmax, ymax)``
whose four edges become segments. Pillars are immovable discs of agent size, one set per
environment ``[B, P, 2]``.
"""

from __future__ import annotations

import math

import torch

DT = 1.0 / 12.0  # seconds per decision
SUBSTEPS = 10  # physics substeps per decision
H = DT / SUBSTEPS  # seconds per substep
RADIUS = 0.2  # agent (and pillar) radius [m]
ARENA_HALF = 10.0  # default world: inner faces of the arena walls at x, y = +-10 [m]
T_MAX = 200  # decisions per episode
V_MAX = 2.0  # maximum speed of every dynamics model [m/s]
# comfort walking speed [m/s]: the default of the reward's v_0 and of the baselines' desired
# speed (about the energy-optimal speed sqrt(e_s / e_w) = 1.3304 m/s of the Whittle energy)
COMFORT_SPEED = 1.33
A_MAX = 5.0  # maximum acceleration of the acceleration models [m/s^2]
DAMPING = A_MAX / V_MAX  # linear damping lambda [1/s], so terminal speed == V_MAX
TURN_PER_SUBSTEP = math.radians(1.0)  # polar models turn at most 1 degree per substep
POINT_GOAL_HALF = 0.375  # a point goal is a 0.75 m x 0.75 m square


def box_segments(boxes: torch.Tensor) -> torch.Tensor:
    """Edges of axis-aligned boxes.

    Args:
        boxes: ``[M, 4]`` as (xmin, ymin, xmax, ymax).
    Returns:
        ``[4 M, 4]`` segments (x1, y1, x2, y2).
    """
    x0, y0, x1, y1 = boxes.unbind(-1)
    edges = [
        torch.stack([x0, y0, x1, y0], -1),
        torch.stack([x1, y0, x1, y1], -1),
        torch.stack([x1, y1, x0, y1], -1),
        torch.stack([x0, y1, x0, y0], -1),
    ]
    return torch.cat(edges, 0)


def arena_segments(half: float = ARENA_HALF) -> torch.Tensor:
    """The four arena walls as ``[4, 4]`` segments."""
    return box_segments(torch.tensor([[-half, -half, half, half]]))


def world_segments(
    boxes: torch.Tensor, half: float = ARENA_HALF, walls: torch.Tensor | None = None
) -> torch.Tensor:
    """Arena walls (inner faces at x, y = +-half) plus the edges of solid blocks that do not lie
    on an arena wall, plus free wall segments (``walls [W, 4]``, e.g. a rotated corridor).

    Keeps the outlines closed where they matter (consecutive edges share a vertex) and never
    stacks two collinear walls, so a contact pushes once. boxes ``[M, 4]`` -> ``[S, 4]``.
    """
    edges = box_segments(boxes)
    x1, y1, x2, y2 = edges.unbind(-1)
    on_wall = ((x1 == x2) & (x1.abs() >= half)) | ((y1 == y2) & (y1.abs() >= half))
    parts = [arena_segments(half), edges[~on_wall]]
    if walls is not None and walls.shape[0]:
        parts.append(walls.to(edges.dtype).reshape(-1, 4))
    return torch.cat(parts, 0)
