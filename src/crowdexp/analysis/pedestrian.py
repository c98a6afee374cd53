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
