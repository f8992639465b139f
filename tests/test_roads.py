"""Country roads that discriminate (study v2, item 2): the generator's geometry, and its calibration.

The old roads (straights of 60–300 m with p = 0.4, curvature steps at every junction) let the
zero-steering policy keep +28 % autonomy over 60 s of stop_and_go and 100 % over 15 s of fog.
The roads of gefu_sim/env/country_road.py put a curve within a few seconds of every point and
join every element with a clothoid. Pinned here on the study's first episode seed: in 15 s
episodes (the length calibrated for) zero steering ends at <= 0 % autonomy and the expert at
>= 99 % with mean |offset| <= 0.1 m, on every country-road condition.
"""

from __future__ import annotations

import math

import numpy as np
import pytest
from highway_env.road.road import RoadNetwork

import gefu_sim  # noqa: F401  (registers the ids, selects the offscreen SDL driver)
from gefu_sim.conventions import EVALUATION_SEED
from gefu_sim.env import country_road as cr
from gefu_sim.env.registration import make_env
from gefu_sim.env.scenario import load_scenario
from gefu_sim.evaluation.closed_loop_metrics import episode_metrics
from gefu_sim.evaluation.rollout import INTERVENTION_OFFSET_M
from gefu_sim.render.world import in_tunnel

COUNTRY_ROADS = ("day", "dusk", "night", "tunnel", "glare", "fog", "stop_and_go", "fast")
CALIBRATED_EPISODE_S = 15.0


def design(name: str) -> tuple[float, float]:
    """(top speed m/s, tightest radius m) of a scenario, as the env passes them to the generator."""
    sc = load_scenario(name)
    v = sc.speed.max_speed_mps
    return v, max(50.0, v**2 / sc.road.max_lateral_accel_mps2)


def elements_of(name: str, seed: int, seconds: float = 60.0) -> list[cr.Element]:
    v, r_min = design(name)
    return cr.road_elements(seed, v * seconds + 600.0, v, r_min)


@pytest.mark.parametrize("name", COUNTRY_ROADS)
def test_alignment_follows_the_design_rules(name):
    v, r_min = design(name)
    lo, hi = cr.radius_band_m(v, r_min)
    for seed in range(20):
        elements = elements_of(name, seed)
        start, rest = elements[0], elements[1:]
        assert start.curvature_per_m == 0 and start.length_m == pytest.approx(cr.EGO_START_M + cr.START_STRAIGHT_S * v)
        assert rest[0].kind == "transition"  # the first curve follows the start straight
        for e in rest:
            if e.kind == "straight":
                assert cr.STRAIGHT_S[0] * v - 1e-9 <= e.length_m <= cr.STRAIGHT_S[1] * v + 1e-9
            elif e.kind == "arc":
                assert lo - 1e-9 <= 1 / abs(e.curvature_per_m) <= hi + 1e-9
                assert e.length_m >= cr.MIN_ARC_S * v - 1e-9
            else:  # transition pieces are never tighter than the arc they lead to
                assert 1 / abs(e.curvature_per_m) >= lo - 1e-9
        kappa = np.array([0.0] + [e.curvature_per_m for e in elements] + [0.0])
        assert np.max(np.abs(np.diff(kappa))) * v <= cr.MAX_YAW_RATE_STEP_RAD_S + 1e-12  # no curvature jump
        for curve in cr.curves_of(elements):
            assert curve[0].kind == curve[-1].kind == "transition"  # clothoid in and out of every arc


def test_transition_pieces_turn_as_much_as_the_clothoid():
    for kappa, length_m, v in ((1 / 151, 38.9, 19.4), (-1 / 77, 27.8, 13.9), (1 / 444, 66.7, 33.3)):
        pieces = cr.transition_pieces(kappa, length_m, v, rising=True)
        assert sum(p.length_m for p in pieces) == pytest.approx(length_m)
        assert sum(p.curvature_per_m * p.length_m for p in pieces) == pytest.approx(kappa * length_m / 2)
        falling = cr.transition_pieces(kappa, length_m, v, rising=False)
        assert [p.curvature_per_m for p in falling] == [p.curvature_per_m for p in pieces][::-1]
        assert abs(pieces[0].curvature_per_m) < abs(pieces[-1].curvature_per_m) < abs(kappa)


def test_lanes_join_continuously_in_position_and_heading():
    v, r_min = design("fog")
    net = cr.country_road_network(3, 1500.0, 3.5, r_min, speed_limit_mps=v)
    n = len(net.graph)
    for lane_id in (0, 1):
        lanes = [net.get_lane((f"n{k}", f"n{k + 1}", lane_id)) for k in range(n)]
        for a, b in zip(lanes, lanes[1:]):
            assert np.linalg.norm(a.position(a.length, 0.0) - b.position(0.0, 0.0)) < 1e-6
            assert math.remainder(a.heading_at(a.length) - b.heading_at(0.0), 2 * math.pi) == pytest.approx(0.0, abs=1e-9)


