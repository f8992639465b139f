"""A seeded country road built from highway-env's own RoadNetwork and lane classes.

Straights and circular arcs with radii of 50–800 m (bounded below by the top speed and a
comfortable lateral acceleration), two lanes: the ego keeps the right one (index 1), traffic
uses the left one. A highway-env AbstractEnv, stepped by the gefu-sim wrapper.
"""

from __future__ import annotations

import math

import numpy as np
from highway_env.envs.common.abstract import AbstractEnv
from highway_env.road.lane import CircularLane, LineType, StraightLane
from highway_env.road.road import Road, RoadNetwork
from highway_env.vehicle.behavior import IDMVehicle

EGO_LANE = 1
TRAFFIC_LANE = 0


def country_road_network(
    seed: int,
    length_m: float,
    lane_width_m: float = 3.5,
    min_radius_m: float = 50.0,
    max_radius_m: float = 800.0,
    speed_limit_mps: float = 25.0,
) -> RoadNetwork:
    """A chain of straights and arcs, nodes n0 → n1 → … ; lane 0 left, lane 1 right."""
    rng = np.random.default_rng(seed)
    net = RoadNetwork()
    pos, psi, total, k = np.zeros(2), 0.0, 0.0, 0
    lines = ((LineType.CONTINUOUS_LINE, LineType.STRIPED), (LineType.NONE, LineType.CONTINUOUS_LINE))
    offsets = (0.0, lane_width_m)
    min_radius_m = min(max(min_radius_m, 50.0), max_radius_m)
    first = True
    while total < length_m:
        right = np.array([-math.sin(psi), math.cos(psi)])
        fwd = np.array([math.cos(psi), math.sin(psi)])
        if first or rng.random() < 0.4:  # the route starts straight so the first frames are calm
            seg_len = 80.0 if first else rng.uniform(60.0, 300.0)
            first = False
            for i, r in enumerate(offsets):
                net.add_lane(f"n{k}", f"n{k + 1}", StraightLane(pos + r * right, pos + seg_len * fwd + r * right,
                             width=lane_width_m, line_types=lines[i], speed_limit=speed_limit_mps))
            pos, length = pos + seg_len * fwd, seg_len
        else:
            radius = math.exp(rng.uniform(math.log(min_radius_m), math.log(max_radius_m)))
            angle = min(math.radians(rng.uniform(15.0, 80.0)), 600.0 / radius)
            turn = 1 if rng.random() < 0.5 else -1  # +1: towards +r (driver's right)
            centre = pos + turn * radius * right
            phase0 = psi - turn * math.pi / 2
            for i, r in enumerate(offsets):
                net.add_lane(f"n{k}", f"n{k + 1}", CircularLane(centre, radius - turn * r, phase0, phase0 + turn * angle,
                             clockwise=turn > 0, width=lane_width_m, line_types=lines[i], speed_limit=speed_limit_mps))
            psi += turn * angle
            pos = centre + radius * np.array([math.cos(phase0 + turn * angle), math.sin(phase0 + turn * angle)])
            length = radius * angle
        total += length
        k += 1
    return net


class CountryRoadEnv(AbstractEnv):
    """highway-env task: keep the right lane of a seeded country road."""

    @classmethod
    def default_config(cls) -> dict:
        config = super().default_config()
        config.update(
            {
                "observation": {"type": "AttributesObservation", "attributes": ["time"]},
                "action": {"type": "ContinuousAction", "longitudinal": False, "lateral": True,
                           "steering_range": [-0.2, 0.2]},
                "simulation_frequency": 100,
                "policy_frequency": 100,
                "road_seed": 0,
                "road_length_m": 3000.0,
                "lane_width": 3.5,
                "min_radius_m": 50.0,
                "max_radius_m": 800.0,
                "ego_speed": 20.0,
                "vehicles_count": 3,
                "traffic_speed_range": [11.0, 30.0],
                "duration": 1e9,
                "offroad_terminal": True,
            }
        )
        return config

    def _reset(self) -> None:
        cfg = self.config
        net = country_road_network(cfg["road_seed"], cfg["road_length_m"], cfg["lane_width"], cfg["min_radius_m"],
                                   cfg["max_radius_m"], cfg["ego_speed"])
        self.road = Road(network=net, np_random=self.np_random, record_history=False)
        start = ("n0", "n1", EGO_LANE)
        ego = self.action_type.vehicle_class.make_on_lane(self.road, start, longitudinal=20.0, speed=cfg["ego_speed"])
        self.road.vehicles.append(ego)
        self.controlled_vehicles = [ego]
        rng = self.np_random
        lo, hi = cfg["traffic_speed_range"]
        for _ in range(cfg["vehicles_count"]):
            node = int(rng.integers(0, min(4, len(net.graph))))
            index = (f"n{node}", f"n{node + 1}", TRAFFIC_LANE)
            lane = net.get_lane(index)
            v = IDMVehicle.make_on_lane(self.road, index, longitudinal=float(rng.uniform(0, lane.length)),
                                        speed=float(rng.uniform(lo, hi)))
            v.enable_lane_change = False
            v.target_speed = v.speed
            if all(np.linalg.norm(v.position - o.position) > 15 for o in self.road.vehicles):
                self.road.vehicles.append(v)

    def _reward(self, action) -> float:
        _, lateral = self.vehicle.lane.local_coordinates(self.vehicle.position)
        return 1.0 / (1.0 + lateral**2)

    def _is_terminated(self) -> bool:
        return self.vehicle.crashed or (self.config["offroad_terminal"] and not self.vehicle.on_road)

    def _is_truncated(self) -> bool:
        return False
