"""The textured ground plane: a world-aligned albedo mip pyramid around the car.

Texel (i, j) of level 0 is the world point (i, j)·res_m (columns = world x, rows = world y);
level L holds the pyrDown of level L − 1, so its texel (i, j) is centred on world texel
(2^L·i + (2^L − 1)/2, …). Textures are world-periodic tiles and lanes are drawn in world
coordinates, so every texel of every level is a function of the world alone: the texture is
stable under motion, and so is its mip filtering.

The levels cover a window of 256 m around the car (`WorldRaster`; level 0, read only near the
car, a smaller one); when the car has moved `recentre_m` the windows scroll by whole blocks of
64 texels (one level-6 texel): what they still cover is copied across and only the newly
exposed strips are drawn, with a margin wide enough that a strip's pyramid equals the whole
map's.

Albedo is drawn as uint8 code = 255·√albedo (finer steps in the dark asphalt, antialiased
markings) and kept as linear float32 for sampling.
"""

from __future__ import annotations

import math
from collections.abc import Callable

import cv2
import numpy as np
from highway_env.road.lane import LineType

from gefu_sim.render.road_geometry import SampledLane

STRIPE_SPACING_M, STRIPE_LENGTH_M = 4.33, 3.0  # highway-env's LaneGraphics values
MARKING_ALBEDO = 0.6
GROUND_LEVELS = 7  # mip levels 0..6: a level-6 texel is 6.4 m, the footprint of a pixel ~100 m away
# Linear albedo of each uint8 code (code / 255)², as float32 computed as cv2.multiply did it.
_LINEAR_ALBEDO = cv2.multiply(np.arange(256, dtype=np.float32), np.arange(256, dtype=np.float32), scale=1.0 / 255.0**2)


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


class WorldRaster:
    """A world-aligned raster of size_px × size_px texels (res_m each) around a moving point,
    with a mip pyramid of `levels` levels of which those in `keep` are stored.

    `draw(ij0, (h, w))` returns the level-0 float32 texels of the world rectangle whose first
    texel is world texel ij0 = (x index, y index). The window starts at world texel
    `origin_px` (a multiple of `quantum_px`): `levels[L][j, i]` is world texel
    (origin_px / 2^L + (i, j)) of level L. When the window moves, what it still covers is
    copied across (into a second set of buffers, swapped in) and only the newly exposed strips
    are drawn, each with `margin_px` extra texels around it of which only the inside is kept,
    so pyrDown's border handling never reaches a kept texel: every texel equals the pyramid
    of the infinite world, whatever the path that brought the window there.
    """

    def __init__(self, size_px: int, res_m: float, draw: Callable[[np.ndarray, tuple[int, int]], np.ndarray],
                 levels: int = 1, keep: tuple[int, ...] | None = None, quantum_px: int = 1, margin_px: int = 0,
                 recentre_m: float = 20.0) -> None:
        block = 2 ** (levels - 1)
        assert size_px % quantum_px == 0 and quantum_px % block == 0 and margin_px % block == 0 and size_px % block == 0
        self.size_px, self.res_m, self.draw, self.n_levels = size_px, res_m, draw, levels
        self.quantum_px, self.margin_px, self.recentre_m = quantum_px, margin_px, recentre_m
        keep = tuple(range(levels)) if keep is None else tuple(keep)
        self.levels = {k: np.zeros((size_px >> k, size_px >> k), np.float32) for k in keep}
        self._spare: dict[int, np.ndarray] | None = None
        self.origin_px: np.ndarray | None = None
        self.centre: tuple[float, float] | None = None
        self.updates = 0

    def ensure(self, centre_xy) -> bool:
        """Move the window if centre_xy (world m) is more than recentre_m from its centre."""
        c = self.centre
        if c is not None and abs(centre_xy[0] - c[0]) <= self.recentre_m and abs(centre_xy[1] - c[1]) <= self.recentre_m:
            return False
        self.move(centre_xy)
        return True

    def move(self, centre_xy, full: bool = False) -> None:
        """Centre the window on centre_xy, drawing what it did not cover (all of it if full)."""
        n, q = self.size_px, self.quantum_px
        centre_xy = np.asarray(centre_xy, dtype=np.float64)
        new = q * np.round((centre_xy / self.res_m - n / 2) / q).astype(np.int64)
        old = self.origin_px
        if full or old is None or np.any(np.abs(new - old) >= n):
            self.origin_px = new
            self._fill(new, (n, n))
        else:
            dx, dy = (int(d) for d in new - old)
            if self._spare is None:
                self._spare = {k: np.empty_like(level) for k, level in self.levels.items()}
            for k, src in self.levels.items():
                dst, sx, sy, m = self._spare[k], dx >> k, dy >> k, src.shape[0]
                dst[max(0, -sy) : m - max(0, sy), max(0, -sx) : m - max(0, sx)] = \
                    src[max(0, sy) : m - max(0, -sy), max(0, sx) : m - max(0, -sx)]
            self.levels, self._spare = self._spare, self.levels
            self.origin_px = new
            if dx:  # newly exposed columns, over the new window's rows
                x0 = int(old[0]) + n if dx > 0 else int(new[0])
                self._fill(np.array([x0, new[1]]), (n, abs(dx)))
            if dy:  # newly exposed rows, over the new window's columns but those just drawn
                y0 = int(old[1]) + n if dy > 0 else int(new[1])
                x0 = int(new[0]) if dx >= 0 else int(new[0]) - dx
                self._fill(np.array([x0, y0]), (abs(dy), n - abs(dx)))
        self.centre = (float(centre_xy[0]), float(centre_xy[1]))
        self.updates += 1

    def _fill(self, ij0: np.ndarray, shape: tuple[int, int]) -> None:
        """Draw the world rectangle of `shape` (h, w) from world texel ij0 into the window."""
        h, w = shape
        if h <= 0 or w <= 0:
            return
        m = self.margin_px
        level = self.draw(np.asarray(ij0, dtype=np.int64) - m, (h + 2 * m, w + 2 * m))
        col, row = (int(v) for v in np.asarray(ij0) - self.origin_px)
        for k in range(max(self.levels) + 1):
            if k:
                level = cv2.pyrDown(level)
            if k in self.levels:
                mk = m >> k
                self.levels[k][row >> k : (row + h) >> k, col >> k : (col + w) >> k] = \
                    level[mk : mk + (h >> k), mk : mk + (w >> k)]


