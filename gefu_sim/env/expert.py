"""The privileged expert: curvature feed-forward plus lateral/heading feedback on the
ground-truth reference lane, and DART-style noise injection for imitation data.

Kinematic lateral-error dynamics (highway-env signs: e = r, + right; e_ψ = ψ − ψ_lane):
    ė = v·sin e_ψ,   ė_ψ = v·(κ − κ_lane)
Choosing κ = κ_lane − (ω²/v²)·e − (2ζω/v)·e_ψ places both error poles at −ζω ± …, i.e. a
critically damped return to the lane centre in ~1/ω seconds at any speed. highway-env's
kinematic model turns with ψ̇ = v·sin β/(L/2), β = atan(tan δ / 2), so δ = atan(2·tan β) with
sin β = κ·L/2 realises κ exactly.
"""

from __future__ import annotations

import math

import numpy as np

from gefu_sim.config import ConfigError
from gefu_sim.conventions import wrap_angle
from gefu_sim.env.route import ReferenceRoute

OMEGA_RAD_S = 1.6
ZETA = 0.9
MIN_SPEED_MPS = 3.0  # feedback gains are defined with at least this speed (stop-and-go)


def lane_curvature(route: ReferenceRoute, s: float, ahead_m: float, span_m: float = 2.0) -> float:
    """Signed curvature (1/m, + = turning right) of the reference lane around s + ahead_m."""
    h0 = route.heading_ahead(s, ahead_m)
    h1 = route.heading_ahead(s, ahead_m + span_m)
    return wrap_angle(h1 - h0) / span_m


def course_rad(vehicle) -> float:
    """Direction of the velocity (rad): heading plus the slip angle. In highway-env's
    kinematic model the slip is β = atan(tan δ / 2); the bicycle model has a lateral speed."""
    if hasattr(vehicle, "lateral_speed"):
        return vehicle.heading + math.atan2(float(vehicle.lateral_speed), max(float(vehicle.speed), 1e-3))
    return vehicle.heading + math.atan(0.5 * math.tan(float(vehicle.action.get("steering", 0.0))))


def expert_steering_rad(vehicle, route: ReferenceRoute, s: float, r: float, preview_s: float = 0.1) -> float:
    """Road-wheel angle (rad, highway-env sign) that keeps the reference lane's centre.
    The heading error is taken on the course (velocity direction), which is what the
    lateral-error dynamics integrate; the body heading differs by the slip angle."""
    v = max(float(vehicle.speed), MIN_SPEED_MPS)
    heading_error = wrap_angle(course_rad(vehicle) - route.heading_ahead(s, 0.0))
    kappa = lane_curvature(route, s, v * preview_s)
    kappa_cmd = kappa - (OMEGA_RAD_S**2 / v**2) * r - (2 * ZETA * OMEGA_RAD_S / v) * math.sin(heading_error)
    half_length = vehicle.LENGTH / 2
    beta = math.asin(float(np.clip(kappa_cmd * half_length, -0.99, 0.99)))
    return math.atan(2 * math.tan(beta))


class NoiseInjector:
    """DART-style perturbation: an Ornstein–Uhlenbeck offset added to the executed action
    while the recorded label stays the expert's correction. Units: normalised action."""

    def __init__(self, std: float, time_constant_s: float = 1.0, seed: int = 0) -> None:
        if std < 0 or time_constant_s <= 0:
            raise ConfigError(f"noise std must be >= 0 and time constant > 0, got {std}, {time_constant_s}")
        self.std = std
        self.tau = time_constant_s
        self.rng = np.random.default_rng(seed)
        self.state = 0.0

    def reset(self) -> None:
        self.state = 0.0

    def __call__(self, action: np.ndarray, dt_s: float) -> np.ndarray:
        if self.std == 0:
            return action
        a = math.exp(-dt_s / self.tau)
        self.state = a * self.state + self.std * math.sqrt(1 - a * a) * self.rng.standard_normal()
        return np.clip(action + self.state, -1.0, 1.0).astype(np.float32)
