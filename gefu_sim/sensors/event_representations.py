"""Temporal event representations: the voxel grid and the time surface of one window.

Both keep the order of events inside a window, which event_frames.event_histogram throws away.
Shapes are (channels, H, W); x is the column, y the row; times are integer microseconds; channel
order is (ON, OFF), as everywhere in gefu-sim. Windows are half-open, [t_start, t_end).

Voxel grid (Zhu et al. 2019, "Unsupervised event-based learning of optical flow, depth, and
egomotion"), float32 (bins, H, W):

    t*_i       = (bins − 1) · (t_i − t_start) / (t_end − t_start)       in [0, bins − 1)
    V[b, y, x] = Σ_{i at (x, y)} p_i · max(0, 1 − |b − t*_i|)          p_i = +1 ON, −1 OFF

Each event's two bilinear weights sum to 1, so Σ_b V[b, y, x] = #ON − #OFF at the pixel.

Time surface, float32 (2, H, W), evaluated at the window end:

    S[c, y, x] = exp(−(t_end − t_last[c, y, x]) / τ)      0 where the pixel never fired

where t_last is the pixel's latest event of polarity c with t < t_end, over the whole stream so
far: the state `last_t_us` (int64 µs, (2, H, W)) carries it from window to window, so the surface
of a window does not depend on how the stream was cut into windows.

Differences from tonic (1.7's ToVoxelGrid / ToTimesurface; tests/test_event_representations.py
checks both against tonic where the definitions coincide):

- Voxel grid: tonic normalises by the slice's first and last event and by n_time_bins, not
  bins − 1: t* = n·(t − t_first)/(t_last − t_first), in [0, n]. Weights right of bin n − 1 are
  dropped, so the last event is lost entirely and events in the last 1/n of the slice lose part
  of their mass, and the grid moves with the arrival time of the first and last event. Ours
  normalises by the fixed window bounds (our windows are 50 ms), so a window's grid does not
  depend on when its first or last event happened, and no event's mass is lost.
  Equality: tonic(n) == voxel_grid(bins=n + 1, t_start=t_first, t_end=t_last)[:n].
  tonic also sets p = −1 in place on the input's p field, which for a bool p (ours) writes True:
  every event counts as +1. Give it int p. Output (n, 1, H, W) float64.
- Time surface: tonic channels are indexed by p, (OFF, ON); its surfaces are evaluated at
  t_first + k·dt, k = 1, 2, ... (on a grid anchored at the first event) and it drops the last
  incomplete slice. With the window grid anchored at the first event the two are equal, up to the
  channel flip and float64.
"""

from __future__ import annotations

import numpy as np

from gefu_sim.config import ConfigError

# "Never fired" in the int64 state; the surface reads 0 there (exp(−∞)).
NEVER_US = np.iinfo(np.int64).min

# τ = one 50 ms window: a pixel that fired one window before the window end reads e^−1 ≈ 0.37,
# two windows ago 0.14, three 0.05. The policy sees the ordering of edges over the last ~2-3
# windows (100-150 ms of motion at the default 20 Hz policy rate), while edges older than that fade out instead of
# leaving a permanent trail.
DEFAULT_TAU_US = 50_000


def voxel_grid(
    events: np.ndarray, width: int, height: int, t_start_us: int, t_end_us: int, bins: int = 5
) -> np.ndarray:
    """Voxel grid of the events with t in [t_start_us, t_end_us): float32 (bins, H, W).

    Bin b is centred on t_start + b·(t_end − t_start)/(bins − 1); each event splits its polarity
    (+1 ON, −1 OFF) bilinearly between its two neighbouring bins. Events outside the window are
    ignored; events need not be sorted; coordinates must lie on the sensor. bins = 1 gives
    ON − OFF counts.
    """
    if t_end_us <= t_start_us:
        raise ConfigError(f"voxel grid window must have t_end > t_start, got [{t_start_us}, {t_end_us})")
    if bins < 1:
        raise ConfigError(f"voxel grid needs bins >= 1, got {bins}")
    t = events["t"]
    keep = (t >= t_start_us) & (t < t_end_us)
    n_px = width * height
    # Offset in int64 first: exact even for absolute timestamps far beyond 2^24 µs.
    t_star = (t[keep] - t_start_us).astype(np.float64) * ((bins - 1) / (t_end_us - t_start_us))
    lower = np.floor(t_star)
    frac = t_star - lower
    pol = np.where(events["p"][keep], 1.0, -1.0)
    base = events["y"][keep].astype(np.intp) * width + events["x"][keep] + lower.astype(np.intp) * n_px
    # One bincount over both neighbours. The right neighbour of bin bins − 1 is a spare plane
    # (weight 0 there, since t* < bins − 1 up to rounding) that is cut off below, so no clipping
    # or bins == 1 special case is needed. (np.add.at is as fast on numpy 2.4: ~0.75 ms either
    # way for 20k events on 346×260; bincount also sums in a fixed order.)
    index = np.concatenate([base, base + n_px])
    weight = np.concatenate([pol * (1.0 - frac), pol * frac])
    grid = np.bincount(index, weights=weight, minlength=(bins + 1) * n_px)[: bins * n_px]
    return grid.astype(np.float32).reshape(bins, height, width)