class GroundMap:
    """The ground's linear albedo around the car, drawn from the lanes (road surface, markings
    per `line_types`) and the asphalt and verge textures: GROUND_LEVELS mip levels over
    ±half_size_m, and level 0 (the bulkiest, read only near the car) over the smaller window
    a renderer asks for with `plan()`."""

    def __init__(
        self,
        lanes: list[SampledLane],
        textures: dict[str, np.ndarray],
        res_m: float = 0.1,
        half_size_m: float = 128.0,
        recentre_m: float = 20.0,
    ) -> None:
        self.lanes = lanes
        self.textures = textures
        self.res_m = res_m
        self._block = 2 ** (GROUND_LEVELS - 1)
        self.size_px = self._window_px(half_size_m)
        self.half_size_m = self.size_px * res_m / 2
        self.recentre_m = recentre_m
        self._fine_px = self.size_px
        self._rasters: list[WorldRaster] | None = None
        self._lane_boxes = [(lane.centre.min(0), lane.centre.max(0)) for lane in lanes]

    def _window_px(self, half_size_m: float) -> int:
        return int(math.ceil(2 * half_size_m / self.res_m / self._block)) * self._block

    def plan(self, level0_reach_m: float) -> None:
        """Keep level 0 only as far as samplers read it: level0_reach_m from the point passed
        to ensure(), which may itself be recentre_m (per axis) from the window's centre."""
        fine = self._window_px(level0_reach_m + self.recentre_m + self._block * self.res_m)
        self._fine_px, self._rasters = min(fine, self.size_px), None

    @property
    def rasters(self) -> list[WorldRaster]:
        if self._rasters is None:
            block, res, full = self._block, self.res_m, self._fine_px == self.size_px
            # Two level-6 texels of margin: pyrDown's 5-tap kernel reaches two texels per level.
            coarse = WorldRaster(self.size_px, res, self._albedo, levels=GROUND_LEVELS,
                                 keep=tuple(range(0 if full else 1, GROUND_LEVELS)), quantum_px=block, margin_px=2 * block,
                                 recentre_m=self.recentre_m)
            self._rasters = [coarse]
            if not full:
                # A few texels of margin: a marking segment cut by a region's edge is antialiased differently.
                self._rasters.append(WorldRaster(self._fine_px, res, self._albedo, keep=(0,), quantum_px=block,
                                                 margin_px=16, recentre_m=self.recentre_m))
        return self._rasters

    def level(self, k: int) -> tuple[np.ndarray, np.ndarray]:
        """Mip level k and the world texel (level-0 units) of its first texel."""
        for raster in self.rasters[::-1]:
            if k in raster.levels:
                return raster.levels[k], raster.origin_px
        raise KeyError(k)

    @property
    def pyramid(self) -> list[np.ndarray]:
        return [self.level(k)[0] for k in range(GROUND_LEVELS)]

    @property
    def redraws(self) -> int:
        return self.rasters[0].updates

    @property
    def centre(self) -> tuple[float, float] | None:
        return self.rasters[0].centre

    def ensure(self, centre_xy) -> bool:
        moved = False
        for raster in self.rasters:
            moved = raster.ensure(centre_xy) or moved
        return moved

    def _draw(self, centre_xy: np.ndarray) -> None:
        """Redraw the whole map around centre_xy."""
        for raster in self.rasters:
            raster.move(centre_xy, full=True)

    def _albedo(self, ij0: np.ndarray, shape: tuple[int, int]) -> np.ndarray:
        """Linear albedo (float32 h×w) of the world texels from ij0 = (x, y) index."""
        res = self.res_m
        origin = ij0 * res
        albedo = _tiled(self.textures["verge"], ij0, shape)
        road = np.zeros(shape, np.uint8)
        marks_solid, marks_dash = [], []
        extent = np.array([shape[1], shape[0]]) * res
        lo, hi = origin - 10.0, origin + extent + 10.0
        for lane, (box_lo, box_hi) in zip(self.lanes, self._lane_boxes):
            if np.any(box_hi < lo) or np.any(box_lo > hi):
                continue
            for run in _runs_inside(lane.centre, origin, extent, margin_m=10.0):
                left, right = _px(lane.left[run], origin, res), _px(lane.right[run], origin, res)
                cv2.fillPoly(road, [np.concatenate([left, right[::-1]])], 255, lineType=cv2.LINE_8, shift=4)
                for side, edge in ((0, left), (1, right)):
                    kind = lane.line_types[side]
                    if kind in (LineType.CONTINUOUS, LineType.CONTINUOUS_LINE):
                        marks_solid.append(edge)
                    elif kind == LineType.STRIPED:
                        marks_dash.extend(_dashes(edge, lane.s[run]))
        cv2.copyTo(_tiled(self.textures["asphalt"], ij0, shape), road, albedo)
        thickness = max(1, int(round(0.15 / res)))
        code = int(albedo_code(MARKING_ALBEDO))
        if marks_solid:
            cv2.polylines(albedo, marks_solid, False, code, thickness, cv2.LINE_AA, shift=4)
        if marks_dash:
            cv2.polylines(albedo, marks_dash, False, code, thickness, cv2.LINE_AA, shift=4)
        return cv2.LUT(albedo, _LINEAR_ALBEDO)


