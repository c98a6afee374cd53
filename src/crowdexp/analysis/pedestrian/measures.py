"""Pedestrian-science measures of recorded episodes, through PedPy, and Weidmann's diagram.

A recorded episode (:func:`crowdexp.sim.record.record_episode`: pos ``[T+1, N, 2]``, done
``[T+1, N]``) becomes a :class:`pedpy.TrajectoryData` at the decision rate (12 frames/s); an
agent's trajectory ends at the frame it arrives (it then leaves the world). Density is PedPy's
classic density in a measurement area, speed PedPy's individual speed (over +-0.5 s) averaged
in the area per frame, flow from PedPy's N(t) at a measurement line.
"""

from __future__ import annotations

import math

import numpy as np
import pandas as pd

from crowdexp.sim.world import DT

FRAME_RATE = 1.0 / DT  # frames per second: one frame per decision
SPEED_FRAMES = 6  # PedPy frame_step: speed from the displacement over +-6 frames (+-0.5 s)

# Weidmann (1993): v(rho) = V_FREE (1 - exp(-GAMMA (1 / rho - 1 / RHO_MAX)))
WEIDMANN_V_FREE = 1.34  # [m/s]
WEIDMANN_GAMMA = 1.913  # [1/m^2]
WEIDMANN_RHO_MAX = 5.4  # [1/m^2]


def weidmann_speed(rho) -> np.ndarray:
    """Weidmann's speed [m/s] at density ``rho`` [1/m^2] (0 at and above the jam density)."""
    rho = np.asarray(rho, dtype=np.float64)
    with np.errstate(divide="ignore"):
        v = WEIDMANN_V_FREE * (1 - np.exp(-WEIDMANN_GAMMA * (1 / rho - 1 / WEIDMANN_RHO_MAX)))
    return np.where(rho >= WEIDMANN_RHO_MAX, 0.0, v)


def trajectory_data(traj: dict):
    """A :class:`pedpy.TrajectoryData` of a recorded episode: every frame at which an agent is
    in the world (live before the decision that led to the frame; frame 0 for everyone)."""
    import pedpy

    pos, done = np.asarray(traj["pos"]), np.asarray(traj["done"]).astype(bool)
    present = np.concatenate([np.ones_like(done[:1]), ~done[:-1]], 0)  # [T+1, N]
    frame, agent = np.nonzero(present)
    data = pd.DataFrame(
        {"id": agent, "frame": frame, "x": pos[frame, agent, 0], "y": pos[frame, agent, 1]}
    )
    return pedpy.TrajectoryData(data=data, frame_rate=FRAME_RATE)


def density_speed(traj: dict, area: list[tuple[float, float]], window: tuple[float, float]):
    """Classic density [1/m^2] and mean speed [m/s] in the polygon ``area`` per frame, averaged
    over the frames of the time ``window`` [s] (speed over the frames with someone inside).

    Returns (density, speed, frames used); NaN speed when nobody was inside.
    """
    import pedpy

    data = trajectory_data(traj)
    zone = pedpy.MeasurementArea(area)
    dens = pedpy.compute_classic_density(traj_data=data, measurement_area=zone)
    ind = pedpy.compute_individual_speed(
        traj_data=data, frame_step=SPEED_FRAMES,
        speed_calculation=pedpy.SpeedCalculation.BORDER_SINGLE_SIDED,
    )  # fmt: skip
    speed = pedpy.compute_mean_speed_per_frame(
        traj_data=data, individual_speed=ind, measurement_area=zone
    )
    both = dens.merge(speed, on="frame")
    t = both["frame"] / FRAME_RATE
    sel = both[(t >= window[0]) & (t <= window[1])]
    occupied = sel[sel["density"] > 0]
    v = float(occupied["speed"].mean()) if len(occupied) else math.nan
    return float(sel["density"].mean()), v, len(sel)


def bottleneck_flow(traj: dict, line: list[tuple[float, float]], low: float = 0.1,
                    high: float = 0.9) -> dict:  # fmt: skip
    """Flow [1/s] through the measurement ``line`` from PedPy's N(t): the slope between the
    times at which ``low`` and ``high`` of the crossings had happened (the steady part), plus
    the number that crossed and the time of the last crossing [s]."""
    import pedpy

    data = trajectory_data(traj)
    nt, crossing = pedpy.compute_n_t(traj_data=data, measurement_line=pedpy.MeasurementLine(line))
    times = np.sort(crossing["frame"].to_numpy()) / FRAME_RATE
    n = len(times)
    out = {"crossed": n, "last_crossing_s": float(times[-1]) if n else math.nan}
    if n < 5:
        return {**out, "flow": math.nan}
    i0, i1 = int(math.floor(low * (n - 1))), int(math.ceil(high * (n - 1)))
    dt = times[i1] - times[i0]
    return {**out, "flow": (i1 - i0) / dt if dt > 0 else math.nan}


def crossing_time(traj: dict, start, axis, distance: float) -> float:
    """Time [s] at which agent 0 first got ``distance`` m along ``axis`` from ``start``
    (linear between decisions); inf if it never did."""
    pos = np.asarray(traj["pos"])[:, 0]  # [T+1, 2]
    along = (pos - np.asarray(start)) @ np.asarray(axis)
    past = np.nonzero(along >= distance)[0]
    if len(past) == 0:
        return math.inf
    k = int(past[0])
    if k == 0:
        return 0.0
    frac = (distance - along[k - 1]) / max(along[k] - along[k - 1], 1e-12)
    return (k - 1 + frac) * DT


