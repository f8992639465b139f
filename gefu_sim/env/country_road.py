"""A seeded country road built from highway-env's own RoadNetwork and lane classes.

The alignment is a winding two-lane rural road laid out the way a road designer would (German
RAL 2012 / RAS-L rules, numbers in the constants below): curves whose radius follows the design
speed, a clothoid into and out of every arc (so also between reverse curves), minimum arc
lengths, and short straights. Everything scales with the scenario's top speed v, so a scenario
at any speed asks for as much steering per second: the tightest radius is v²/a_lat (a_lat:
RoadConfig's max_lateral_accel_mps2), the widest RADIUS_SPAN times that, and transitions, arcs
and straights are sized in seconds of driving. Two lanes: the ego keeps the right one (index 1), traffic uses
the left one (index 0), whose centre is the reference line the radii refer to.

highway-env has no clothoid lane, so each transition is a run of short circular arcs whose
curvature steps up (or down) in equal increments, each step small enough to change the yaw rate
by at most MAX_YAW_RATE_STEP_RAD_S at the top speed. Heading and position are continuous at
every junction by construction. A highway-env AbstractEnv, stepped by the gefu-sim wrapper.
"""

from __future__ import annotations

import math
from typing import NamedTuple

import numpy as np
from highway_env.envs.common.abstract import AbstractEnv
from highway_env.road.lane import AbstractLane, CircularLane, LineType, StraightLane
from highway_env.road.road import LaneIndex, Road, RoadNetwork
from highway_env.vehicle.behavior import IDMVehicle

EGO_LANE = 1
TRAFFIC_LANE = 0
EGO_START_M = 20.0  # where the ego is placed on the first lane (m along it)

# --- alignment design (per-scenario values follow the top speed v in m/s) -------------------
MIN_RADIUS_FLOOR_M = 50.0  # tightest curve whatever the speed
# Radii are log-uniform in [R_min, RADIUS_SPAN·R_min]: RAL's recommended radius bands span
# 2–2.6× (EKL 4: 150–300 m, EKL 3: 250–600 m, EKL 2: 350–900 m), and R_min = v²/2.5 m/s² is
# RAL's lower bound at 70 km/h (151 m) and 90 km/h (250 m).
RADIUS_SPAN = 2.5
DEFLECTION_DEG = (20.0, 75.0)  # heading change of one curve, uniform
# RAL's minimum arc lengths (40–70 m for EKL 4–1, planned 70–110 km/h) are ~2 s of driving.
MIN_ARC_S = 2.0
# Clothoid length: 2 s of driving, so the lateral jerk entering the tightest curve is
# a_lat / 2 s (1.25 m/s³), kept within RAL's parameter range R/3 <= A <= R (L = A²/R in [R/9, R]).
TRANSITION_S = 2.0
# Piecewise-constant stand-in for the clothoid: each step changes the yaw rate v·Δκ by at most
# this much, which bounds the steering rate a curvature step asks of any driver (~45 °/s wheel).
MAX_YAW_RATE_STEP_RAD_S = 0.02
P_REVERSE = 0.7  # the next curve turns the other way (S-bends); same-way curves get a straight between
P_STRAIGHT_BETWEEN_REVERSE = 0.5  # an intermediate straight between reverse curves
# Intermediate straights, in s of driving: far below RAS-L's 20·V_e m cap on long straights
# (1,400 m at 70 km/h), because the study needs steering in every few seconds of every episode.
STRAIGHT_S = (1.0, 5.0)
START_STRAIGHT_S = 2.0  # the route starts straight so the first frames are calm (after EGO_START_M)
# Traffic starts anywhere in the first 500 m of the left lane (the old roads' first four elements).
TRAFFIC_SPAN_M = 500.0


