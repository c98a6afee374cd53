"""Pictures of the crowd world: scenes, one agent's perception, trajectories and animations.

Figures are built with :class:`matplotlib.figure.Figure` on an Agg canvas (no pyplot, no GUI,
no global backend switch). Inputs are numpy arrays or tensors of one environment: boxes
``[M, 4]``, pillars ``[P, 2]``, pos and goal ``[N, 2]``, heading and done ``[N]``. Every
``goal_half`` is the env's (``env.state.goal_half``, which includes the agent radius); the drawn
goal region is ``goal_half - RADIUS``, the region of SPEC section 2.
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import torch
from matplotlib import colormaps
from matplotlib.animation import PillowWriter
from matplotlib.axes import Axes
from matplotlib.collections import LineCollection, PatchCollection
from matplotlib.colors import to_rgba
from matplotlib.figure import Figure
from matplotlib.patches import Circle, Rectangle

from crowdexp.fileio import atomic_path
from crowdexp.sim.rays import ray_directions
from crowdexp.sim.record import record_episode  # noqa: F401  (re-exported)
from crowdexp.sim.world import ARENA_HALF, RADIUS
from crowdexp.viz import plot

WALL, BLOCK, PILLAR = "0.15", "0.62", "0.3"  # greys
HIT, SEEN = "tab:red", "darkorange"
PRESET_OVERVIEW = ("circle12", "crossway50", "corridor50", "random20")


def _np(x) -> np.ndarray:
    if isinstance(x, torch.Tensor):
        x = x.detach().cpu()
    return np.asarray(x, dtype=np.float64)


def agent_colours(n: int) -> np.ndarray:
    """``[N, 4]`` RGBA, one hue per agent around the colour wheel."""
    return colormaps["hsv"](np.arange(n) / max(n, 1) * 0.9)


def _new_figure(size=(6.0, 6.0)) -> Figure:
    return plot.figure(size)


# ------------------------------------------------------------------------ scene parts
def draw_static(ax: Axes, boxes, pillars, arena_half: float = ARENA_HALF, walls=None) -> None:
    """Arena walls, solid blocks (filled grey), free wall segments ``[W, 4]`` and pillars; sets
    limits, aspect and labels."""
    boxes, pillars = _np(boxes).reshape(-1, 4), _np(pillars).reshape(-1, 2)
    blocks = [Rectangle((x0, y0), x1 - x0, y1 - y0) for x0, y0, x1, y1 in boxes]
    ax.add_collection(PatchCollection(blocks, facecolor=BLOCK, edgecolor="0.45", lw=0.8))
    h = float(arena_half)
    ax.add_patch(Rectangle((-h, -h), 2 * h, 2 * h, fill=False, edgecolor=WALL, lw=2.5))
    if walls is not None and len(walls):
        segs = _np(walls).reshape(-1, 2, 2)
        ax.add_collection(LineCollection(segs, colors=WALL, lw=2.0))
    discs = [Circle(p, RADIUS) for p in pillars]
    ax.add_collection(PatchCollection(discs, facecolor=PILLAR, edgecolor="black", lw=0.5))
    m = h + 0.6
    ax.set_xlim(-m, m)
    ax.set_ylim(-m, m)
    ax.set_aspect("equal")
    ax.set_xlabel("x [m]")
    ax.set_ylabel("y [m]")


def _goal_regions(goal, goal_half):
    """Distinct goal regions: centres ``[G, 2]``, drawn half extents ``[G, 2]``, the first agent
    of each ``[G]`` and how many agents share it ``[G]``."""
    goal, half = _np(goal).reshape(-1, 2), _np(goal_half).reshape(-1, 2) - RADIUS
    regions = np.round(np.concatenate([goal, half], 1), 4)
    _, first, count = np.unique(regions, axis=0, return_index=True, return_counts=True)
    return goal[first], half[first], first, count


def draw_goals(
    ax: Axes, goal, goal_half, colours: np.ndarray | None = None, arena_half: float = ARENA_HALF
) -> None:
    """Goal regions as squares (clipped to the arena); a region shared by several agents is
    drawn once, in green; an agent's own region takes the agent's colour."""
    n = len(_np(goal).reshape(-1, 2))
    colours = agent_colours(n) if colours is None else colours
    centre, half, first, count = _goal_regions(goal, goal_half)
    lo = np.maximum(centre - half, -arena_half)
    hi = np.minimum(centre + half, arena_half)
    shared = to_rgba("tab:green")
    face = [shared if c > 1 else colours[i] for i, c in zip(first, count, strict=True)]
    squares = [Rectangle(a, *(b - a)) for a, b in zip(lo, hi, strict=True)]
    # one collection, not one patch per region: 10,000 patches take a minute to draw
    ax.add_collection(
        PatchCollection(squares, facecolor=face, edgecolor=face, alpha=0.35, lw=1.0, zorder=1)
    )


def draw_agents(ax: Axes, pos, heading, done=None, colours: np.ndarray | None = None) -> list:
    """Agents as discs with a heading tick; done agents faded. Returns the artists made."""
    pos, heading = _np(pos).reshape(-1, 2), _np(heading).reshape(-1)
    n = len(pos)
    done = np.zeros(n, bool) if done is None else _np(done).reshape(-1).astype(bool)
    colours = agent_colours(n).copy() if colours is None else np.array(colours, copy=True)
    colours[done, 3] = 0.25
    discs = PatchCollection(
        [Circle(p, RADIUS) for p in pos], facecolor=colours, edgecolor="black", lw=0.5, zorder=3
    )
    tip = pos + (RADIUS + 0.15) * np.stack([np.cos(heading), np.sin(heading)], -1)
    ticks = LineCollection(np.stack([pos, tip], 1)[~done], colors="black", lw=1.0, zorder=4)
    ax.add_collection(discs)
    ax.add_collection(ticks)
    return [discs, ticks]


def _scene_of(ax: Axes, env, env_index: int = 0) -> None:
    s, b = env.state, env_index
    draw_static(ax, env.boxes, s.pillars[b], env.world_half, env.walls)
    draw_goals(ax, s.goal[b], s.goal_half[b], arena_half=env.world_half)
    draw_agents(ax, s.pos[b], s.heading[b], s.done[b])


# ------------------------------------------------------------------------- perception
def perceived_rays(env, agent: int, env_index: int = 0):
    """The rays one agent perceived at the last observation (newest entry of the stack).

    Returns origin ``[2]``, unit directions ``[R, 2]``, hit distance ``[R]`` [m] and hit flags
    ``[R]`` (numpy), recovered from the observer's ray features (1 - d / max_dist).
    """
    obs = env.observer
    if not obs.uses_rays:
        raise ValueError(f"perception {perception_name(env)!r} casts no rays")
    if obs.history is None:
        raise RuntimeError("call env.reset() first")
    n_rays, half_angle, max_dist, _ = obs.ray_params
    s, b = env.state, env_index
    feat = obs.history[b, agent, 0].reshape(n_rays, 2)  # newest decision first
    dist = (1 - feat[:, 1]) * max_dist
    dirs = ray_directions(s.heading[b, agent][None, None], n_rays, math.radians(half_angle))
    return _np(s.pos[b, agent]), _np(dirs[0, 0]), _np(dist), _np(feat[:, 0]) > 0.5


def perceived_neighbours(env, agent: int, env_index: int = 0) -> np.ndarray:
    """Which bodies one agent perceives (perception ``agents``/``hybrid``), nearest first.

    The rule of :func:`crowdexp.sim.observations.nearest_neighbours`: the K nearest other live
    agents (and pillars, in ``agents`` mode) within the sight radius. Returns indices into
    ``cat([pos, pillars])`` of that environment: ``< N`` an agent, ``>= N`` a pillar.
    """
    p, s, b = env.observer.perception, env.state, env_index
    if not env.observer.uses_agents:
        raise ValueError(f"perception {perception_name(env)!r} perceives no agents")
    pillars = s.pillars[b] if p.pillars_as_neighbours else s.pillars[b, :0]
    bodies = torch.cat([s.pos[b], pillars], 0)  # [M, 2]
    live = torch.cat([~s.done[b], torch.ones(len(pillars), dtype=torch.bool)], 0)
    dist = (bodies - s.pos[b, agent]).norm(dim=-1)
    ok = live & (dist <= p.sight_radius)
    ok[agent] = False
    order = torch.argsort(torch.where(ok, dist, math.inf), stable=True)
    return order[: min(p.k_neighbours, int(ok.sum()))].numpy()


def draw_perception(ax: Axes, env, agent: int, env_index: int = 0) -> None:
    """Overlay what one agent perceives: its rays (hits red, misses blue, drawn to the hit
    distance) and orange rings around its perceived neighbours and pillars."""
    s, b = env.state, env_index
    me, goal = _np(s.pos[b, agent]), _np(s.goal[b, agent])
    ax.add_patch(Circle(me, RADIUS + 0.12, fill=False, edgecolor="black", lw=2.0, zorder=5))
    ax.plot(*np.stack([me, goal], 1), color="black", lw=0.8, ls=":", zorder=2)
    if env.observer.uses_rays:
        origin, dirs, dist, hit = perceived_rays(env, agent, env_index)
        ends = origin + dirs * dist[:, None]
        segs = np.stack([np.broadcast_to(origin, ends.shape), ends], 1)
        colours = np.where(hit[:, None], [[0.84, 0.15, 0.16]], [[0.12, 0.47, 0.71]])
        ax.add_collection(LineCollection(segs, colors=colours, lw=0.9, alpha=0.8, zorder=2))
        ax.scatter(*ends[hit].T, s=8, color=HIT, zorder=6)
    if env.observer.uses_agents:
        bodies = torch.cat([s.pos[b], s.pillars[b]], 0)
        seen = _np(bodies[torch.as_tensor(perceived_neighbours(env, agent, env_index))])
        for p in seen.reshape(-1, 2):
            ax.add_patch(Circle(p, RADIUS + 0.15, fill=False, edgecolor=SEEN, lw=1.6, zorder=5))
        sight = env.observer.perception.sight_radius
        ax.add_patch(
            Circle(me, sight, fill=False, edgecolor=SEEN, lw=0.8, ls="--", alpha=0.6, zorder=2)
        )


def perception_name(env) -> str:
    """The registered name of an env's perception model (its config's ``kind``)."""
    p = env.observer.perception
    return getattr(getattr(p, "cfg", None), "kind", None) or type(p).__name__


def _title(env, agent: int | None) -> str:
    title = f"{env.scenario.name}, N={env.num_agents}, {env.dynamics.name}, t={env.state.t}"
    if agent is not None:
        frame = env.observer.frame
        title += f"\nagent {agent}: {perception_name(env)} perception, {frame} frame"
    return title


def show_state(env, path, env_index: int = 0, agent: int | None = None) -> Path:
    """Write a PNG of the current state of one environment; with ``agent``, overlay what that
    agent perceives. Returns the path."""
    if env.state is None:
        raise RuntimeError("call env.reset() first")
    if agent is None:
        fig = _new_figure()
        ax = fig.add_subplot()
        _scene_of(ax, env, env_index)
        ax.set_title(_title(env, None), fontsize=10)
        return _save(fig, path, dpi=100)
    fig = _new_figure((11.0, 6.0))
    full, zoom = fig.subplots(1, 2)
    for ax in (full, zoom):
        _scene_of(ax, env, env_index)
        draw_perception(ax, env, agent, env_index)
    r = _zoom_radius(env)
    edge = env.world_half + 0.6  # keep the window inside the drawn arena
    x, y = (min(max(c, r - edge), edge - r) for c in _np(env.state.pos[env_index, agent]))
    zoom.set_xlim(x - r, x + r)
    zoom.set_ylim(y - r, y + r)
    zoom.set_title(f"around agent {agent} ({2 * r:.0f} m x {2 * r:.0f} m)", fontsize=10)
    fig.suptitle(_title(env, agent).replace("\n", "; "), fontsize=11)
    return _save(fig, path, dpi=90)


def _zoom_radius(env) -> float:
    """Half width of the zoom window: the ray range (rays only) or 5 m, plus a margin."""
    obs = env.observer
    reach = obs.ray_params[2] if obs.uses_rays and not obs.uses_agents else 5.0
    return min(reach, env.world_half) + 0.8


def render_rgb(env, env_index: int = 0) -> np.ndarray:
    """The current scene as an ``[H, W, 3]`` uint8 image (for ``render_mode="rgb_array"``)."""
    fig = _new_figure((5.0, 5.0))
    ax = fig.add_subplot()
    _scene_of(ax, env, env_index)
    ax.set_title(_title(env, None), fontsize=9)
    fig.set_dpi(80)
    fig.canvas.draw()
    return np.asarray(fig.canvas.buffer_rgba())[..., :3].copy()


def _save(fig: Figure, path, dpi: int) -> Path:
    return plot.save_file(fig, path, dpi=dpi)


# ----------------------------------------------------------------------- trajectories
def draw_trajectories(
    ax: Axes, positions, done, boxes, pillars, goal, goal_half,
    arena_half: float = ARENA_HALF, walls=None,
) -> None:  # fmt: skip
    """Paths ``positions [T, N, 2]`` coloured by agent (small dot at the start, disc at the end,
    faded where the agent arrived), over the static scene and goal regions."""
    positions, done = _np(positions), _np(done).astype(bool)
    colours = agent_colours(positions.shape[1])
    draw_static(ax, boxes, pillars, arena_half, walls)
    draw_goals(ax, goal, goal_half, colours, arena_half)
    ax.add_collection(
        LineCollection(positions.transpose(1, 0, 2), colors=colours, lw=1.2, alpha=0.9, zorder=2)
    )
    ax.scatter(*positions[0].T, s=6, color=colours, zorder=3)
    end = positions[-1]
    final = colours.copy()
    final[done[-1], 3] = 0.35
    discs = [Circle(p, RADIUS) for p in end]
    ax.add_collection(PatchCollection(discs, facecolor=final, edgecolor="black", lw=0.4, zorder=3))


def save_trajectory_png(traj: dict, path) -> Path:
    """Write a PNG of the paths of a :func:`record_episode` result."""
    fig = _new_figure()
    ax = fig.add_subplot()
    draw_trajectories(
        ax, traj["pos"], traj["done"], traj["boxes"], traj["pillars"], traj["goal"],
        traj["goal_half"], float(traj.get("world_half", ARENA_HALF)), traj.get("walls"),
    )  # fmt: skip
    t, n = traj["pos"].shape[0] - 1, traj["pos"].shape[1]
    ax.set_title(f"{n} agents, {t} steps, {traj['done'][-1].mean():.0%} arrived", fontsize=10)
    return _save(fig, path, dpi=100)


def save_trajectory_gif(traj: dict, path, fps: int = 12, stride: int = 2) -> Path:
    """Write an animated GIF of a :func:`record_episode` result: every ``stride``-th decision
    (and the last), short fading trails, 5 x 5 in at 80 dpi."""
    pos, heading, done = _np(traj["pos"]), _np(traj["heading"]), _np(traj["done"]).astype(bool)
    frames = list(range(0, len(pos), stride))
    if frames[-1] != len(pos) - 1:
        frames.append(len(pos) - 1)
    fig = _new_figure((5.0, 5.0))
    ax = fig.add_subplot()
    colours = agent_colours(pos.shape[1])
    half = float(traj.get("world_half", ARENA_HALF))
    draw_static(ax, traj["boxes"], traj["pillars"], half, traj.get("walls"))
    draw_goals(ax, traj["goal"], traj["goal_half"], colours, half)
    path = Path(path)
    writer = PillowWriter(fps=fps)
    trail = 12  # decisions of trail behind each agent (1 s)
    # pillow picks the format from the name: the temporary file keeps the .gif suffix
    with atomic_path(path, keep_suffix=True) as tmp, writer.saving(fig, str(tmp), dpi=80):
        artists: list = []
        for t in frames:
            for a in artists:
                a.remove()
            tail = pos[max(0, t - trail) : t + 1].transpose(1, 0, 2)
            lines = LineCollection(tail, colors=colours, lw=1.0, alpha=0.6, zorder=2)
            ax.add_collection(lines)
            artists = [lines, *draw_agents(ax, pos[t], heading[t], done[t], colours)]
            ax.set_title(f"t = {t} ({t / 12:.1f} s)", fontsize=9)
            writer.grab_frame()
    return path


# ----------------------------------------------------------------------------- overview
def scenario_overview(path, names=PRESET_OVERVIEW, seed: int = 0) -> Path:
    """A 2 x 2 figure of the initial positions and goals of four presets (seed 0), with a
    thin line from each agent to its goal where the goal is its own."""
    from crowdexp.sim.env import CrowdEnv
    from crowdexp.sim.scenarios import make_scenario

    fig = _new_figure((9.0, 9.0))
    axes = fig.subplots(2, 2).ravel()
    for ax, name in zip(axes, names, strict=True):
        env = CrowdEnv(make_scenario(name), seed=seed)
        env.reset(seed)
        s = env.state
        _, _, first, count = _goal_regions(s.goal[0], s.goal_half[0])
        own = first[count == 1]  # agents with a goal of their own
        links = np.stack([_np(s.pos[0]), _np(s.goal[0])], 1)[own]
        colours = agent_colours(env.num_agents)[own]
        ax.add_collection(LineCollection(links, colors=colours, lw=0.6, alpha=0.6, zorder=1))
        _scene_of(ax, env)
        ax.set_title(f"{name} (N={env.num_agents})", fontsize=10)
    return _save(fig, path, dpi=90)
