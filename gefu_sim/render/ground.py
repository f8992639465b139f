"""The textured ground plane: a world-aligned albedo map around the car, with mipmaps.

The map (res_m per pixel, rows = world y, cols = world x) is redrawn only when the car has
moved `recentre_m` from its centre; its origin snaps to the pixel grid and the textures
are world-periodic tiles, so the same world point always gets the same texel: the texture
is stable under motion. Sampling picks a mip level per image row from the pixel's lateral
footprint and supersamples along depth (anisotropic filtering), so distant texture does
not alias into spurious DVS events.

Albedo is drawn as uint8 code = 255·√albedo (finer steps in the dark asphalt, antialiased
markings) and kept as linear float32 for sampling.
"""

from __future__ import annotations

import cv2
import numpy as np
from highway_env.road.lane import LineType

from gefu_sim.render.road_geometry import SampledLane

STRIPE_SPACING_M, STRIPE_LENGTH_M = 4.33, 3.0  # highway-env's LaneGraphics values
MARKING_ALBEDO = 0.6


def albedo_code(albedo: np.ndarray | float) -> np.ndarray:
    return np.clip(np.rint(255.0 * np.sqrt(np.clip(albedo, 0, 1))), 0, 255).astype(np.uint8)


def periodic_noise(size: int, beta: float, rng: np.random.Generator, min_period_px: float = 2.0) -> np.ndarray:
    """Seamless (periodic) zero-mean unit-std noise with a 1/f^beta amplitude spectrum."""
    fy = np.fft.fftfreq(size)[:, None]
    fx = np.fft.rfftfreq(size)[None, :]
    f = np.sqrt(fx**2 + fy**2)
    amp = np.where(f > 0, np.maximum(f, 1.0 / size) ** -beta, 0.0) * (f < 1.0 / min_period_px)
    phase = rng.uniform(0, 2 * np.pi, amp.shape)
    img = np.fft.irfft2(amp * np.exp(1j * phase), s=(size, size))
    return ((img - img.mean()) / img.std()).astype(np.float32)


def make_textures(seed: int, tile_px: int = 512) -> dict[str, np.ndarray]:
    """Asphalt and verge albedo tiles (uint8 codes), seeded and world-periodic."""
    rng = np.random.default_rng(seed)
    # Contrast of a few per cent (asphalt grain, patches; grass): visible texture and optical
    # flow, but most of it below the DVS threshold, as on real roads.
    asphalt = 0.09 + 0.004 * periodic_noise(tile_px, 0.3, rng) + 0.008 * periodic_noise(tile_px, 1.6, rng)
    verge = 0.13 + 0.025 * periodic_noise(tile_px, 1.4, rng) + 0.008 * periodic_noise(tile_px, 0.5, rng)
    return {"asphalt": albedo_code(asphalt), "verge": albedo_code(verge)}