def empty_time_surface_state(width: int, height: int) -> np.ndarray:
    """A time surface state in which no pixel has fired: int64 (2, H, W) of NEVER_US."""
    return np.full((2, height, width), NEVER_US, dtype=np.int64)


def time_surface(
    events: np.ndarray,
    width: int,
    height: int,
    t_end_us: int,
    tau_us: float = DEFAULT_TAU_US,
    last_t_us: np.ndarray | None = None,
) -> tuple[np.ndarray, np.ndarray]:
    """Time surface at t_end_us: (surface float32 (2, H, W) in [0, 1], last_t_us int64 (2, H, W)).

    surface[c] = exp(−(t_end − t_last[c])/τ), 0 where the pixel never fired; c = 0 ON, 1 OFF.
    t_last[c] is the latest event of polarity c with t < t_end_us, over `events` and the carried
    state `last_t_us` (from the previous window's call; None: nothing fired yet). Events at or
    after t_end_us are ignored: they belong to the next window, pass them with it. The input
    state is not modified; the updated one is returned. Events need not be sorted.

    τ defaults to one 50 ms policy step (DEFAULT_TAU_US): a pixel that fired a window ago reads
    e^−1 ≈ 0.37, so the surface orders edges over the last 2-3 windows and forgets older ones.
    """
    if tau_us <= 0:
        raise ConfigError(f"time surface tau must be > 0 µs, got {tau_us}")
    if last_t_us is None:
        last = empty_time_surface_state(width, height)
    else:
        last = np.array(last_t_us, dtype=np.int64, copy=True)
        if last.shape != (2, height, width):
            raise ConfigError(f"time surface state must have shape {(2, height, width)}, got {last.shape}")
        # A state later than the evaluation time would read > 1: time went backwards.
        if last.size and last.max() >= t_end_us:
            raise ConfigError(f"time surface state holds events at or after t_end = {t_end_us} µs")
    keep = events["t"] < t_end_us
    # OFF events go to the second plane: index = (1 − p)·H·W + y·W + x, in intp so nothing overflows int16.
    index = events["y"][keep].astype(np.intp) * width + events["x"][keep]
    index += np.logical_not(events["p"][keep]).astype(np.intp) * (width * height)
    # maximum, not assignment: duplicate fancy-index writes have no guaranteed order, and events
    # need not be sorted. (numpy >= 1.25's ufunc.at is fast: ~0.15 ms for 20k events.)
    np.maximum.at(last.reshape(-1), index, events["t"][keep])
    # In float64 (exact for µs up to 2^53) so that NEVER_US − t_end cannot wrap around as int64 would;
    # its exponent, about −9.2e18/τ, underflows to exactly 0, so no mask of fired pixels is needed.
    age = last.astype(np.float64)
    age -= t_end_us
    age *= 1.0 / tau_us
    with np.errstate(under="ignore"):
        surface = np.exp(age, out=age).astype(np.float32)
    return surface, last


class TimeSurface:
    """Per-env time surface state across the windows of one episode (reset() at episode start).

    update(events of [start, end), end) → (2, H, W) float32 surface at `end`; the windows must
    follow each other in time.
    """

    def __init__(self, width: int, height: int, tau_us: float = DEFAULT_TAU_US) -> None:
        if tau_us <= 0:
            raise ConfigError(f"time surface tau must be > 0 µs, got {tau_us}")
        self.width = width
        self.height = height
        self.tau_us = tau_us
        self._last_t_us = empty_time_surface_state(width, height)

    def reset(self) -> None:
        """Forget every event: all pixels read 0 until they fire again."""
        self._last_t_us = empty_time_surface_state(self.width, self.height)

    @property
    def last_t_us(self) -> np.ndarray:
        """A copy of the state: int64 (2, H, W) latest event times in µs, NEVER_US where none."""
        return self._last_t_us.copy()

    def update(self, events: np.ndarray, t_end_us: int) -> np.ndarray:
        """Add a window's events and return the surface at t_end_us."""
        surface, self._last_t_us = time_surface(
            events, self.width, self.height, t_end_us, self.tau_us, last_t_us=self._last_t_us
        )
        return surface


