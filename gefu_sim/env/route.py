"""The ego's reference route: the lane it should keep, followed across the network."""

from __future__ import annotations

import math

import numpy as np
from highway_env.road.lane import CircularLane
from highway_env.road.road import RoadNetwork


def local_coordinates(lane, position: np.ndarray, s_hint: float | None) -> tuple[float, float]:
    """(s, r) of position on lane. highway-env's CircularLane wraps its phase to ±π around
    the start, so on arcs longer than half a circle s jumps back; unwrapping around the
    previous s (s_hint) keeps it continuous."""
    if not isinstance(lane, CircularLane) or s_hint is None:
        return lane.local_coordinates(position)
    delta = np.asarray(position) - lane.center
    phi = math.atan2(delta[1], delta[0])
    phi_hint = lane.direction * s_hint / lane.radius + lane.start_phase
    dphi = math.atan2(math.sin(phi - phi_hint), math.cos(phi - phi_hint))
    s = s_hint + lane.direction * dphi * lane.radius
    r = lane.direction * (lane.radius - float(np.linalg.norm(delta)))
    return s, r


class ReferenceRoute:
    """The lane the ego should keep, followed edge by edge (same lane id) along the network.

    Tracks the ego itself, so the lateral error never jumps to a neighbouring lane the way
    highway-env's closest-lane `vehicle.lane_offset` does when a dashed line is crossed.
    """

    def __init__(self, network: RoadNetwork, start: tuple) -> None:
        self.network = network
        self.index = start
        self.lane = network.get_lane(start)
        self.completed_m = 0.0  # lengths of the lanes already left behind
        self.s, self.r = None, 0.0  # last tracked coordinates on self.lane

    def next_index(self, index: tuple) -> tuple | None:
        _from, _to, lane_id = index
        nexts = list(self.network.graph.get(_to, {}).keys())
        if not nexts:
            return None
        lanes = self.network.graph[_to][nexts[0]]
        return (_to, nexts[0], min(lane_id, len(lanes) - 1))

    def update(self, position: np.ndarray) -> tuple[float, float]:
        """Advance past finished lanes; returns (s, r) of position on the current lane."""
        s, r = local_coordinates(self.lane, position, self.s)
        while s > self.lane.length:
            nxt = self.next_index(self.index)
            if nxt is None:
                break
            overshoot = s - self.lane.length  # approximate s on the next lane
            self.completed_m += self.lane.length
            self.index, self.lane = nxt, self.network.get_lane(nxt)
            s, r = local_coordinates(self.lane, position, overshoot)
        self.s, self.r = s, r
        return s, r

    def distance_m(self, s: float) -> float:
        return self.completed_m + s

    def point_ahead(self, s: float, ahead_m: float, lateral_m: float = 0.0) -> np.ndarray:
        """World point `ahead_m` along the route from s on the current lane."""
        lane, index, s_target = self.lane, self.index, s + ahead_m
        while s_target > lane.length:
            nxt = self.next_index(index)
            if nxt is None:
                s_target = lane.length
                break
            s_target -= lane.length
            index, lane = nxt, self.network.get_lane(nxt)
        return lane.position(s_target, lateral_m)

    def heading_ahead(self, s: float, ahead_m: float) -> float:
        lane, index, s_target = self.lane, self.index, s + ahead_m
        while s_target > lane.length:
            nxt = self.next_index(index)
            if nxt is None:
                return lane.heading_at(lane.length)
            s_target -= lane.length
            index, lane = nxt, self.network.get_lane(nxt)
        return lane.heading_at(s_target)
