"""Scenario specs: one closed-loop condition each, loaded from envs/<name>.toml.

A scenario names the task and road seed, the speed profile, traffic, lighting, camera,
DVS and APS settings and the episode length. Every table is a frozen dataclass that
rejects unknown keys; errors name the file, the key and the allowed range.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from gefu_sim.config import ConfigError, from_table, load_toml, require
from gefu_sim.paths import shown_path, spec_names, spec_path
from gefu_sim.render.camera import CameraConfig
from gefu_sim.render.lighting import LightingConfig
from gefu_sim.sensors.aps import APSConfig
from gefu_sim.sensors.dvs_config import DVSConfig

TASKS = ("country_road", "racetrack", "lane_keeping")


@dataclass(frozen=True)
class SpeedProfile:
    """Ego speed over time. constant; stop_and_go (cruise, brake to a full stop, stand,
    pull away, repeat); accelerate_brake (ramps between low_kmh and speed_kmh)."""

    profile: str = "constant"
    speed_kmh: float = 70.0
    low_kmh: float = 30.0  # accelerate_brake: lower speed
    cruise_s: float = 8.0  # stop_and_go: time at speed between stops
    stop_s: float = 5.0  # stop_and_go: standstill duration
    accel_mps2: float = 2.0  # magnitude of braking and acceleration

    def __post_init__(self) -> None:
        require(self.profile in ("constant", "stop_and_go", "accelerate_brake"), "profile", self.profile,
                "one of constant, stop_and_go, accelerate_brake")
        require(0 < self.speed_kmh <= 200, "speed_kmh", self.speed_kmh, "in (0, 200]")
        require(self.profile != "accelerate_brake" or 0 <= self.low_kmh < self.speed_kmh, "low_kmh", self.low_kmh,
                "in [0, speed_kmh) for accelerate_brake")
        require(self.cruise_s > 0, "cruise_s", self.cruise_s, "> 0")
        require(self.stop_s >= 0, "stop_s", self.stop_s, ">= 0")
        require(0 < self.accel_mps2 <= 10, "accel_mps2", self.accel_mps2, "in (0, 10]")

    def speed_mps(self, t_s: float) -> float:
        """Target ego speed at time t_s (s since the episode start), m/s."""
        v = self.speed_kmh / 3.6
        a = self.accel_mps2
        if self.profile == "constant":
            return v
        if self.profile == "stop_and_go":
            ramp = v / a
            phases = (self.cruise_s, ramp, self.stop_s, ramp)
            t = t_s % sum(phases)
            if t < phases[0]:
                return v
            t -= phases[0]
            if t < ramp:
                return v - a * t
            t -= ramp
            if t < self.stop_s:
                return 0.0
            return min(v, a * (t - self.stop_s))
        low = self.low_kmh / 3.6
        ramp = (v - low) / a
        t = t_s % (2 * ramp)
        return v - a * t if t < ramp else low + a * (t - ramp)

    @property
    def max_speed_mps(self) -> float:
        return self.speed_kmh / 3.6


@dataclass(frozen=True)
class TrafficConfig:
    """Other vehicles (IDM, highway-env), in the lane beside the ego's."""

    vehicles: int = 3
    speed_kmh_min: float = 40.0
    speed_kmh_max: float = 110.0

    def __post_init__(self) -> None:
        require(0 <= self.vehicles <= 30, "vehicles", self.vehicles, "an integer in [0, 30]")
        require(0 < self.speed_kmh_min <= self.speed_kmh_max, "speed_kmh_min", self.speed_kmh_min,
                "> 0 and <= speed_kmh_max")


@dataclass(frozen=True)
class RoadConfig:
    """Road generation (country_road) and features along the route (metres from its start)."""

    seed: int = 0
    lane_width_m: float = 3.5
    tunnels: tuple = ()  # ((start_m, length_m), ...)
    max_lateral_accel_mps2: float = 2.5  # curve radii span v²/a_lat to 2.5× that, v the design speed
    # the speed the road is laid out for (curve radii, straight and transition lengths); 0: the
    # speed profile's top speed. A speed sweep fixes it, so every value drives the same road.
    design_speed_kmh: float = 0.0

    def __post_init__(self) -> None:
        require(isinstance(self.seed, int) and self.seed >= 0, "seed", self.seed, "an integer >= 0")
        require(self.design_speed_kmh == 0 or 10 <= self.design_speed_kmh <= 250, "design_speed_kmh",
                self.design_speed_kmh, "0 (the top speed) or in [10, 250] km/h")
        require(2.5 <= self.lane_width_m <= 6.0, "lane_width_m", self.lane_width_m, "in [2.5, 6]")
        require(0.5 <= self.max_lateral_accel_mps2 <= 8, "max_lateral_accel_mps2", self.max_lateral_accel_mps2, "in [0.5, 8]")
        for t in self.tunnels:
            require(len(t) == 2 and t[0] >= 0 and t[1] > 0, "tunnels", self.tunnels, "a list of [start_m, length_m] pairs")