class PrunedRoadNetwork(RoadNetwork):
    """A RoadNetwork whose closest-lane query skips lanes that cannot be the closest.

    highway-env calls get_closest_lane_index for every vehicle at every sub-step and scores
    every lane, which made clothoid-built roads (10–20 lanes per curve) 15× slower to step.
    A lane's score, |r| + overshoot beyond its ends (+ a heading term >= 0), is at least the
    Euclidean distance to its centreline, hence at least |p − m| − L/2 (m: the lane's midpoint,
    L: its length). Lanes are scored in the order of that bound until the bound exceeds the
    best score, and ties go to the lane first in graph order: the same index as highway-env's
    exhaustive argmin.
    """

    def __init__(self) -> None:
        super().__init__()
        self._bounds = None  # (indexes, lanes, midpoints (N, 2), half lengths (N,)), built on first query

    def add_lane(self, _from: str, _to: str, lane: AbstractLane) -> None:
        super().add_lane(_from, _to, lane)
        self._bounds = None

    def _lane_bounds(self):
        if self._bounds is None:
            indexes, lanes = [], []
            for _from, to_dict in self.graph.items():
                for _to, group in to_dict.items():
                    for _id, lane in enumerate(group):
                        indexes.append((_from, _to, _id))
                        lanes.append(lane)
            mids = np.array([lane.position(lane.length / 2, 0.0) for lane in lanes], dtype=np.float64)
            self._bounds = indexes, lanes, mids, np.array([lane.length / 2 for lane in lanes])
        return self._bounds

    def get_closest_lane_index(self, position: np.ndarray, heading: float | None = None) -> LaneIndex:
        indexes, lanes, mids, halves = self._lane_bounds()
        lower = np.maximum(np.hypot(mids[:, 0] - position[0], mids[:, 1] - position[1]) - halves, 0.0)
        best, best_k = math.inf, -1
        for k in np.argsort(lower, kind="stable"):
            if lower[k] > best:
                break
            score = lanes[k].distance_with_heading(position, heading)
            if score < best or (score == best and k < best_k):
                best, best_k = score, int(k)
        return indexes[best_k]


class Element(NamedTuple):
    """One piece of the alignment: constant curvature (1/m, + = towards +r, the driver's
    right; 0 = straight) over length_m (m) of the reference line. kind: straight, transition, arc."""

    kind: str
    length_m: float
    curvature_per_m: float


def radius_band_m(speed_mps: float, min_radius_m: float, max_radius_m: float | None = None) -> tuple[float, float]:
    """(tightest, widest) curve radius in m for top speed speed_mps (m/s); min_radius_m is
    the caller's bound (v²/a_lat), floored at MIN_RADIUS_FLOOR_M; max_radius_m an optional cap."""
    lo = max(min_radius_m, MIN_RADIUS_FLOOR_M)
    hi = RADIUS_SPAN * lo if max_radius_m is None else max(lo, min(max_radius_m, RADIUS_SPAN * lo))
    return lo, hi


def transition_length_m(radius_m: float, speed_mps: float) -> float:
    """Clothoid length (m) joining a straight to an arc of radius_m at speed_mps: TRANSITION_S
    of driving, within RAL's R/3 <= A <= R, i.e. L in [R/9, R]."""
    return float(np.clip(TRANSITION_S * speed_mps, radius_m / 9.0, radius_m))


def transition_pieces(curvature_per_m: float, length_m: float, speed_mps: float, rising: bool) -> list[Element]:
    """A clothoid from 0 to curvature_per_m (rising) or back (falling) over length_m (m), as
    equal-length arcs at the midpoint curvatures: the same heading change as the clothoid,
    κ·L/2, and yaw-rate steps of at most MAX_YAW_RATE_STEP_RAD_S at speed_mps (m/s)."""
    n = max(2, math.ceil(speed_mps * abs(curvature_per_m) / MAX_YAW_RATE_STEP_RAD_S))
    steps = [(i + 0.5) / n for i in range(n)]
    return [Element("transition", length_m / n, curvature_per_m * f) for f in (steps if rising else steps[::-1])]


