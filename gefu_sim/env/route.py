"""The ego's reference route: the lane it should keep, followed across the network."""

from __future__ import annotations

import numpy as np
from highway_env.road.road import RoadNetwork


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

    def next_index(self, index: tuple) -> tuple | None:
        _from, _to, lane_id = index
        nexts = list(self.network.graph.get(_to, {}).keys())
        if not nexts:
            return None
        lanes = self.network.graph[_to][nexts[0]]
        return (_to, nexts[0], min(lane_id, len(lanes) - 1))

    def update(self, position: np.ndarray) -> tuple[float, float]:
        """Advance past finished lanes; returns (s, r) of position on the current lane."""
        s, r = self.lane.local_coordinates(position)
        while s > self.lane.length:
            nxt = self.next_index(self.index)
            if nxt is None:
                break
            self.completed_m += self.lane.length
            self.index, self.lane = nxt, self.network.get_lane(nxt)
            s, r = self.lane.local_coordinates(position)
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
