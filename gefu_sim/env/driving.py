"""The gefu-sim gymnasium environment: highway-env driving seen through an emulated DAVIS.

One policy step (default 20 Hz) holds the steering action over `sim_hz / policy_hz` simulator
sub-steps (default 100 Hz). Each sub-step is rendered (dashcam or top-down, linear
irradiance) and fed to the DVS emulator; the APS integrates the sub-frames inside its
exposure, plus dashcam renders at poses interpolated between sub-steps where the image moves
too far within the exposure for its sub-frames alone to show the blur (sensors/aps.py). The
observation carries the step's events as a 2×H×W count frame and the latest APS frame.

Sub-stepping: the inner highway-env env is configured with policy_frequency ==
simulation_frequency (one sub-step per inner step) and stepped `substeps` times by this
wrapper (highway-env's own per-sub-step hook, AbstractEnv._automatic_rendering, fires only
with a pygame viewer after an env.render() call each step, and is private).
"""

from __future__ import annotations

import dataclasses
import math

import gymnasium as gym
import numpy as np
from gymnasium import spaces
from highway_env.envs.lane_keeping_env import LaneKeepingEnv
from highway_env.envs.racetrack_env import RacetrackEnv

from gefu_sim.config import ConfigError
from gefu_sim.conventions import (
    MAX_EPISODE_S,
    STEERING_RANGE_RAD,
    highway_rad_from_wheel_deg,
    kmh_from_mps,
    wheel_deg_from_highway_rad,
    wrap_angle,
)
from gefu_sim.env.country_road import EGO_LANE, CountryRoadEnv
from gefu_sim.env.expert import course_rad, expert_steering_rad, lane_curvature, road_steering_rad
from gefu_sim.env.route import ReferenceRoute
from gefu_sim.env.scenario import Scenario, load_scenario
from gefu_sim.env.sensor_rig import OBS_COUNT_MAX, SensorRig
from gefu_sim.render.camera import PinholeCamera
from gefu_sim.render.dashcam import DashcamRenderer
from gefu_sim.render.ground import GroundMap, make_textures
from gefu_sim.render.panels import sensor_panel
from gefu_sim.render.road_geometry import sample_network
from gefu_sim.render.scenery import VehicleSnapshot
from gefu_sim.render.topdown import TopdownRenderer
from gefu_sim.render.world import generate_world, in_tunnel
from gefu_sim.sensors.events import EVENT_DTYPE


def country_road_config(sc: Scenario) -> dict:
    """CountryRoadEnv's road and traffic settings for a scenario: the road laid out for its
    design speed (the top speed unless `road.design_speed_kmh` is set), long enough for the
    episode at the top speed."""
    design_mps = sc.road.design_speed_kmh / 3.6 if sc.road.design_speed_kmh > 0 else sc.speed.max_speed_mps
    return {
        "lane_width": sc.road.lane_width_m,
        "ego_speed": sc.speed.max_speed_mps,
        "design_speed_mps": design_mps,
        "min_radius_m": max(50.0, design_mps**2 / sc.road.max_lateral_accel_mps2),
        "road_length_m": sc.speed.max_speed_mps * sc.episode_s + 600.0,
        "vehicles_count": sc.traffic.vehicles,
        "traffic_speed_range": [sc.traffic.speed_kmh_min / 3.6, sc.traffic.speed_kmh_max / 3.6],
    }


