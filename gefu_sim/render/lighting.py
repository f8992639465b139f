"""Lighting: ambient light, sky, headlights, street lights, tunnels, fog and a low sun.

Units: irradiance factor on a white Lambertian surface, 1.0 = direct summer sun; a surface
of albedo a under illuminance factor E has radiance a·E in the renderer's linear units.
Night scenes come out ~1000× below day (README, "Conditions").
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from typing import Any

from gefu_sim.config import ConfigError, from_table, require


@dataclass(frozen=True)
class LightingConfig:
    ambient: float = 1.0  # sun + sky on the ground
    sky: float = 1.2  # sky radiance at the horizon
    sky_zenith_ratio: float = 0.6  # zenith / horizon sky radiance
    headlights: bool = False
    headlight_intensity: float = 3.0  # E = I·cos(incidence)·lobe / d²  (d in m)
    headlight_spread_deg: float = 18.0  # horizontal Gaussian half-width of the low beam
    street_light_spacing_m: float = 0.0  # 0: none
    street_light_intensity: float = 0.2  # E below a lamp = I / height²
    street_light_height_m: float = 8.0
    tunnel_light: float = 0.01  # illuminance factor inside tunnels
    fog_visibility_m: float = 0.0  # meteorological visibility; 0 = clear air
    sun_intensity: float = 0.0  # radiance of the visible sun disc; 0 = not in view
    sun_azimuth_deg: float = 0.0  # world azimuth (highway-env heading convention)
    sun_elevation_deg: float = 3.0
    glare_radius_px: float = 25.0  # veiling-glare halo scale in the image

    def __post_init__(self) -> None:
        for key in ("ambient", "sky", "headlight_intensity", "street_light_intensity", "tunnel_light", "sun_intensity"):
            require(getattr(self, key) >= 0, key, getattr(self, key), ">= 0")
        require(0 < self.sky_zenith_ratio <= 2, "sky_zenith_ratio", self.sky_zenith_ratio, "in (0, 2]")
        require(self.street_light_spacing_m == 0 or self.street_light_spacing_m >= 10, "street_light_spacing_m",
                self.street_light_spacing_m, "0 or >= 10 m")
        require(3 <= self.street_light_height_m <= 20, "street_light_height_m", self.street_light_height_m, "in [3, 20]")
        require(self.fog_visibility_m == 0 or self.fog_visibility_m >= 5, "fog_visibility_m", self.fog_visibility_m,
                "0 (clear) or >= 5 m")
        require(1 <= self.headlight_spread_deg <= 60, "headlight_spread_deg", self.headlight_spread_deg, "in [1, 60]")
        require(-5 <= self.sun_elevation_deg <= 60, "sun_elevation_deg", self.sun_elevation_deg, "in [-5, 60]")
        require(1 <= self.glare_radius_px <= 500, "glare_radius_px", self.glare_radius_px, "in [1, 500]")

    @classmethod
    def from_table(cls, table: dict[str, Any], where: str) -> LightingConfig:
        table = dict(table)
        name = table.pop("preset", "day")
        if name not in LIGHTING_PRESETS:
            raise ConfigError(f"{where}: preset = {name!r} is unknown; choose one of {', '.join(LIGHTING_PRESETS)}")
        base = dataclasses.asdict(LIGHTING_PRESETS[name])
        base.update(table)
        return from_table(cls, base, where)

    @property
    def visibility_m(self) -> float:
        """Visibility used for the aerial perspective (clear air: 8 km)."""
        return self.fog_visibility_m or 8000.0

    @property
    def airlight(self) -> float:
        """Radiance of the air/fog veil at infinity (the horizon sky)."""
        return self.sky


LIGHTING_PRESETS: dict[str, LightingConfig] = {
    "day": LightingConfig(),
    "dusk": LightingConfig(ambient=0.03, sky=0.08, sky_zenith_ratio=0.4, headlights=True),
    # Moonless night: street lamps every 40 m and the low beam give ~1e-3 of day on the road.
    "night": LightingConfig(ambient=2e-5, sky=1e-5, sky_zenith_ratio=0.5, headlights=True,
                            street_light_spacing_m=40.0, street_light_intensity=0.2),
    "tunnel": LightingConfig(headlights=True, tunnel_light=0.01),
    "glare": LightingConfig(ambient=0.8, sky=1.5, sun_intensity=400.0, sun_elevation_deg=2.0),
    "fog": LightingConfig(ambient=0.5, sky=0.6, sky_zenith_ratio=1.0, fog_visibility_m=60.0, headlights=True),
}