# ---------------------------------------------------------------------------------------------
# Stored and model-side codes. The cache stores, and the closed loop computes, the same uint8
# codes of a window's representation, so a model sees identical numbers in training and driving.
#
#   voxel         code = 128 + round(16·V), clipped to [0, 255]: 1/16 of an event's mass per
#                 step, |V| ≤ 7.9 events per bin and pixel (a bin of the 3-sigma scale holds a
#                 few); uint8 rather than int8 because OpenCV's warps (augmentation) take uint8.
#   time_surface  code = round(255·S), S in [0, 1].
#
# A window is (t_start, t_end] in integer µs, as the emulator stamps events and the cache cuts
# windows (an event at t_end belongs to the window ending there), except that a recording's
# first window also holds the event at its very start (the reader starts windows at the first
# event). The stream is given each window's own events, so it takes both ends: the voxel grid
# over [t_start, t_end + 1) (its time axis stretched by 1 µs in 50 000, the same in the cache and
# the closed loop), the time surface at t_end + 1.

VOXEL_BINS = 5
VOXEL_ZERO = 128
VOXEL_STEPS_PER_EVENT = 16
REPRESENTATIONS = {"voxel": VOXEL_BINS, "time_surface": 2}  # name → channels


def encode_voxel(grid: np.ndarray) -> np.ndarray:
    """float (B, H, W) voxel grid → uint8 codes (B, H, W)."""
    code = np.rint(grid * VOXEL_STEPS_PER_EVENT) + VOXEL_ZERO
    return np.clip(code, 0, 255).astype(np.uint8)


def decode_voxel(code: np.ndarray) -> np.ndarray:
    """uint8 codes → float32 voxel values (events of mass, ON − OFF)."""
    return (code.astype(np.float32) - VOXEL_ZERO) * np.float32(1 / VOXEL_STEPS_PER_EVENT)


def encode_time_surface(surface: np.ndarray) -> np.ndarray:
    """float (2, H, W) time surface in [0, 1] → uint8 codes."""
    return np.rint(np.clip(surface, 0.0, 1.0) * 255).astype(np.uint8)


def decode_time_surface(code: np.ndarray) -> np.ndarray:
    return code.astype(np.float32) * np.float32(1 / 255)


class RepresentationStream:
    """One event stream cut into consecutive windows of `window_us`, turned into uint8 codes of
    one representation ("voxel" or "time_surface"): the cache builder and the closed-loop policy
    both use it, so training and driving see the same numbers. reset() at a stream's start (a
    recording, an episode): the time surface forgets every pixel; the voxel grid has no state.
    """

    def __init__(self, name: str, width: int, height: int, window_us: int, tau_us: float = DEFAULT_TAU_US) -> None:
        if name not in REPRESENTATIONS:
            raise ConfigError(f"unknown event representation {name!r}; choose one of {', '.join(REPRESENTATIONS)}")
        if window_us <= 0:
            raise ConfigError(f"representation window must be > 0 µs, got {window_us}")
        self.name, self.width, self.height, self.window_us = name, width, height, int(window_us)
        self._surface = TimeSurface(width, height, tau_us) if name == "time_surface" else None

    @property
    def channels(self) -> int:
        return REPRESENTATIONS[self.name]

    def reset(self) -> None:
        if self._surface is not None:
            self._surface.reset()

    def window(self, events: np.ndarray, t_end_us: int) -> np.ndarray:
        """The codes (C, H, W) uint8 of the window ending at t_end from its events (EVENT_DTYPE,
        those of (t_end − window, t_end]; the voxel grid ignores any outside [t_end − window, t_end])."""
        t_end = int(t_end_us)
        if self._surface is None:
            return encode_voxel(voxel_grid(events, self.width, self.height, t_end - self.window_us, t_end + 1,
                                           VOXEL_BINS))
        return encode_time_surface(self._surface.update(events, t_end + 1))