class GefuDrivingEnv(gym.Env):
    """Lane keeping on a highway-env road with APS + DVS observations.

    Observation: Dict(aps=uint8 H×W, dvs=uint8 2×H×W event counts (ON, OFF) of the step).
    Action: Box(−1, 1, (1,)) normalised steering, + = right (highway-env's sign).
    """

    metadata = {"render_modes": ["rgb_array"], "render_fps": 20}

    def __init__(self, task: str | None = None, scenario: str | Scenario = "day", return_events: bool = False,
                 render_mode: str | None = None, sensors: bool = True, intervention_offset_m: float | None = None,
                 episode_s: float | None = None) -> None:
        """sensors=False skips rendering, DVS and APS (zero images; for state-based RL).
        intervention_offset_m: when set, a lateral offset beyond it, leaving the road or a
        crash is an intervention: the car is re-centred and the episode goes on (NVIDIA's
        autonomy protocol); info["intervention"] and info["departure"] report it.
        episode_s overrides the scenario's episode length. reset(options={"scenario": ...,
        "episode_s": ...}) reconfigures the env for another scenario (env pools reuse one env
        process for a whole study); options={"return_events": bool} switches info["events"]
        (the step's event list; the DVS then runs its event path) for the episodes from then on."""
        self.sensors = sensors
        self.intervention_offset_m = intervention_offset_m
        if render_mode not in (None, "rgb_array"):
            raise ConfigError(f"render_mode must be None or 'rgb_array', got {render_mode!r}")
        self.render_mode = render_mode
        self.return_events = return_events
        self.inner = None
        self._topdown_view = None
        self._last = None
        self._configure(scenario, episode_s, task)

    def _configure(self, scenario, episode_s: float | None, task: str | None = None) -> None:
        """Set the scenario (and episode length), its spaces and a fresh inner highway-env."""
        sc = load_scenario(scenario)
        if episode_s is not None:
            if not 0 < episode_s <= MAX_EPISODE_S:
                raise ConfigError(f"episode_s must be in (0, {MAX_EPISODE_S:g}] s, got {episode_s}")
            sc = dataclasses.replace(sc, episode_s=float(episode_s))
        task = task or sc.task
        if task not in STEERING_RANGE_RAD:
            raise ConfigError(f"unknown task {task!r}; choose one of {', '.join(STEERING_RANGE_RAD)}")
        if self.inner is not None and sc == self.scenario and task == self.task:
            return
        self.scenario, self.task = sc, task
        self.max_steer_rad = STEERING_RANGE_RAD[self.task]
        cam = self.scenario.camera
        self.metadata = {**self.metadata, "render_fps": self.scenario.policy_hz}
        self.observation_space = spaces.Dict(
            {
                "aps": spaces.Box(0, 255, (cam.height, cam.width), np.uint8),
                "dvs": spaces.Box(0, OBS_COUNT_MAX, (2, cam.height, cam.width), np.uint8),
            }
        )
        self.action_space = spaces.Box(-1.0, 1.0, (1,), np.float32)
        self._px_per_m, self._focal_px = _image_motion_scales(cam)
        if self.inner is not None:
            self._close_views()
            self.inner.close()
        self.inner = self._make_inner()

    # ------------------------------------------------------------------ construction
    def _make_inner(self):
        sc = self.scenario
        common = {
            "observation": {"type": "AttributesObservation", "attributes": ["time"]},
            "simulation_frequency": sc.sim_hz,
            "policy_frequency": sc.sim_hz,  # one sub-step per inner step; this wrapper holds actions
            "duration": 1e9,
        }
        action = {"type": "ContinuousAction", "longitudinal": False, "lateral": True,
                  "steering_range": [-self.max_steer_rad, self.max_steer_rad]}
        if self.task == "racetrack":
            return RacetrackEnv(config={**common, "action": action, "other_vehicles": sc.traffic.vehicles,
                                        "terminate_off_road": True})
        if self.task == "lane_keeping":
            return LaneKeepingEnv(config={**common, "action": {**action, "dynamical": True}})
        return CountryRoadEnv(config={**common, "action": action, **country_road_config(sc)})

    def _episode_seeds(self) -> dict[str, int]:
        seq = np.random.SeedSequence([int(self.np_random.integers(2**31)), self.scenario.road.seed])
        return dict(zip(("inner", "road", "world", "dvs", "aps"), (int(s.generate_state(1)[0]) for s in seq.spawn(5))))

    # ------------------------------------------------------------------ gym API
    def reset(self, *, seed: int | None = None, options: dict | None = None):
        super().reset(seed=seed)
        if options and ("scenario" in options or "episode_s" in options):
            self._configure(options.get("scenario", self.scenario), options.get("episode_s"))
        if options and "return_events" in options:  # per episode: a pool's envs serve policies that differ
            self.return_events = bool(options["return_events"])
        sc = self.scenario
        seeds = self._episode_seeds()
        if self.task == "country_road":
            self.inner.config["road_seed"] = seeds["road"]
        self.inner.reset(seed=seeds["inner"])
        if self.task == "lane_keeping":  # its ego starts 4 m off its first lane; start centred
            self.inner.vehicle.position = self.inner.road.network.get_lane(("c", "d", 0)).position(50, 0)
        ego = self.inner.vehicle
        ego.color = (255, 255, 255)
        paint = np.random.default_rng(seeds["world"])
        for other in self.inner.road.vehicles:  # body albedo, seeded (renderers read v.albedo)
            other.albedo = float(paint.uniform(0.05, 0.6))
        net = self.inner.road.network
        start = ego.lane_index if self.task != "country_road" else ("n0", "n1", EGO_LANE)
        self.route = ReferenceRoute(net, start)
        self.route.update(ego.position)
        self._build_renderer(net, seeds)
        self.rig = SensorRig(sc, dvs_seed=seeds["dvs"], aps_seed=seeds["aps"], events=self.return_events)
        self.steps = 0
        self.t_us = 0
        self.interventions = 0
        self._set_speed(0.0)
        self._yaw_rate_rad_s = 0.0
        self._last_action = np.zeros(1, np.float32)
        obs = self.rig.reset(self._render_frame(), 0) if self.sensors else self._blank_obs()
        info = self._info(np.zeros(0, EVENT_DTYPE))
        self._last = (obs, info)
        return obs, info

    def step(self, action):
        sc = self.scenario
        action = np.clip(np.asarray(action, dtype=np.float32).reshape(1), -1.0, 1.0)
        self._last_action = action
        terminated = False
        sub_us = round(1e6 / sc.sim_hz)
        heading0 = self.inner.vehicle.heading
        blur = self._blur_times(self.t_us + sc.substeps * sub_us, sub_us) if self.sensors else []
        for _ in range(sc.substeps):
            t_next_us = self.t_us + sub_us
            self._set_speed(self.t_us * 1e-6)
            before = self._poses() if blur and blur[0] < t_next_us else None
            _, _, inner_terminated, _, _ = self.inner.step(action)
            while before is not None and blur and blur[0] < t_next_us:  # exposure samples in this sub-step
                t = blur.pop(0)
                self.rig.expose(self._render_between(before, (t - self.t_us) / sub_us), t)
            self.t_us = t_next_us
            if self.sensors:
                self.rig.sample(self._render_frame(), self.t_us)
            terminated = bool(inner_terminated or self.inner.vehicle.crashed or not self.inner.vehicle.on_road)
            if terminated:
                break
        self._yaw_rate_rad_s = wrap_angle(self.inner.vehicle.heading - heading0) * sc.policy_hz
        self.steps += 1
        obs, events = self.rig.read() if self.sensors else (self._blank_obs(), np.zeros(0, EVENT_DTYPE))
        info = self._info(events)
        half = info["lane_width_m"] / 2
        reward = 0.0 if terminated else float(max(0.0, 1.0 - (info["lateral_offset_m"] / half) ** 2))
        info["intervention"], info["departure"] = False, None
        if self.intervention_offset_m is not None:
            if terminated or abs(info["lateral_offset_m"]) > self.intervention_offset_m:
                info["intervention"] = True
                info["departure"] = "crash" if info["crashed"] else ("offroad" if not info["on_road"] else "offset")
                self.recenter()
                obs = self._after_recenter(info)
                terminated = False
        truncated = self.steps >= sc.max_steps and not terminated
        self._last = (obs, info)
        return obs, reward, terminated, truncated, info

    def render(self):
        if self.render_mode != "rgb_array" or self._last is None:
            return None
        obs, _ = self._last
        return sensor_panel(obs["aps"], obs["dvs"], self.topdown_image(), f"APS {self.scenario.name}")

    def close(self) -> None:
        self._close_views()
        self.inner.close()

    def _close_views(self) -> None:
        if self._topdown_view is not None:
            self._topdown_view.close()
            self._topdown_view = None
        if isinstance(getattr(self, "_renderer", None), TopdownRenderer):
            self._renderer.close()
        self._renderer = None

    # ------------------------------------------------------------------ privileged access
    def expert_action(self) -> np.ndarray:
        """The expert's action for the current state, in this env's action space."""
        delta = expert_steering_rad(self.inner.vehicle, self.route, self.route.s, self.route.r)
        return np.array([np.clip(delta / self.max_steer_rad, -1.0, 1.0)], np.float32)

    def recenter(self) -> None:
        """Put the car back on the reference lane's centre, aligned with it (an intervention).
        The sensors restart on the new view, as at an episode's start: the DVS memorises it
        (a 1 m teleport within one sub-step would fire a burst of events no real correction
        makes, seen only by the event models and, in a recording, trained on) and the APS
        captures it; that observation is `_restart_obs`."""
        v = self.inner.vehicle
        if v.crashed:  # the car it hit is taken off the road, or the ego would be put back into it
            road = self.inner.road
            road.vehicles = [o for o in road.vehicles if o is v or not o.crashed]
        s = self.route.s
        v.position = np.asarray(self.route.lane.position(s, 0.0), dtype=np.float64)
        v.heading = self.route.lane.heading_at(s)
        v.crashed = False
        v.impact = None  # else the next sub-step applies the collision's impact again: a second "crash"
        if hasattr(v, "lateral_speed"):
            v.lateral_speed = 0.0
            v.yaw_rate = 0.0
        self.interventions += 1
        self._yaw_rate_rad_s = 0.0  # aligned with the lane: the next exposure's blur starts from rest
        self._restart_obs = self.rig.reset(self._render_frame(), self.t_us) if self.sensors else self._blank_obs()

    # ------------------------------------------------------------------ internals
    # What the policy reads from info to choose its next action; after an intervention these are
    # those of the re-centred car, while the rest of info (offset, departure, distance) stays the
    # step's outcome, which the metrics score.
    _POLICY_INFO = ("expert_action", "expert_steering_wheel_deg", "road_steering_wheel_deg", "heading_error_rad",
                    "state", "events")

    def _after_recenter(self, info: dict) -> dict[str, np.ndarray]:
        """The observation after an intervention re-centred the car (`recenter`: the sensors'
        restart on the new view, no events), with info's policy-facing fields updated in place."""
        after = self._info(np.zeros(0, EVENT_DTYPE))
        info.update({k: after[k] for k in self._POLICY_INFO if k in after})
        return self._restart_obs

    def _blank_obs(self) -> dict[str, np.ndarray]:
        """Zero images, for sensors=False (state-based RL)."""
        return {k: np.zeros(space.shape, np.uint8) for k, space in self.observation_space.spaces.items()}

    def _set_speed(self, t_s: float) -> None:
        self.inner.vehicle.speed = self.scenario.speed.speed_mps(t_s)

    def _build_renderer(self, net, seeds) -> None:
        sc = self.scenario
        if sc.camera.type == "topdown":
            if getattr(self, "_renderer", None) is None or not isinstance(self._renderer, TopdownRenderer):
                self._renderer = TopdownRenderer(self.inner, sc.camera, sc.lighting.ambient)
            self.world = generate_world(*self._route_edges(net, sample_network(net, 0.5)), seed=seeds["world"])
            return
        lanes = sample_network(net, 0.5)
        left, right = self._route_edges(net, lanes)
        self.world = generate_world(
            left, right, seed=seeds["world"], lamp_spacing_m=sc.lighting.street_light_spacing_m,
            tunnels_m=sc.road.tunnels, tunnel_route=left, tunnel_half_width_m=sc.road.lane_width_m * 1.5 + 1.5,
        )
        ground = GroundMap(lanes, make_textures(seeds["world"]))
        self._renderer = DashcamRenderer(sc.camera, sc.lighting, ground, self.world)

    def _route_edges(self, net, lanes):
        """Sampled lanes of the outermost lane ids along the route (left and right)."""
        by_index = {lane.index: lane for lane in lanes}
        chain_l, chain_r = [], []
        index = self.route.index
        seen = set()
        while index is not None and index[:2] not in seen:
            seen.add(index[:2])
            n = len(net.graph[index[0]][index[1]])
            chain_l.append(by_index[(index[0], index[1], 0)])
            chain_r.append(by_index[(index[0], index[1], n - 1)])
            index = self.route.next_index(index)
        return chain_l, chain_r

    def _blur_times(self, t_end_us: int, sub_us: int) -> list[int]:
        """The APS's exposure samples for a step ending at t_end_us that fall between sub-frames
        (dashcam only: the top-down view draws highway-env's own state, not a given pose)."""
        if isinstance(self._renderer, TopdownRenderer):
            return []
        v = self.inner.vehicle
        image_speed = self._px_per_m * abs(float(v.speed)) + self._focal_px * abs(self._yaw_rate_rad_s)
        return [int(t) for t in self.rig.exposure_times(t_end_us, image_speed) if (t_end_us - t) % sub_us]

    def _poses(self) -> tuple:
        """(ego position, heading, other vehicles) now, to interpolate renders within a sub-step."""
        v = self.inner.vehicle
        return np.array(v.position), float(v.heading), [VehicleSnapshot.of(o) for o in self.inner.road.vehicles if o is not v]

    def _render_between(self, before: tuple, frac: float) -> np.ndarray:
        """A dashcam render at `frac` of the way from the `before` poses to the current ones."""
        pos0, head0, others0 = before
        v = self.inner.vehicle
        now = [o for o in self.inner.road.vehicles if o is not v]
        pos = pos0 + frac * (np.asarray(v.position) - pos0)
        head = head0 + frac * wrap_angle(v.heading - head0)
        others = [VehicleSnapshot(o0.position + frac * (np.asarray(o1.position) - o0.position),
                                  o0.heading + frac * wrap_angle(o1.heading - o0.heading), o0.LENGTH, o0.WIDTH, o0.albedo)
                  for o0, o1 in zip(others0, now)]
        return self._render_at(pos, head, others)

    def _render_at(self, position, heading: float, others) -> np.ndarray:
        """A dashcam render of the ego at `position`/`heading` among `others`."""
        inside = bool(self.world.tunnels) and in_tunnel(self.world, position)
        return self._renderer.render(position, heading, others, tunnel_inside=inside)

    def _render_frame(self) -> np.ndarray:
        v = self.inner.vehicle
        if isinstance(self._renderer, TopdownRenderer):
            return self._renderer.render()
        return self._render_at(v.position, v.heading, [o for o in self.inner.road.vehicles if o is not v])

    def _info(self, events: np.ndarray) -> dict:
        v = self.inner.vehicle
        s, r = self.route.update(v.position)
        lane = self.route.lane
        steer_rad = float(self._last_action[0]) * self.max_steer_rad if self.steps else 0.0
        expert = self.expert_action()
        info = {
            "steering_wheel_deg": float(wheel_deg_from_highway_rad(steer_rad, self.scenario.steering_ratio)),
            "expert_action": expert,
            "expert_steering_wheel_deg": float(
                wheel_deg_from_highway_rad(expert[0] * self.max_steer_rad, self.scenario.steering_ratio)),
            # the road's part of that label: the curvature feed-forward alone (within the steering range)
            "road_steering_wheel_deg": float(wheel_deg_from_highway_rad(
                float(np.clip(road_steering_rad(v, self.route, s), -self.max_steer_rad, self.max_steer_rad)),
                self.scenario.steering_ratio)),
            "lateral_offset_m": float(-r),  # ISO: + = left of the lane centre
            "heading_error_rad": float(-wrap_angle(v.heading - lane.heading_at(s))),
            "lane_width_m": float(lane.width_at(s)),
            "speed_kmh": float(kmh_from_mps(v.speed)),
            "on_road": bool(v.on_road),
            "crashed": bool(v.crashed),
            "distance_m": float(self.route.distance_m(s)),
            "t_s": self.t_us * 1e-6,
            "t_us": int(self.t_us),  # the step's end: its events are those stamped in (t_us − step, t_us]
            "condition": self.scenario.condition,
            "exposure_us": self.rig.exposure_us,
            "state": self._privileged_state(s),
        }
        if self.return_events:
            info["events"] = events
        return info

    def _privileged_state(self, s: float) -> np.ndarray:
        """[lateral offset m, heading error rad (both ISO, + = left), lane curvature 1/m at
        0, 15 and 30 m ahead (+ = left turn), speed / 30 m/s]: the SB3 state baseline's input."""
        v = self.inner.vehicle
        curv = [-lane_curvature(self.route, s, ahead) for ahead in (0.0, 15.0, 30.0)]
        return np.array([-self.route.r, -wrap_angle(course_rad(v) - self.route.heading_ahead(s, 0.0)), *curv,
                         v.speed / 30.0], np.float32)

    def topdown_image(self) -> np.ndarray:
        """highway-env's top-down view (RGB uint8), for videos."""
        if self._topdown_view is None:
            cam = self.scenario.camera
            self._topdown_view = TopdownRenderer(self.inner, cam.__class__(type="topdown", width=cam.width,
                                                                              height=cam.height, topdown_scaling=2.5), 1.0)
        self._topdown_view.render()
        return self._topdown_view.viewer.get_image()


def _image_motion_scales(cam) -> tuple[float, float]:
    """(px of image motion per metre driven at the fastest-moving ground pixel — a bottom
    corner — and px per radian of yaw, the focal length); for the exposure's blur samples."""
    if cam.type == "topdown":
        return cam.topdown_scaling, 0.0
    pin = PinholeCamera(cam)
    row, col = float(cam.height - 1), 0.0
    fwd, right, _ = pin.pixel_rays(np.array(row), np.array(col))
    step_m = 0.01
    u, v = pin.project(pin.to_camera(fwd - step_m, right, np.array(-cam.height_m)))
    return float(math.hypot(float(u) - col, float(v) - row) / step_m), pin.focal_px


def steering_wheel_to_action(wheel_deg: float, env: GefuDrivingEnv) -> float:
    """Steering-wheel degrees (ISO, + = left) → this env's normalised action."""
    return float(np.clip(highway_rad_from_wheel_deg(wheel_deg, env.scenario.steering_ratio) / env.max_steer_rad, -1, 1))


