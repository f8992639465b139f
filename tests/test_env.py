"""The sensor environment: checkers, seeding, geometry, steering sign, conditions."""

import dataclasses
import math

import gymnasium as gym
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env
from highway_env.road.lane import CircularLane, LineType, StraightLane
from highway_env.road.road import RoadNetwork

import gefu_sim  # noqa: F401  (registers the ids)
from gefu_sim.config import ConfigError
from gefu_sim.env.registration import TASK_IDS, make_env
from gefu_sim.env.scenario import load_scenario, scenario_names
from gefu_sim.render.camera import CameraConfig, PinholeCamera, car_frame
from gefu_sim.render.dashcam import DashcamRenderer
from gefu_sim.render.ground import GroundMap, make_textures
from gefu_sim.render.lighting import LightingConfig
from gefu_sim.render.road_geometry import sample_network
from gefu_sim.render.world import WorldContent
from gefu_sim.sensors import DVSConfig

SCENARIO_FOR_TASK = {"country_road": "day", "racetrack": "racetrack", "lane_keeping": "lane_keeping"}


def short(name, **changes):
    return dataclasses.replace(load_scenario(name), **changes)


def run(env, steps, seed=0):
    obs, info = env.reset(seed=seed)
    out = [(obs, info)]
    for _ in range(steps):
        obs, _, term, trunc, info = env.step(env.unwrapped.expert_action())
        out.append((obs, info))
        if term or trunc:
            break
    return out


@pytest.mark.parametrize("task", list(TASK_IDS))
def test_gymnasium_and_sb3_env_checkers(task):
    from stable_baselines3.common.env_checker import check_env as sb3_check_env

    env = gym.make(TASK_IDS[task], scenario=SCENARIO_FOR_TASK[task], render_mode="rgb_array")
    check_env(env.unwrapped, skip_render_check=False)
    with pytest.warns(UserWarning):  # SB3 notes the 2-D "aps" image; it is not an error
        sb3_check_env(env.unwrapped)
    u = env.unwrapped
    obs, _ = u.reset(seed=0)
    for _ in range(3):
        obs, *_ = u.step(u.expert_action())
    assert u.observation_space.contains(obs)
    aps = obs["aps"].astype(float)
    assert aps.std() > 20 and 40 < aps.mean() < 220  # a rendered road (offscreen SDL), not a blank frame
    assert obs["dvs"].sum() > 1000  # the car drives: the scene changes
    topdown = u.render()[24:, -u.scenario.camera.width:].astype(float)  # the panel's last third, below its caption
    assert topdown.std() > 5 and 0.001 < np.mean(topdown == 255) < 0.2  # white lane lines on the road
    env.close()


def test_every_scenario_loads_and_is_listed():
    names = scenario_names()
    for required in ("day", "dusk", "night", "tunnel", "glare", "fog", "stop_and_go", "fast"):
        assert required in names
    for name in names:
        sc = load_scenario(name)
        assert sc.name == name and sc.description


@pytest.mark.parametrize("table, message", [
    ("[speed]\nspeed_kmh = -5", r"bad.toml: \[speed\]: speed_kmh = -5"),
    ("[lighting]\nambiant = 1", r"unknown key\(s\) ambiant"),
    # a value of the wrong type: TOML's "false" is a string, and a non-empty string would be true
    ('[lighting]\nheadlights = "false"', r"bad.toml: \[lighting\]: headlights = 'false' is str, expected bool"),
    ("[traffic]\nvehicles = 2.5", r"vehicles = 2.5 is float, expected int"),
])
def test_scenario_errors_name_file_and_key(tmp_path, table, message):
    bad = tmp_path / "bad.toml"
    bad.write_text(f'name = "bad"\ndescription = "x"\n{table}\n')
    with pytest.raises(ConfigError, match=message):
        load_scenario(bad)


def test_an_unknown_scenario_is_named_and_an_integral_float_is_an_int(tmp_path):
    with pytest.raises(ConfigError, match="unknown scenario 'nigth'"):
        load_scenario("nigth")
    sc = tmp_path / "sc.toml"
    sc.write_text('name = "sc"\ndescription = "x"\n[traffic]\nvehicles = 2.0\n')  # a sweep's integral float
    vehicles = load_scenario(sc).traffic.vehicles
    assert vehicles == 2 and isinstance(vehicles, int)
    from gefu_sim.config import from_table
    from gefu_sim.env.scenario import RoadConfig

    road = from_table(RoadConfig, {"seed": np.int64(3), "lane_width_m": np.float32(3.5)}, "[road]")  # numpy scalars
    assert (road.seed, road.lane_width_m) == (3, 3.5) and type(road.seed) is int


