"""Vectorised sampling of highway-env lanes.

highway-env's lanes evaluate one point per call; the renderer needs thousands per episode,
so Straight, Sine and Circular lanes are evaluated here in closed form (same formulas as
highway_env/road/lane.py) and any other lane class falls back to its own position().
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from highway_env.road.lane import AbstractLane, CircularLane, LineType, SineLane, StraightLane
from highway_env.road.road import RoadNetwork


def lane_points(lane: AbstractLane, s: np.ndarray, r: float | np.ndarray = 0.0) -> np.ndarray:
    """World positions (N, 2) of lane coordinates (s, r)."""
    s = np.asarray(s, dtype=np.float64)
    r = np.broadcast_to(np.asarray(r, dtype=np.float64), s.shape)
    if isinstance(lane, SineLane):
        r = r + lane.amplitude * np.sin(lane.pulsation * s + lane.phase)
    if isinstance(lane, StraightLane):
        return lane.start + s[:, None] * lane.direction + r[:, None] * lane.direction_lateral
    if isinstance(lane, CircularLane):
        phi = lane.direction * s / lane.radius + lane.start_phase
        rad = lane.radius - r * lane.direction
        return lane.center + rad[:, None] * np.stack([np.cos(phi), np.sin(phi)], axis=1)
    return np.array([lane.position(si, ri) for si, ri in zip(s, r)])


def lane_headings(lane: AbstractLane, s: np.ndarray) -> np.ndarray:
    s = np.asarray(s, dtype=np.float64)
    if isinstance(lane, SineLane):
        return lane.heading + np.arctan(lane.amplitude * lane.pulsation * np.cos(lane.pulsation * s + lane.phase))
    if isinstance(lane, StraightLane):
        return np.full(s.shape, lane.heading)
    if isinstance(lane, CircularLane):
        return lane.direction * s / lane.radius + lane.start_phase + np.pi / 2 * lane.direction
    return np.array([lane.heading_at(si) for si in s])


@dataclass
class SampledLane:
    """A lane sampled every `step_m`: centre and edges (N, 2) and the line type per side."""

    index: tuple
    s: np.ndarray
    centre: np.ndarray
    left: np.ndarray  # edge at r = −w/2
    right: np.ndarray  # edge at r = +w/2
    line_types: tuple


def sample_network(network: RoadNetwork, step_m: float = 1.0) -> list[SampledLane]:
    out = []
    for _from, tos in network.graph.items():
        for _to, lanes in tos.items():
            for i, lane in enumerate(lanes):
                n = max(2, int(np.ceil(lane.length / step_m)) + 1)
                s = np.linspace(0.0, lane.length, n)
                half = lane.width_at(0) / 2
                out.append(
                    SampledLane((_from, _to, i), s, lane_points(lane, s, 0.0), lane_points(lane, s, -half),
                                lane_points(lane, s, half), tuple(lane.line_types))
                )
    return out


__all__ = ["LineType", "SampledLane", "lane_headings", "lane_points", "sample_network"]