def _px(xy: np.ndarray, origin: np.ndarray, res_m: float) -> np.ndarray:
    """World points → int32 pixel coordinates with 4 fractional bits (cv2 shift=4)."""
    return np.rint((xy - origin) / res_m * 16).astype(np.int32)


def _tiled(tile: np.ndarray, ij0: np.ndarray, shape: tuple[int, int]) -> np.ndarray:
    """An h×w window of the infinite periodic tiling whose pixel (0, 0) is world pixel ij0."""
    t = tile.shape[0]
    ox, oy = int(ij0[0] % t), int(ij0[1] % t)
    h, w = shape
    big = np.tile(tile, ((oy + h) // t + 1, (ox + w) // t + 1))
    return np.ascontiguousarray(big[oy : oy + h, ox : ox + w])


def _runs_inside(points: np.ndarray, origin: np.ndarray, extent_m: np.ndarray, margin_m: float) -> list[slice]:
    inside = np.all((points >= origin - margin_m) & (points <= origin + extent_m + margin_m), axis=1)
    if not inside.any():
        return []
    edges = np.flatnonzero(np.diff(np.concatenate([[0], inside.astype(np.int8), [0]])))
    return [slice(a, b) for a, b in zip(edges[::2], edges[1::2]) if b - a >= 2]


def _dashes(edge_px: np.ndarray, s_m: np.ndarray) -> list[np.ndarray]:
    on = (s_m % STRIPE_SPACING_M) < STRIPE_LENGTH_M
    edges = np.flatnonzero(np.diff(np.concatenate([[0], on.astype(np.int8), [0]])))
    return [edge_px[a:b] for a, b in zip(edges[::2], edges[1::2]) if b - a >= 2]