def curve_elements(radius_m: float, deflection_rad: float, turn: int, speed_mps: float) -> list[Element]:
    """Clothoid in, arc, clothoid out: a curve that turns the heading by deflection_rad (or
    more, where the arc must be MIN_ARC_S long), towards turn (+1 right, −1 left)."""
    kappa = turn / radius_m
    transition = transition_length_m(radius_m, speed_mps)
    # each transition turns κ·L/2, so the arc turns the rest
    arc = max(deflection_rad * radius_m - transition, MIN_ARC_S * speed_mps)
    return [*transition_pieces(kappa, transition, speed_mps, True), Element("arc", arc, kappa),
            *transition_pieces(kappa, transition, speed_mps, False)]


def road_elements(seed: int, length_m: float, speed_mps: float, min_radius_m: float,
                  max_radius_m: float | None = None) -> list[Element]:
    """The seeded alignment: a start straight, then curves (and intermediate straights) until
    the reference line is at least length_m (m) long. speed_mps: the top speed (m/s)."""
    rng = np.random.default_rng(seed)
    lo, hi = radius_band_m(speed_mps, min_radius_m, max_radius_m)
    elements = [Element("straight", EGO_START_M + START_STRAIGHT_S * speed_mps, 0.0)]
    total, turn = elements[0].length_m, int(rng.choice((-1, 1)))
    while total < length_m:
        reverse = rng.random() < P_REVERSE
        turn = -turn if reverse else turn
        first = len(elements) == 1  # the start straight is the first curve's approach
        added = []
        if not first and (not reverse or rng.random() < P_STRAIGHT_BETWEEN_REVERSE):
            added.append(Element("straight", float(rng.uniform(*STRAIGHT_S)) * speed_mps, 0.0))
        radius = math.exp(rng.uniform(math.log(lo), math.log(hi)))
        deflection = math.radians(rng.uniform(*DEFLECTION_DEG))
        added += curve_elements(radius, deflection, turn, speed_mps)
        elements += added
        total += sum(e.length_m for e in added)
    return elements


def curves_of(elements: list[Element]) -> list[list[Element]]:
    """The curves: maximal runs of curved elements turning one way (a reverse curve, with no
    straight between, is two curves)."""
    curves, run = [], []
    for e in elements:
        if run and (e.curvature_per_m == 0 or (e.curvature_per_m > 0) != (run[-1].curvature_per_m > 0)):
            curves.append(run)
            run = []
        if e.curvature_per_m != 0:
            run.append(e)
    return curves + ([run] if run else [])


def alignment_summary(elements: list[Element]) -> dict[str, float]:
    """What a road designer would report of an alignment: arc radius percentiles (m, weighted
    by arc length), mean curve length (m, transitions included) and deflection (deg), the
    share of distance in curves and in arcs (%), the longest straight (m), and the curvature
    change rate CCR (gon/km: heading change per km, RAL's "Kurvigkeit")."""
    length = sum(e.length_m for e in elements)
    arcs = [e for e in elements if e.kind == "arc"]
    radii, weights = np.array([1 / abs(e.curvature_per_m) for e in arcs]), np.array([e.length_m for e in arcs])
    order = np.argsort(radii)
    cum = np.cumsum(weights[order]) / weights.sum()
    pct = {f"radius_p{q}_m": float(radii[order][np.searchsorted(cum, q / 100)]) for q in (5, 50, 95)}
    curves = curves_of(elements)
    turning = sum(abs(e.curvature_per_m) * e.length_m for e in elements)  # rad
    return {
        **pct,
        "curve_length_m": float(np.mean([sum(e.length_m for e in c) for c in curves])),
        "deflection_deg": float(np.degrees(np.mean([sum(abs(e.curvature_per_m) * e.length_m for e in c) for c in curves]))),
        "curved_pct": 100.0 * sum(e.length_m for e in elements if e.curvature_per_m) / length,
        "arc_pct": 100.0 * weights.sum() / length,
        "longest_straight_m": max((e.length_m for e in elements[1:] if e.curvature_per_m == 0), default=0.0),
        "ccr_gon_per_km": turning * 200 / math.pi / (length / 1000),
    }


