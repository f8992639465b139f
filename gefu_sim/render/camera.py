"""Pinhole dashcam geometry over a flat ground plane.

Frames: highway-env world (x, y) in metres with heading ψ; the car's forward vector is
f = (cos ψ, sin ψ) and its right vector r = (−sin ψ, cos ψ) (highway-env's +lateral is the
driver's right, and image-right is +r, matching its top-down view). Camera coordinates:
x right, y down, z forward, pitched down by `pitch_deg` about the x axis.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from gefu_sim.config import require


@dataclass(frozen=True)
class CameraConfig:
    """Camera type and intrinsics/extrinsics. 346×260 and 70° match a DAVIS346 (18.5 µm
    pixels, 6.4 mm wide array) behind a 4.5 mm lens."""

    type: str = "dashcam"  # dashcam | topdown
    width: int = 346
    height: int = 260
    hfov_deg: float = 70.0
    height_m: float = 1.3
    pitch_deg: float = 4.0  # downwards
    forward_m: float = 0.5  # camera ahead of the vehicle centre (behind the windshield)
    draw_distance_m: float = 100.0
    topdown_scaling: float = 3.0  # px per metre (topdown camera)

    def __post_init__(self) -> None:
        require(self.type in ("dashcam", "topdown"), "type", self.type, "dashcam or topdown")
        require(16 <= self.width <= 2048 and 16 <= self.height <= 2048, "width/height", (self.width, self.height),
                "in [16, 2048]")
        require(20 <= self.hfov_deg <= 150, "hfov_deg", self.hfov_deg, "in [20, 150]")
        require(0.3 <= self.height_m <= 5, "height_m", self.height_m, "in [0.3, 5] m")
        require(-10 <= self.pitch_deg <= 30, "pitch_deg", self.pitch_deg, "in [-10, 30]")
        require(20 <= self.draw_distance_m <= 300, "draw_distance_m", self.draw_distance_m, "in [20, 300] m")
        require(0.5 <= self.topdown_scaling <= 20, "topdown_scaling", self.topdown_scaling, "in [0.5, 20]")


class PinholeCamera:
    """Projection and per-pixel ground-plane intersection for one CameraConfig."""

    NEAR_M = 0.3

    def __init__(self, config: CameraConfig) -> None:
        self.config = config
        w, h = config.width, config.height
        self.focal_px = (w / 2) / math.tan(math.radians(config.hfov_deg) / 2)
        self.cx, self.cy = (w - 1) / 2, (h - 1) / 2
        self.pitch_rad = math.radians(config.pitch_deg)
        self.horizon_row = self.cy - self.focal_px * math.tan(self.pitch_rad)

    def pixel_rays(self, rows: np.ndarray, cols: np.ndarray):
        """Ground intersection of the rays through (rows, cols) (broadcast, float pixel
        coordinates). Returns (forward_m, right_m, distance_m), NaN above the horizon."""
        c, s = math.cos(self.pitch_rad), math.sin(self.pitch_rad)
        xn = (cols - self.cx) / self.focal_px
        yn = (rows - self.cy) / self.focal_px
        down = yn * c + s  # downward component of the ray per unit z
        with np.errstate(divide="ignore", invalid="ignore"):
            t = np.where(down > 1e-6, self.config.height_m / down, np.nan)
        forward = t * (c - yn * s)
        right = t * xn
        dist = t * np.sqrt(1 + xn**2 + yn**2)
        return tuple(np.array(a) for a in np.broadcast_arrays(forward, right, dist))

    def to_camera(self, forward: np.ndarray, right: np.ndarray, up: np.ndarray):
        """Car-frame offsets from the camera (m) → camera coordinates (x, y, z)."""
        c, s = math.cos(self.pitch_rad), math.sin(self.pitch_rad)
        return right, -(c * up + s * forward), c * forward - s * up

    def project(self, xyz_cam: tuple[np.ndarray, np.ndarray, np.ndarray]):
        """Camera coordinates → pixel (u, v); z must be > 0."""
        x, y, z = xyz_cam
        return self.cx + self.focal_px * x / z, self.cy + self.focal_px * y / z


def car_frame(points_xy: np.ndarray, origin_xy: np.ndarray, heading_rad: float):
    """World points (..., 2) → (forward, right) offsets from origin in the car's frame."""
    d = points_xy - origin_xy
    c, s = math.cos(heading_rad), math.sin(heading_rad)
    return d[..., 0] * c + d[..., 1] * s, -d[..., 0] * s + d[..., 1] * c