def test_seed_reproduces_everything():
    a = run(make_env("night"), 6, seed=5)
    b = run(make_env("night"), 6, seed=5)
    for (oa, ia), (ob, ib) in zip(a, b):
        np.testing.assert_array_equal(oa["aps"], ob["aps"])
        np.testing.assert_array_equal(oa["dvs"], ob["dvs"])
        assert ia["lateral_offset_m"] == ib["lateral_offset_m"]
    c = run(make_env("night"), 6, seed=6)
    assert not np.array_equal(a[-1][0]["aps"], c[-1][0]["aps"])


def test_vector_env_runs_async():
    sc = short("day", episode_s=1.0)
    envs = gym.vector.AsyncVectorEnv([lambda: gym.make(TASK_IDS["country_road"], scenario=sc)] * 2)
    obs, _ = envs.reset(seed=0)
    assert obs["aps"].shape == (2, 260, 346) and obs["dvs"].shape == (2, 2, 260, 346)
    obs, *_ = envs.step(np.zeros((2, 1), np.float32))
    envs.close()
    assert envs.observation_space.contains(obs)
    assert not np.array_equal(obs["aps"][0], obs["aps"][1])  # seeds 0 and 1: two different roads
    for i in range(2):  # each sub-process is the single env with its own seed, bit for bit
        single = make_env(sc)
        single.reset(seed=i)
        one, *_ = single.step(np.zeros(1, np.float32))
        np.testing.assert_array_equal(obs["aps"][i], one["aps"])
        np.testing.assert_array_equal(obs["dvs"][i], one["dvs"])
        assert one["dvs"].sum() > 1000


def test_lateral_offset_and_wheel_angle_follow_the_steering_sign():
    # day starts on an 80 m straight: steering alone moves the car off the lane centre
    for action, iso_sign in ((-0.5, 1.0), (0.5, -1.0), (0.0, 0.0)):  # highway-env's − is a left turn, ISO +
        env = make_env("day", sensors=False)
        env.reset(seed=0)
        for _ in range(10):  # 0.5 s at 70 km/h
            _, _, _, _, info = env.step(np.array([action], np.float32))
        assert np.sign(info["steering_wheel_deg"]) == iso_sign
        assert np.sign(info["heading_error_rad"]) == iso_sign
        if iso_sign:
            assert np.sign(info["lateral_offset_m"]) == iso_sign and abs(info["lateral_offset_m"]) > 0.5
        else:
            assert abs(info["lateral_offset_m"]) < 1e-6


def test_straight_lane_markings_converge_at_the_vanishing_point():
    cam = PinholeCamera(CameraConfig())
    for lateral in (-5.25, -1.75, 1.75):
        fwd = np.array([10.0, 1e5])
        x, y, z = cam.to_camera(fwd, np.full(2, lateral), np.full(2, -cam.config.height_m))
        u, v = cam.project((x, y, z))
        assert abs(u[1] - cam.cx) < 0.05 and abs(v[1] - cam.horizon_row) < 0.05
        assert (u[0] < cam.cx) == (lateral < 0)  # left markings on the left


def _render_single_lane(lane) -> np.ndarray:
    net = RoadNetwork()
    net.add_lane("a", "b", lane)
    lanes = sample_network(net, 0.5)
    r = DashcamRenderer(CameraConfig(), LightingConfig(), GroundMap(lanes, make_textures(0)), WorldContent())
    start = lane.position(5.0, 0.0)
    return r.render(start - 0.5 * np.array([math.cos(lane.heading_at(5.0)), math.sin(lane.heading_at(5.0))]),
                    lane.heading_at(5.0))


def _marking_columns(image, rows):
    """Mean column of the narrow bright runs of each row: the lane markings (bright verge
    patches are wide runs and are ignored)."""
    out = []
    for r in rows:
        row = image[r]
        bright = np.concatenate([[0], (row > np.median(row) + 0.5 * (row.max() - np.median(row))).astype(int), [0]])
        edges = np.flatnonzero(np.diff(bright))
        centres = [(a + b - 1) / 2 for a, b in zip(edges[::2], edges[1::2]) if b - a <= 15]
        out.append(float(np.mean(centres)))
    return out


def test_a_left_curve_bends_left_in_the_image():
    both = (LineType.CONTINUOUS, LineType.CONTINUOUS)
    straight = _render_single_lane(StraightLane([0, 0], [300, 0], width=3.5, line_types=both))
    # counter-clockwise in highway-env's frame = heading decreasing = a LEFT turn for the driver
    left = _render_single_lane(CircularLane([0, -120], 120, math.pi / 2, math.pi / 2 - 1.5, clockwise=False,
                                            width=3.5, line_types=both))
    horizon = int(PinholeCamera(CameraConfig()).horizon_row)
    rows = [horizon + 10, 200]  # ~30 m and ~3 m ahead
    far_s, near_s = _marking_columns(straight, rows)
    far_l, near_l = _marking_columns(left, rows)
    assert abs(far_s - near_s) < 3  # a straight road's markings are centred at all depths
    assert far_l < near_l - 10  # the far road is to the left