@dataclass(frozen=True)
class Scenario:
    """One closed-loop condition. `condition` labels recordings and reports."""

    name: str
    description: str
    task: str = "country_road"
    episode_s: float = 60.0
    sim_hz: int = 100
    policy_hz: int = 20
    steering_ratio: float = 16.0
    speed: SpeedProfile = field(default_factory=SpeedProfile)
    traffic: TrafficConfig = field(default_factory=TrafficConfig)
    road: RoadConfig = field(default_factory=RoadConfig)
    lighting: LightingConfig = field(default_factory=LightingConfig)
    camera: CameraConfig = field(default_factory=CameraConfig)
    dvs: DVSConfig = field(default_factory=lambda: DVSConfig.preset("davis346"))
    aps: APSConfig = field(default_factory=APSConfig)
    source: str = "<built in>"

    def __post_init__(self) -> None:
        require(self.task in TASKS, "task", self.task, f"one of {', '.join(TASKS)}")
        require(0 < self.episode_s <= 3600, "episode_s", self.episode_s, "in (0, 3600]")
        require(isinstance(self.sim_hz, int) and isinstance(self.policy_hz, int) and 0 < self.policy_hz <= self.sim_hz
                and self.sim_hz % self.policy_hz == 0, "policy_hz", self.policy_hz, "a divisor of sim_hz")
        require(5 <= self.steering_ratio <= 30, "steering_ratio", self.steering_ratio, "in [5, 30]")
        require((self.aps.width, self.aps.height) == (self.camera.width, self.camera.height), "aps.width/height",
                (self.aps.width, self.aps.height), "equal to the camera's resolution")

    @property
    def substeps(self) -> int:
        return self.sim_hz // self.policy_hz

    @property
    def condition(self) -> str:
        return self.name

    @property
    def max_steps(self) -> int:
        return math.ceil(self.episode_s * self.policy_hz)


def parse_scenario(data: dict[str, Any], source: str) -> Scenario:
    data = dict(data)
    camera = from_table(CameraConfig, data.pop("camera", {}), f"{source}: [camera]")
    aps_table = {"width": camera.width, "height": camera.height, **data.pop("aps", {})}
    try:
        dvs = DVSConfig.from_mapping(data.pop("dvs", {}), f"{source}: [dvs]")
    except ValueError as exc:
        raise ConfigError(str(exc) if str(exc).startswith(source) else f"{source}: [dvs] {exc}") from None
    sub = {
        "speed": from_table(SpeedProfile, data.pop("speed", {}), f"{source}: [speed]"),
        "traffic": from_table(TrafficConfig, data.pop("traffic", {}), f"{source}: [traffic]"),
        "road": from_table(RoadConfig, data.pop("road", {}), f"{source}: [road]"),
        "lighting": LightingConfig.from_table(data.pop("lighting", {}), f"{source}: [lighting]"),
        "camera": camera,
        "dvs": dvs,
        "aps": from_table(APSConfig, aps_table, f"{source}: [aps]"),
    }
    if "name" not in data or "description" not in data:
        raise ConfigError(f"{source}: needs top-level keys name and description")
    clash = sorted(set(data) & (set(sub) | {"source"}))
    if clash:
        raise ConfigError(f"{source}: {', '.join(clash)} must be tables ([{clash[0]}]), not top-level values")
    return from_table(Scenario, {**data, **sub, "source": source}, source)


def scenario_names() -> list[str]:
    return spec_names("envs")


def load_scenario(name_or_path: str | Path | Scenario) -> Scenario:
    """A Scenario from a name (./envs/NAME.toml, else the packaged one, e.g. "night") or a .toml path."""
    if isinstance(name_or_path, Scenario):
        return name_or_path
    path = spec_path("envs", name_or_path)
    return parse_scenario(load_toml(path), shown_path(path))