# ----------------------------------------------------------------------- closed ring (fd)
VORONOI_EVERY = 12  # Voronoi cells every 12th frame (1 per second): the costly part
VORONOI_CUTOFF = 2.0  # [m] PedPy cut-off radius of the Voronoi cells


def ring_measures(traj: dict, pieces: list[list[tuple[float, float]]],
                  outer: list[tuple[float, float]], inner: list[tuple[float, float]],
                  window: tuple[float, float]) -> dict:  # fmt: skip
    """Fundamental-diagram measures of a recorded ring episode (agents circling the origin
    counter-clockwise; nobody leaves).

    ``pieces``: the measurement area as convex polygons of equal area that tile it (PedPy's
    measurement areas must be convex; a sector of an annulus is not); ``outer`` and ``inner``:
    the walls' polygons (the walkable area for the Voronoi cells lies between them);
    ``window``: (start, end) [s]. Speed is the component of PedPy's individual velocity (over
    +-0.5 s) along the ring, ``(x v_y - y v_x) / |x|``.

    Returns, as means over the frames of the window: ``density`` (PedPy classic density of the
    area: the mean over its equal pieces) and ``speed`` (mean over the agents in the area, from
    PedPy's per-piece means weighted by the pieces' counts; frames with someone inside),
    ``voronoi_density`` and ``voronoi_speed`` (PedPy Voronoi, mean over the pieces, every
    ``VORONOI_EVERY``-th frame), ``frames``; and ``speed_series``, the mean speed along the ring
    of all agents per frame of the window (an array, for :func:`stationarity`).
    """
    import pedpy

    data = trajectory_data(traj)
    zones = [pedpy.MeasurementArea(p) for p in pieces]
    ind = pedpy.compute_individual_speed(
        traj_data=data, frame_step=SPEED_FRAMES, compute_velocity=True,
        speed_calculation=pedpy.SpeedCalculation.BORDER_SINGLE_SIDED,
    )  # fmt: skip
    xy = data.data[["id", "frame", "x", "y"]].merge(ind, on=["id", "frame"])
    r = np.hypot(xy["x"], xy["y"]).clip(lower=1e-9)
    xy["speed"] = (xy["x"] * xy["v_y"] - xy["y"] * xy["v_x"]) / r
    along = xy[["id", "frame", "speed"]]
    t0, t1 = (round(w * FRAME_RATE) for w in window)
    inside = (along["frame"] >= t0) & (along["frame"] <= t1)
    series = along[inside].groupby("frame")["speed"].mean().to_numpy()

    counts, speed_sums = 0.0, 0.0  # per frame [F]: agents in the area, their summed speeds
    for zone in zones:
        dens = pedpy.compute_classic_density(traj_data=data, measurement_area=zone)
        mean = pedpy.compute_mean_speed_per_frame(traj_data=data, individual_speed=along,
                                                  measurement_area=zone)  # fmt: skip
        both = dens.merge(mean, on="frame")
        both = both[(both["frame"] >= t0) & (both["frame"] <= t1)]
        n = both["density"].to_numpy() * zone.area
        counts, speed_sums = counts + n, speed_sums + n * both["speed"].to_numpy()
    occupied = counts > 0.5
    area = sum(z.area for z in zones)

    frames = np.arange(t0, t1 + 1, VORONOI_EVERY)
    sub = data.data[data.data["frame"].isin(frames)][["id", "frame", "x", "y"]]
    sub_data = pedpy.TrajectoryData(data=sub, frame_rate=FRAME_RATE)
    cells = pedpy.compute_individual_voronoi_polygons(
        traj_data=sub_data, walkable_area=pedpy.WalkableArea(outer, obstacles=[inner]),
        cut_off=pedpy.Cutoff(radius=VORONOI_CUTOFF, quad_segments=3),
    )  # fmt: skip
    sub_speed = along[along["frame"].isin(frames)]
    v_dens, v_speed = [], []
    for zone in zones:
        d, intersection = pedpy.compute_voronoi_density(individual_voronoi_data=cells,
                                                        measurement_area=zone)  # fmt: skip
        v = pedpy.compute_voronoi_speed(
            traj_data=sub_data, individual_speed=sub_speed,
            individual_voronoi_intersection=intersection, measurement_area=zone,
        )  # fmt: skip
        # PedPy fills the frames between the sampled ones with 0: keep the sampled ones
        v_dens.append(d[d["frame"].isin(frames)]["density"].mean())
        v_speed.append(v[v["frame"].isin(frames)]["speed"].mean())
    return {
        "density": float(counts.mean() / area),
        "speed": float((speed_sums[occupied] / counts[occupied]).mean())
        if occupied.any()
        else math.nan,
        "voronoi_density": float(np.mean(v_dens)),
        "voronoi_speed": float(np.mean(v_speed)),
        "frames": len(counts),
        "speed_series": series,
    }


def stationarity(series, tolerance: float = 0.05, relative: float = 0.10) -> dict:
    """Whether a speed series [m/s] is stationary: the means of its first and second half differ
    by at most ``max(tolerance, relative * mean)``. Returns the two means, the allowed
    difference and ``stationary`` (False for an empty series)."""
    s = np.asarray(series, dtype=np.float64)
    if len(s) < 2:
        return {"first_half": math.nan, "second_half": math.nan, "allowed": math.nan,
                "stationary": False}  # fmt: skip
    half = len(s) // 2
    a, b = float(s[:half].mean()), float(s[half:].mean())
    allowed = max(tolerance, relative * abs(float(s.mean())))
    return {"first_half": a, "second_half": b, "allowed": allowed,
            "stationary": bool(abs(a - b) <= allowed)}  # fmt: skip