def test_ground_truth_steering_sign_on_a_known_left_curve():
    env = make_env("racetrack")  # segment b→c is a counter-clockwise arc: a left turn
    wheel = []
    env.reset(seed=0)
    for _ in range(120):
        _, _, term, _, info = env.step(env.unwrapped.expert_action())
        if env.unwrapped.route.index[:2] == ("b", "c") and env.unwrapped.route.s > 5:
            wheel.append(info["steering_wheel_deg"])
    assert len(wheel) > 10 and np.median(wheel) > 20  # ISO: + = left
    # and in highway-env's frame a point at −y lies to the driver's left (r < 0)
    assert car_frame(np.array([[0.0, -1.0]]), np.zeros(2), 0.0)[1][0] < 0


def _aps_dvs_stats(name, steps=20, **changes):
    frames = run(make_env(short(name, **changes)), steps, seed=1)
    aps = np.stack([o["aps"] for o, _ in frames[-8:]]).astype(float)
    events = np.mean([o["dvs"].sum() for o, _ in frames[-8:]])
    return aps, events


def test_conditions_change_sensor_statistics_as_they_should():
    day, day_events = _aps_dvs_stats("day")
    night, _ = _aps_dvs_stats("night")
    glare, _ = _aps_dvs_stats("glare")
    assert night.mean() < 0.5 * day.mean()
    # night: noisier relative to signal (temporal noise between frames of similar content)
    rel_noise = lambda a: np.std(np.diff(a, axis=0)) / a.mean()  # noqa: E731
    assert rel_noise(night) > 2 * rel_noise(day)
    assert np.mean(glare == 255) > 20 * max(np.mean(day == 255), 1e-4)
    assert day_events > 1000


def test_stop_and_go_silences_the_dvs_at_standstill_with_the_ideal_preset():
    sc = short("stop_and_go", dvs=DVSConfig.preset("ideal"),
               speed=dataclasses.replace(load_scenario("stop_and_go").speed, speed_kmh=20, cruise_s=0.5, stop_s=3.0))
    env = make_env(sc)
    env.reset(seed=0)
    moving, standing = [], []
    for _ in range(110):  # 0.5 s cruise, 2.2 s braking, then 2.8 s of the 3 s stop
        obs, _, _, _, info = env.step(env.unwrapped.expert_action())
        (standing if info["speed_kmh"] == 0 else moving).append(int(obs["dvs"].sum()))
    assert len(standing) > 20 and max(moving) > 100
    assert standing[1:] == [0] * (len(standing) - 1)  # from the first full step at rest: silence


@pytest.mark.parametrize("name, steps", [("day", 300), ("racetrack", 300), ("lane_keeping", 200)])
def test_expert_keeps_the_lane(name, steps):
    frames = run(make_env(name), steps, seed=1)
    offsets = np.abs([i["lateral_offset_m"] for _, i in frames])
    assert len(frames) == steps + 1 and all(i["on_road"] for _, i in frames)
    assert offsets.mean() < 0.3 and offsets.max() < 1.2


def test_ground_texture_is_world_locked_across_map_redraws():
    net = RoadNetwork()
    net.add_lane("a", "b", StraightLane([0, 0], [500, 0], width=3.5, line_types=(LineType.CONTINUOUS, LineType.STRIPED)))
    ground = GroundMap(sample_network(net, 0.5), make_textures(3))
    r = DashcamRenderer(CameraConfig(), LightingConfig(), ground, WorldContent())
    first = r.render(np.array([100.0, 1.75]), 0.0)
    ground._draw(np.array([113.37, 1.75]))  # redraw around another centre, still within reach
    again = r.render(np.array([100.0, 1.75]), 0.0)
    assert ground.redraws == 2  # the render used the shifted map
    np.testing.assert_allclose(again, first, atol=1e-4)


@pytest.mark.parametrize("scenario", ["day", "night"])
def test_the_rigs_counts_path_gives_the_event_paths_observations(scenario):
    """The closed loop runs the DVS's counts-only path; the recorder asks for events. Same seed,
    same observations, and the events' histogram is the observation's counts."""
    from gefu_sim.sensors import event_histogram

    counts_env, events_env = make_env(scenario), make_env(scenario, return_events=True)
    a, _ = counts_env.reset(seed=7)
    b, _ = events_env.reset(seed=7)
    fired = 0
    for _ in range(6):
        action = counts_env.unwrapped.expert_action()
        a, _, _, _, _ = counts_env.step(action)
        b, _, _, _, info = events_env.step(action)
        np.testing.assert_array_equal(a["aps"], b["aps"])
        np.testing.assert_array_equal(a["dvs"], b["dvs"])
        hist = np.minimum(event_histogram(info["events"], 346, 260), 255)
        np.testing.assert_array_equal(hist, b["dvs"])
        fired += int(a["dvs"].sum())
    assert fired > 10_000  # driving content: the comparison is not between empty frames
    counts_env.close()
    events_env.close()
