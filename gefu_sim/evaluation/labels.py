"""What the open-loop labels measure: per condition, the test labels' spread and how much of it
is the road's (the expert's curvature feed-forward) rather than its reaction to the car's pose.

A model scored by RMSE on labels that are mostly the expert's corrections of injected noise
learns the jitter; on clean test drives most of the label should be the road. The report prints
this table beside the RMSE so a reader can judge what the RMSE measures.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from gefu_sim.data.protocol import ProtocolConfig
from gefu_sim.data.reader import RawRecording


def road_part(label_deg: np.ndarray, road_deg: np.ndarray) -> dict[str, float]:
    """Spread of labels (steering-wheel °, (N,)) and of their road part (same samples):
    std of each and of the remainder, and the road's share of the label variance,
    1 − var(label − road) / var(label) (1: the label is the road; ≤ 0: the road explains none)."""
    label, road = np.asarray(label_deg, np.float64), np.asarray(road_deg, np.float64)
    if label.shape != road.shape or label.size < 2:
        raise ValueError(f"need two equal-length series of at least 2 samples, got {label.shape} and {road.shape}")
    var = float(np.var(label))
    rest = float(np.var(label - road))
    return {"n": int(label.size), "label_std_deg": float(np.sqrt(var)), "road_std_deg": float(np.std(road)),
            "remainder_std_deg": float(np.sqrt(rest)), "road_share": 1.0 - rest / var if var > 0 else float("nan")}


def recording_labels(path: Path) -> tuple[str, str | None, np.ndarray, np.ndarray, np.ndarray]:
    """(condition, split, label °, road part °, speed km/h) of a gefu-sim recording: the label
    signal (steering_wheel_angle, one sample per policy step), /gefu/road_steering_wheel_angle
    and vehicle_speed, written in the same steps."""
    rec = RawRecording(path)
    try:
        if "gefu" not in rec.h5 or "road_steering_wheel_angle" not in rec.h5["gefu"]:
            raise ValueError(f"{path}: no /gefu/road_steering_wheel_angle (recorded before issue 15; re-record it)")
        road = rec.h5["gefu"]["road_steering_wheel_angle"][:, 1]
        label = rec.signals["steering_wheel_angle"][1][: len(road)]
        speed = rec.signals["vehicle_speed"][1][: len(road)]
        return rec.condition, rec.split, np.asarray(label), np.asarray(road), np.asarray(speed)
    finally:
        rec.close()


def label_table(paths: list[Path], split: str = "test",
                min_speed_kmh: float = ProtocolConfig().test_min_speed_kmh) -> list[dict]:
    """One row per condition of the recordings made for `split`: road_part() of their labels at
    speeds ≥ min_speed_kmh, the samples the open loop scores (protocol: slower ones are SLOW),
    and `n_slow`, how many were left out."""
    by_condition: dict[str, list[tuple[np.ndarray, np.ndarray, int]]] = {}
    for path in paths:
        condition, rec_split, label, road, speed = recording_labels(path)
        if rec_split == split:
            scored = speed >= min_speed_kmh
            by_condition.setdefault(condition, []).append((label[scored], road[scored], int(np.sum(~scored))))
    rows = []
    for condition, parts in by_condition.items():
        label = np.concatenate([p[0] for p in parts])
        road = np.concatenate([p[1] for p in parts])
        rows.append({"condition": condition, **road_part(label, road), "n_slow": sum(p[2] for p in parts)})
    return rows