def test_pruned_closest_lane_equals_highway_envs_exhaustive_search():
    v, r_min = design("day")
    net = cr.country_road_network(5, 1200.0, 3.5, r_min, speed_limit_mps=v)
    rng = np.random.default_rng(0)
    for lane in net.lanes_list()[::2]:
        for s in (0.0, lane.length / 2, lane.length):
            p = lane.position(s, float(rng.uniform(-3, 6))) + rng.normal(0, 2, 2)
            for heading in (float(rng.uniform(-math.pi, math.pi)), None):
                assert net.get_closest_lane_index(p, heading) == RoadNetwork.get_closest_lane_index(net, p, heading)


@pytest.mark.parametrize("name", ["day", "fog", "fast"])
def test_curvature_statistics(name):
    """The distribution the README reports: a winding road at every speed, a curve most of the way."""
    v, r_min = design(name)
    lo, hi = cr.radius_band_m(v, r_min)
    stats = cr.alignment_summary([e for seed in range(30) for e in elements_of(name, seed)])
    assert lo <= stats["radius_p5_m"] < stats["radius_p50_m"] < stats["radius_p95_m"] <= hi
    assert 75 <= stats["curved_pct"] <= 95 and 40 <= stats["arc_pct"] <= 75
    assert 40 <= stats["deflection_deg"] <= 55


def drive(name: str, policy: str, seconds: float, seed: int = EVALUATION_SEED) -> dict[str, float]:
    """One intervention-mode episode, sensors off; the metrics of episode_metrics, plus the
    largest steering-wheel rate (deg/s)."""
    env = make_env(name, sensors=False, intervention_offset_m=INTERVENTION_OFFSET_M, episode_s=seconds)
    _, info = env.reset(seed=seed)
    u = env.unwrapped
    traj = {k: [] for k in ("offset_m", "lane_width_m", "distance_m", "intervention", "departure", "wheel_deg",
                            "expert_wheel_deg")}
    traj["start_distance_m"] = info["distance_m"]
    done = False
    while not done:
        expert_deg = info["expert_steering_wheel_deg"]
        action = u.expert_action() if policy == "expert" else np.zeros(1, np.float32)
        _, _, terminated, truncated, info = env.step(action)
        done = terminated or truncated
        for key, value in (("offset_m", info["lateral_offset_m"]), ("lane_width_m", info["lane_width_m"]),
                           ("distance_m", info["distance_m"]), ("intervention", info["intervention"]),
                           ("departure", info["departure"] or ""), ("wheel_deg", info["steering_wheel_deg"]),
                           ("expert_wheel_deg", expert_deg)):
            traj[key].append(value)
    env.close()
    dt_s = 1.0 / u.scenario.policy_hz
    m = episode_metrics({k: np.asarray(v) for k, v in traj.items()}, dt_s)
    return {**m, "max_wheel_rate_deg_s": float(np.max(np.abs(np.diff(traj["wheel_deg"])))) / dt_s}


@pytest.mark.parametrize("name", COUNTRY_ROADS)
def test_zero_steering_fails_and_the_expert_does_not(name):
    zero = drive(name, "zero", CALIBRATED_EPISODE_S)
    expert = drive(name, "expert", CALIBRATED_EPISODE_S)
    assert zero["autonomy_pct"] <= 0.0, zero
    assert expert["autonomy_pct"] >= 99.0 and expert["mean_abs_offset_m"] <= 0.1, expert
    # clothoids: no curvature step asks the expert for a jerk of the wheel (was 186–323 deg/s)
    assert expert["max_wheel_rate_deg_s"] < 60.0, expert


def test_the_tunnel_test_still_drives_inside_the_first_tunnel():
    """tests/test_tunnel_surfaces.py drives `tunnel` (seed 100) to 12 and 14 s expecting the car
    inside the first tunnel (250 m along the route): roads that change must keep it there."""
    env = make_env("tunnel", sensors=False)
    env.reset(seed=100)
    u = env.unwrapped
    inside = {}
    while u.t_us * 1e-6 < 14.0 - 1e-9:
        env.step(u.expert_action())
        if round(u.t_us * 1e-6, 6) in (12.0, 14.0):
            inside[round(u.t_us * 1e-6)] = in_tunnel(u.world, u.inner.vehicle.position)
    env.close()
    assert inside == {12: True, 14: True}