class GroundMap:
    """World-aligned albedo map with a mip pyramid, redrawn around the car as it moves."""

    def __init__(
        self,
        lanes: list[SampledLane],
        textures: dict[str, np.ndarray],
        res_m: float = 0.1,
        half_size_m: float = 120.0,
        recentre_m: float = 20.0,
    ) -> None:
        self.lanes = lanes
        self.textures = textures
        self.res_m = res_m
        self.size_px = int(round(2 * half_size_m / res_m))
        self.half_size_m = half_size_m
        self.recentre_m = recentre_m
        self.origin = None  # world (x, y) of pixel (0, 0)'s centre
        self.centre = None
        self.pyramid: list[np.ndarray] = []
        self.redraws = 0

    def ensure(self, centre_xy: np.ndarray) -> None:
        if self.centre is None or np.max(np.abs(centre_xy - self.centre)) > self.recentre_m:
            self._draw(centre_xy)

    def to_pixels(self, world_x: np.ndarray, world_y: np.ndarray):
        inv = 1.0 / self.res_m
        return (world_x - self.origin[0]) * inv, (world_y - self.origin[1]) * inv

    def _draw(self, centre_xy: np.ndarray) -> None:
        res, n = self.res_m, self.size_px
        ij0 = np.floor((np.asarray(centre_xy) - self.half_size_m) / res).astype(np.int64)
        self.origin = ij0 * res
        self.centre = np.asarray(centre_xy, dtype=np.float64).copy()
        albedo = _tiled(self.textures["verge"], ij0, n)
        road = np.zeros((n, n), np.uint8)
        marks_solid, marks_dash = [], []
        for lane in self.lanes:
            for run in _runs_inside(lane.centre, self.origin, n * res, margin_m=10.0):
                left, right = self._px(lane.left[run]), self._px(lane.right[run])
                cv2.fillPoly(road, [np.concatenate([left, right[::-1]])], 255, lineType=cv2.LINE_8, shift=4)
                for side, edge in ((0, left), (1, right)):
                    kind = lane.line_types[side]
                    if kind in (LineType.CONTINUOUS, LineType.CONTINUOUS_LINE):
                        marks_solid.append(edge)
                    elif kind == LineType.STRIPED:
                        marks_dash.extend(_dashes(edge, lane.s[run]))
        cv2.copyTo(_tiled(self.textures["asphalt"], ij0, n), road, albedo)
        thickness = max(1, int(round(0.15 / res)))
        code = int(albedo_code(MARKING_ALBEDO))
        if marks_solid:
            cv2.polylines(albedo, marks_solid, False, code, thickness, cv2.LINE_AA, shift=4)
        if marks_dash:
            cv2.polylines(albedo, marks_dash, False, code, thickness, cv2.LINE_AA, shift=4)
        # Linear albedo as float32 for sampling: remap costs the same as on uint8 and the
        # per-frame decoding disappears.
        linear = albedo.astype(np.float32)
        linear = cv2.multiply(linear, linear, scale=1.0 / 255.0**2)
        self.pyramid = [linear]
        while min(self.pyramid[-1].shape) > 64:
            self.pyramid.append(cv2.pyrDown(self.pyramid[-1]))
        self.redraws += 1

    def _px(self, xy: np.ndarray) -> np.ndarray:
        """World points → int32 pixel coordinates with 4 fractional bits (cv2 shift=4)."""
        return np.rint((xy - self.origin) / self.res_m * 16).astype(np.int32)

    def sample(self, mx: np.ndarray, my: np.ndarray, level: int) -> np.ndarray:
        """Bilinear albedo at level-0 pixel coordinates (float32 arrays) from mip `level`."""
        level = min(level, len(self.pyramid) - 1)
        scale = np.float32(0.5**level)
        img = self.pyramid[level]
        if level:
            mx = (mx + np.float32(0.5)) * scale - np.float32(0.5)
            my = (my + np.float32(0.5)) * scale - np.float32(0.5)
        return cv2.remap(img, mx, my, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)


def _tiled(tile: np.ndarray, ij0: np.ndarray, n: int) -> np.ndarray:
    """An n×n window of the infinite periodic tiling whose pixel (0, 0) is world pixel ij0."""
    t = tile.shape[0]
    ox, oy = int(ij0[0] % t), int(ij0[1] % t)
    reps = n // t + 2
    big = np.tile(tile, (reps, reps))
    return np.ascontiguousarray(big[oy : oy + n, ox : ox + n])


def _runs_inside(points: np.ndarray, origin: np.ndarray, extent_m: float, margin_m: float) -> list[slice]:
    inside = np.all((points >= origin - margin_m) & (points <= origin + extent_m + margin_m), axis=1)
    if not inside.any():
        return []
    edges = np.flatnonzero(np.diff(np.concatenate([[0], inside.astype(np.int8), [0]])))
    return [slice(a, b) for a, b in zip(edges[::2], edges[1::2]) if b - a >= 2]


def _dashes(edge_px: np.ndarray, s_m: np.ndarray) -> list[np.ndarray]:
    on = (s_m % STRIPE_SPACING_M) < STRIPE_LENGTH_M
    edges = np.flatnonzero(np.diff(np.concatenate([[0], on.astype(np.int8), [0]])))
    return [edge_px[a:b] for a, b in zip(edges[::2], edges[1::2]) if b - a >= 2]
