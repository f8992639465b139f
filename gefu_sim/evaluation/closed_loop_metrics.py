"""Closed-loop lane-keeping metrics of one episode, and their aggregation over episodes.

An episode runs in intervention mode (the env re-centres the car when |offset| > 1 m, when
it leaves the road or crashes, and goes on), so one rollout gives both NVIDIA's autonomy and
the termination-style scores (an off-road or crash event is where a terminating episode
would have ended: survival time and route completion are measured up to it).
"""

from __future__ import annotations

import math

import numpy as np

VEHICLE_WIDTH_M = 2.0  # highway-env's Vehicle.WIDTH
INTERVENTION_PENALTY_S = 6.0  # Bojarski et al. 2016
# What `evaluate` prints and `compare` draws, with their titles. Not off-road rate or completion:
# in intervention mode the car is re-centred at 1 m, before it can leave the road (0 of ~780
# stored episodes went off-road or crashed), so those read the same for every policy; steering
# smoothness is how a model that keeps the lane by jittering shows.
HEADLINE_TITLES = {"autonomy_pct": "autonomy (%)", "mean_abs_offset_m": "mean abs offset (m)",
                   "interventions": "interventions", "steering_smoothness_deg_per_s": "steering rate (deg/s)",
                   "in_lane_pct": "in lane (%)"}
HEADLINE = tuple(HEADLINE_TITLES)


def episode_metrics(traj: dict[str, np.ndarray], dt_s: float) -> dict[str, float]:
    """traj: per policy step, arrays of equal length:
    offset_m (ISO), lane_width_m, distance_m (along the route, at the step's end), intervention
    (bool), departure ("offroad", "crash", "offset" or ""), wheel_deg (commanded),
    expert_wheel_deg; and start_distance_m, the route distance at the reset (so the first step's
    travel counts). Step i ends at (i + 1)·dt_s: an off-road or crash event detected there ends
    survival at that time.
    Per-distance scores (departures per km, route completion) are NaN for a car that never moved:
    they are undefined there, not 0 or 10⁹ (aggregation leaves NaN out)."""
    off = np.asarray(traj["offset_m"], float)
    n = len(off)
    if n == 0:
        raise ValueError("episode_metrics: the trajectory has no steps")
    elapsed = n * dt_s
    half_free = (np.asarray(traj["lane_width_m"], float) - VEHICLE_WIDTH_M) / 2  # room each side of the car
    in_lane = np.abs(off) <= half_free
    departures = int(np.sum(in_lane[:-1] & ~in_lane[1:]) + (0 if in_lane[0] else 1))
    dist = np.asarray(traj["distance_m"], float)
    start = float(traj["start_distance_m"])
    travelled = float(dist[-1] - start)
    departure = np.asarray(traj["departure"]).astype(str)
    fatal = np.flatnonzero((departure == "offroad") | (departure == "crash"))
    first = int(fatal[0]) if fatal.size else n - 1
    survival = (first + 1) * dt_s
    completed = float(dist[first] - start)
    wheel = np.asarray(traj["wheel_deg"], float)
    expert = np.asarray(traj["expert_wheel_deg"], float)
    turning = np.abs(expert) > 1.0
    interventions = int(np.sum(traj["intervention"]))
    return {
        "mean_abs_offset_m": float(np.mean(np.abs(off))),
        "rms_offset_m": float(np.sqrt(np.mean(off**2))),
        "sdlp_m": float(np.std(off)),
        "in_lane_pct": 100.0 * float(np.mean(in_lane)),
        "lane_departures_per_km": departures / (travelled / 1000.0) if travelled > 0 else math.nan,
        "offroad": float(np.any(departure == "offroad")),
        "crash": float(np.any(departure == "crash")),
        "distance_m": travelled,
        "completion_pct": 100.0 * completed / travelled if travelled > 0 else math.nan,
        "survival_s": float(survival),
        "interventions": float(interventions),
        "autonomy_pct": 100.0 * (1.0 - INTERVENTION_PENALTY_S * interventions / elapsed),
        "steering_smoothness_deg_per_s": float(np.mean(np.abs(np.diff(wheel))) / dt_s) if n > 1 else 0.0,
        "expert_rmse_deg": float(np.sqrt(np.mean((wheel - expert) ** 2))),
        "expert_direction_acc": (float(np.mean(np.sign(wheel[turning]) == np.sign(expert[turning])))
                                 if turning.any() else math.nan),
        "elapsed_s": float(elapsed),
    }


def mean_interval(values) -> dict[str, float]:
    """{mean, lo, hi, n} of the finite values: the mean with a 95 % Student-t interval
    (scipy.stats.t; NaN bounds for a single value, all NaN for none)."""
    from scipy import stats

    values = np.asarray(values, float)
    values = values[np.isfinite(values)]
    if values.size == 0:
        return {"mean": math.nan, "lo": math.nan, "hi": math.nan, "n": 0}
    mean = float(values.mean())
    if values.size > 1:
        half = float(stats.t.ppf(0.975, values.size - 1)) * float(values.std(ddof=1)) / math.sqrt(values.size)
    else:
        half = math.nan
    return {"mean": mean, "lo": mean - half, "hi": mean + half, "n": int(values.size)}


def aggregate(episodes: list[dict[str, float]]) -> dict[str, dict[str, float]]:
    """{metric: {mean, lo, hi, n}}: mean over episodes with a t-based 95 % interval."""
    out = {key: mean_interval([e[key] for e in episodes]) for key in episodes[0]}
    for rate, flag in (("offroad_rate", "offroad"), ("crash_rate", "crash")):  # share of episodes with one
        if flag in out:
            out[rate] = out[flag]
    return out
