"""Units and signs, converted in exactly one place each.

Steering: labels are steering-WHEEL angles in degrees, ISO 8855 sign (positive = counter-
clockwise = left turn), as DDD17's `steering_wheel_angle`. highway-env's steering is the road-
wheel angle in radians, positive to the driver's right. wheel = −road_wheel · ratio.
Lateral offsets and heading errors reported by gefu-sim are ISO too: positive = left.
"""

from __future__ import annotations

import math

import numpy as np

DEFAULT_STEERING_RATIO = 16.0

# Seeds: training recordings use RECORDING_SEED, RECORDING_SEED + 1, …; the open-loop test
# recordings (noise-free drives) TEST_RECORDING_SEED, …; closed-loop episodes start at
# EVALUATION_SEED, so they drive roads, traffic and sensor noise no model has seen.
RECORDING_SEED = 0
TEST_RECORDING_SEED = 50
EVALUATION_SEED = 100
# The SB3 baseline's stopping-rule check drives these roads: apart from every evaluation episode
# (a full study drives 100-129) and from its own training roads (seed + 1000·chunk + env).
SB3_CHECK_SEEDS = (10_000_123, 10_000_456)

# DART steering noise of the training recordings (std of the normalised action, 1 s time
# constant): 0.07 gives the expert a standard deviation of lateral position (SDLP) of ~0.26 m on
# `day`, a human's 0.2-0.3 m (README, "Sim recordings"); 0.15 gave 0.45 m.
DART_NOISE_STD = 0.07

MAX_EPISODE_S = 3600.0  # the longest episode an env accepts; the CLI checks --seconds against it


def wheel_deg_from_highway_rad(steering_rad, ratio: float = DEFAULT_STEERING_RATIO):
    """highway-env road-wheel angle (rad, + = right) → steering-wheel angle (deg, + = left)."""
    return -np.degrees(steering_rad) * ratio


def highway_rad_from_wheel_deg(wheel_deg, ratio: float = DEFAULT_STEERING_RATIO):
    """Steering-wheel angle (deg, + = left) → highway-env road-wheel angle (rad, + = right)."""
    return -np.radians(wheel_deg) / ratio


def kmh_from_mps(speed_mps: float) -> float:
    return speed_mps * 3.6


def mps_from_kmh(speed_kmh: float) -> float:
    return speed_kmh / 3.6


def wrap_angle(angle_rad: float) -> float:
    """Wrap to (−π, π]."""
    return math.atan2(math.sin(angle_rad), math.cos(angle_rad))

# The closed loop's env pool: 16 envs (in one process per core), driven as two halves of 8 that take
# turns, so a learned policy acts on batches of 8 — where a quick-profile ResNet-18 costs 1.7 ms
# per input against 6.5 ms at batch 1 (bf16 weights, one thread; gefu_sim/policies/gefu_model.py)
# — while the other half simulates. A quick study's 16 episodes per model are one round.
DEFAULT_ENVS = 16

# Steering range (highway-env road-wheel rad) per task: about 1.5× what its tightest curve needs;
# an action of ±1 is this angle.
STEERING_RANGE_RAD = {"country_road": 0.2, "racetrack": 0.45, "lane_keeping": 0.3}
