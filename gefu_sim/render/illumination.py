"""Illuminance that is static in the world: ambient light, tunnel lighting and street lamps.

One formula, two ways to read it: `at(xy)` evaluates it at points (the light on a box, the far
ground) and `raster(ij0, shape)` fills world-aligned texels (texel (i, j) is the world point
(i, j)·res_m) for the ground's light map. Headlights move with the car and are not included.
"""

from __future__ import annotations

import cv2
import numpy as np

from gefu_sim.render import kernels
from gefu_sim.render.lighting import LightingConfig
from gefu_sim.render.world import WorldContent

LAMP_REACH_M = 40.0  # a lamp lights the square of ±40 m around its foot


class WorldIllumination:
    """E(x, y) = ambient, or tunnel_light inside a tunnel, plus Σ lamps I·h / d³ (d: distance
    from the lamp head at height h) over the lamps within LAMP_REACH_M per axis."""

    def __init__(self, lighting: LightingConfig, world: WorldContent) -> None:
        self.lighting = lighting
        self.lamps = np.asarray(world.lamps, dtype=np.float64).reshape(-1, 2)
        self.tunnel_polygons = []
        for t in world.tunnels:
            side = t.half_width_m * np.stack([np.sin(t.heading), -np.cos(t.heading)], 1)
            self.tunnel_polygons.append(np.concatenate([t.centre + side, (t.centre - side)[::-1]]))
        self._polygons = np.concatenate(self.tunnel_polygons) if self.tunnel_polygons else np.zeros((0, 2))
        self._polygon_starts = np.cumsum([0] + [len(p) for p in self.tunnel_polygons]).astype(np.int64)

    @property
    def uniform(self) -> bool:
        """True when E is the ambient light everywhere."""
        return len(self.lamps) == 0 and not self.tunnel_polygons

    def at(self, xy: np.ndarray) -> np.ndarray:
        """E at world points (..., 2)."""
        xy = np.asarray(xy, dtype=np.float64)
        flat = np.ascontiguousarray(xy.reshape(-1, 2))
        if self.uniform:
            return np.full(xy.shape[:-1], self.lighting.ambient)
        lt = self.lighting
        e = kernels.illuminance(flat, float(lt.ambient), float(lt.tunnel_light), self._polygons, self._polygon_starts,
                                self.lamps, LAMP_REACH_M, float(lt.street_light_height_m), float(lt.street_light_intensity))
        return e.reshape(xy.shape[:-1])

    def raster(self, ij0: np.ndarray, shape: tuple[int, int], res_m: float) -> np.ndarray:
        """E (float32 h×w) at world texels ij0 + (col, row), i.e. world points (ij0 + (c, r))·res_m."""
        lt = self.lighting
        h, w = shape
        e = np.full(shape, lt.ambient, np.float64)
        origin = np.asarray(ij0, dtype=np.float64) * res_m
        if self.tunnel_polygons:
            mask = np.zeros(shape, np.uint8)
            for poly in self.tunnel_polygons:
                cv2.fillPoly(mask, [np.rint((poly - origin) / res_m * 16).astype(np.int32)], 1, shift=4)
            e[mask > 0] = lt.tunnel_light
        lamps = self.lamps
        if len(lamps):
            lo, hi = origin - LAMP_REACH_M, origin + np.array([w, h]) * res_m + LAMP_REACH_M
            hh = lt.street_light_height_m
            for lx, ly in lamps[np.all((lamps >= lo) & (lamps <= hi), axis=1)]:
                c0, c1 = _span(lx, int(ij0[0]), w, res_m)
                r0, r1 = _span(ly, int(ij0[1]), h, res_m)
                if c1 <= c0 or r1 <= r0:
                    continue
                xs = (np.arange(c0, c1) + ij0[0]) * res_m - lx
                ys = (np.arange(r0, r1) + ij0[1]) * res_m - ly
                e[r0:r1, c0:c1] += self._lamp(ys[:, None] ** 2 + xs[None, :] ** 2 + hh * hh)
        return e.astype(np.float32)

    def _lamp(self, d2: np.ndarray) -> np.ndarray:
        h = self.lighting.street_light_height_m
        return self.lighting.street_light_intensity * h**3 / d2**1.5 / (h * h)


def _span(lamp_m: float, first_texel: int, n: int, res_m: float) -> tuple[int, int]:
    """Local index range [a, b) of the texels within LAMP_REACH_M of a lamp coordinate."""
    a = int(np.ceil((lamp_m - LAMP_REACH_M) / res_m - 1e-9)) - first_texel
    b = int(np.floor((lamp_m + LAMP_REACH_M) / res_m + 1e-9)) + 1 - first_texel
    return max(a, 0), min(b, n)