def network_from_elements(elements: list[Element], lane_width_m: float = 3.5, speed_limit_mps: float = 25.0) -> RoadNetwork:
    """Lanes along the elements, nodes n0 → n1 → … (one edge per element); lane 0 (left,
    the reference line) and lane 1 (right, lane_width_m to its right)."""
    net = PrunedRoadNetwork()
    pos, psi = np.zeros(2), 0.0
    lines = ((LineType.CONTINUOUS_LINE, LineType.STRIPED), (LineType.NONE, LineType.CONTINUOUS_LINE))
    offsets = (0.0, lane_width_m)
    for k, e in enumerate(elements):
        right = np.array([-math.sin(psi), math.cos(psi)])
        fwd = np.array([math.cos(psi), math.sin(psi)])
        if e.curvature_per_m == 0:
            for i, r in enumerate(offsets):
                net.add_lane(f"n{k}", f"n{k + 1}", StraightLane(pos + r * right, pos + e.length_m * fwd + r * right,
                             width=lane_width_m, line_types=lines[i], speed_limit=speed_limit_mps))
            pos = pos + e.length_m * fwd
            continue
        radius, turn = 1.0 / abs(e.curvature_per_m), 1 if e.curvature_per_m > 0 else -1  # +1: towards +r
        angle = e.length_m / radius
        centre = pos + turn * radius * right
        phase0 = psi - turn * math.pi / 2
        for i, r in enumerate(offsets):
            net.add_lane(f"n{k}", f"n{k + 1}", CircularLane(centre, radius - turn * r, phase0, phase0 + turn * angle,
                         clockwise=turn > 0, width=lane_width_m, line_types=lines[i], speed_limit=speed_limit_mps))
        psi += turn * angle
        pos = centre + radius * np.array([math.cos(phase0 + turn * angle), math.sin(phase0 + turn * angle)])
    return net


def country_road_network(seed: int, length_m: float, lane_width_m: float = 3.5, min_radius_m: float = MIN_RADIUS_FLOOR_M,
                         max_radius_m: float | None = None, speed_limit_mps: float = 25.0) -> RoadNetwork:
    """The seeded country road for top speed speed_limit_mps (m/s): road_elements as lanes."""
    elements = road_elements(seed, length_m, speed_limit_mps, min_radius_m, max_radius_m)
    return network_from_elements(elements, lane_width_m, speed_limit_mps)


def lane_at_distance(net: RoadNetwork, lane_id: int, distance_m: float) -> tuple[LaneIndex, float]:
    """(lane index, s in m) of the point distance_m (m) along lane lane_id from the road's start
    (the last lane's end if the road is shorter)."""
    k = 0
    while True:
        index = (f"n{k}", f"n{k + 1}", lane_id)
        lane = net.get_lane(index)
        if distance_m <= lane.length or f"n{k + 2}" not in net.graph.get(f"n{k + 1}", {}):
            return index, min(distance_m, lane.length)
        distance_m -= lane.length
        k += 1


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
                "min_radius_m": MIN_RADIUS_FLOOR_M,
                "max_radius_m": None,  # None: RADIUS_SPAN × min_radius_m
                "ego_speed": 20.0,
                "design_speed_mps": None,  # the speed the road is laid out for; None: ego_speed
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
                                   cfg["max_radius_m"], cfg["design_speed_mps"] or cfg["ego_speed"])
        self.road = Road(network=net, np_random=self.np_random, record_history=False)
        start = ("n0", "n1", EGO_LANE)
        ego = self.action_type.vehicle_class.make_on_lane(self.road, start, longitudinal=EGO_START_M, speed=cfg["ego_speed"])
        self.road.vehicles.append(ego)
        self.controlled_vehicles = [ego]
        rng = self.np_random
        lo, hi = cfg["traffic_speed_range"]
        for _ in range(cfg["vehicles_count"]):
            index, s = lane_at_distance(net, TRAFFIC_LANE, float(rng.uniform(0, TRAFFIC_SPAN_M)))
            v = IDMVehicle.make_on_lane(self.road, index, longitudinal=s, speed=float(rng.uniform(lo, hi)))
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
