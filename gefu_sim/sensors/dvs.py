"""Streaming DVS emulator: linear-irradiance frames in, tonic-style events out.

Per pixel (all vectorised over the H×W array):

    L(I)   = ln I                          for I ≥ d   (d = dark_level)
           = ln d + (I − d)/d              for I < d   (tangent line: linear near black)
    lp    ← lp + ε·(L − lp),  ε = 1 − exp(−2π·f·Δt),  f = cutoff_hz·min(1, (I + d)/I_full)
    ref   ← ref − Δt·R_leak(x,y)·C+(x,y)     (leak: the reference drifts down, ON events)
    D(τ)   = lp(τ) − ref(τ),  linear in τ ∈ [0, 1] across the frame interval
    events where D crosses ±j·C±(x,y), j = 1, 2, …, each timed at its own crossing τ_j;
    ref   ← ref ± n·C±  (remainder below threshold kept, so no crossing is lost)

Refractory ("drop", as ESIM and the physical pixel's reset): a crossing closer than
refractory_us to the pixel's previous event is not emitted, but the reference still
advances past it. Shot noise: Poisson events at uniformly drawn times that reset the
pixel's reference to its current level (as v2e).
"""

from __future__ import annotations

import math

import numpy as np

from gefu_sim.sensors.dvs_config import DVSConfig
from gefu_sim.sensors.events import EVENT_DTYPE

# Relative slack on threshold comparisons, so that +C then −C cancels exactly despite
# float32 rounding (v2e rounds log values to 1e-8 for the same reason).
_COUNT_TOL = 1e-5
_NEVER_US = np.iinfo(np.int64).min // 4


def log_response(irradiance: np.ndarray, dark_level: float, minimum: float | None = None) -> np.ndarray:
    """Photoreceptor response in ln units, float32, same shape as `irradiance`.

    Logarithmic above `dark_level`, continued below it by its tangent line, so the slope
    near black is bounded by 1/dark_level (no noise explosion, unlike ln(ε + I)).
    `minimum` (the frame's minimum, if known) skips the linear branch when no pixel needs it.
    """
    d = np.float32(dark_level)
    i = np.asarray(irradiance, dtype=np.float32)
    if minimum is not None and minimum >= dark_level:
        return np.log(i)
    out = np.log(np.maximum(i, d))
    out += (np.minimum(i, d) - d) * np.float32(1.0 / dark_level)
    return out


class DVSEmulator:
    """Stateful per-pixel DVS model; memory O(H·W).

    Use: ``emu.reset(frame0, t0_us)`` then ``events = emu.step(frame, t_us)`` per frame;
    each call returns the events in (previous t, t], sorted by t.
    Frames: float H×W linear irradiance ≥ 0 (any units consistent with the config).
    """

    def __init__(self, width: int, height: int, config: DVSConfig | None = None, seed: int = 0) -> None:
        if int(width) <= 0 or int(height) <= 0:
            raise ValueError(f"DVSEmulator size must be positive, got {width}×{height}")
        self.width, self.height = int(width), int(height)
        self.config = config if config is not None else DVSConfig.preset("davis346")
        cfg = self.config
        # Separate streams: the fixed pattern must not depend on how much noise was drawn.
        pattern_rng, self._noise_rng = (np.random.default_rng(s) for s in np.random.SeedSequence(seed).spawn(2))
        shape = (self.height, self.width)
        self.pos_threshold = self._mismatched(cfg.pos_threshold, cfg, pattern_rng, shape)
        self.neg_threshold = self._mismatched(cfg.neg_threshold, cfg, pattern_rng, shape)
        self._inv_pos = (1.0 / self.pos_threshold).astype(np.float32)
        self._inv_neg = (1.0 / self.neg_threshold).astype(np.float32)
        self._fire_on = (self.pos_threshold * (1.0 - _COUNT_TOL)).astype(np.float32)
        self._fire_off = (-self.neg_threshold * (1.0 - _COUNT_TOL)).astype(np.float32)
        if cfg.leak_rate_hz > 0:
            spread = 10.0 ** (cfg.leak_rate_sigma_decades * pattern_rng.standard_normal(shape))
            # ln units per second that the reference drifts down by
            self._leak_per_s = (cfg.leak_rate_hz * spread * self.pos_threshold).astype(np.float32)
        else:
            self._leak_per_s = None
        self._lp: np.ndarray | None = None
        self._ref: np.ndarray | None = None
        self._t_last_us: np.ndarray | None = None
        self._t_us: int | None = None

    @staticmethod
    def _mismatched(nominal: float, cfg: DVSConfig, rng: np.random.Generator, shape) -> np.ndarray:
        """Fixed-pattern threshold map: drawn once per seed, never redrawn per interval."""
        theta = nominal + cfg.threshold_sigma * rng.standard_normal(shape)
        return np.maximum(theta, cfg.min_threshold).astype(np.float32)

    # -------------------------------------------------------------------------------------
    def reset(self, frame: np.ndarray, t_us: int) -> None:
        """Set every pixel's memorised level to this frame; emits nothing."""
        frame, lowest = self._check_frame(frame)
        level = log_response(frame, self.config.dark_level, lowest)
        self._lp = level
        self._ref = level.copy()
        self._t_last_us = np.full(level.shape, _NEVER_US, dtype=np.int64) if self.config.refractory_us else None
        self._t_us = int(t_us)

    def step(self, frame: np.ndarray, t_us: int) -> np.ndarray:
        """Advance to `t_us` with `frame`; returns events in (previous t, t_us], sorted by t."""
        if self._ref is None:
            raise RuntimeError("DVSEmulator.step() called before reset()")
        frame, lowest = self._check_frame(frame)
        t_us = int(t_us)
        t_prev = self._t_us
        if t_us <= t_prev:
            raise ValueError(f"frame time {t_us} µs is not after the previous one ({t_prev} µs)")
        dt_us = t_us - t_prev
        dt_s = dt_us * 1e-6
        cfg = self.config

        target = log_response(frame, cfg.dark_level, lowest)
        lp_prev = self._lp
        lp_new = self._lowpass(lp_prev, target, frame, lowest, dt_s) if cfg.cutoff_hz > 0 else target
        ref = self._ref
        if self._leak_per_s is not None:
            ref -= self._leak_per_s * np.float32(dt_s)
        d1 = lp_new - ref

        # Each source yields (flat pixel index, µs offset into the interval, polarity).
        parts = [self._threshold_events(lp_prev, d1, t_prev, dt_us, dt_s)]
        if cfg.shot_noise_rate_hz > 0:
            parts.append(self._shot_noise(frame, lp_new, dt_us))
        self._lp = lp_new
        self._t_us = t_us
        return self._assemble(parts, t_prev, dt_us)

    def _assemble(self, parts, t_prev: int, dt_us: int) -> np.ndarray:
        pix, offset, on = (np.concatenate(f) for f in zip(*parts)) if len(parts) > 1 else parts[0]
        # Offsets fit 16 bits for intervals under 65.5 ms: numpy then sorts by radix, O(N).
        key = offset.astype(np.uint16) if dt_us < 1 << 16 else offset
        order = np.argsort(key, kind="stable")
        pix = pix[order]
        out = np.empty(pix.size, dtype=EVENT_DTYPE)
        y, x = np.divmod(pix, self.width)
        out["x"] = x
        out["y"] = y
        out["t"] = offset[order] + t_prev
        out["p"] = on[order]
        return out

    # -------------------------------------------------------------------------------------
    def _check_frame(self, frame: np.ndarray) -> tuple[np.ndarray, float]:
        """The frame as float32, and its minimum (reused by the fast paths)."""
        frame = np.asarray(frame)
        if frame.shape != (self.height, self.width):
            raise ValueError(f"frame shape {frame.shape} does not match the emulator's (H, W) = ({self.height}, {self.width})")
        if frame.dtype.kind not in "fiu":
            raise ValueError(f"frame dtype {frame.dtype} is not numeric")
        frame = frame.astype(np.float32, copy=False)
        lo = frame.min()
        if not lo >= 0 or not np.isfinite(frame.max()):  # `not >=` also catches NaN
            raise ValueError("frame must be finite linear irradiance >= 0 (found NaN, inf or a negative value)")
        return frame, float(lo)

    def _lowpass(self, lp: np.ndarray, target: np.ndarray, frame: np.ndarray, lowest: float, dt_s: float) -> np.ndarray:
        cfg = self.config
        if lowest + cfg.dark_level >= cfg.cutoff_full_level:  # all pixels at full bandwidth
            eps = np.float32(-math.expm1(-2.0 * math.pi * cfg.cutoff_hz * dt_s))
            return lp + eps * (target - lp)
        # Bandwidth proportional to photocurrent below cutoff_full_level (slower in the dark).
        rel = np.minimum((frame + np.float32(cfg.dark_level)) * np.float32(1.0 / cfg.cutoff_full_level), np.float32(1.0))
        eps = -np.expm1(rel * np.float32(-2.0 * math.pi * cfg.cutoff_hz * dt_s))
        return lp + eps * (target - lp)

    def _threshold_events(self, lp_prev: np.ndarray, d1: np.ndarray, t_prev: int, dt_us: int, dt_s: float) -> np.ndarray:
        """Threshold crossings of D = lp − ref over the interval; d1 = D at its end."""
        firing = np.flatnonzero((d1 >= self._fire_on) | (d1 <= self._fire_off)).astype(np.int32)
        if firing.size == 0:
            return firing, firing, np.zeros(0, bool)
        d_end = d1.ravel()[firing]
        is_on = d_end > 0
        n = d_end * np.where(is_on, self._inv_pos.ravel()[firing], -self._inv_neg.ravel()[firing]) + _COUNT_TOL
        n = np.floor(n).astype(np.int64)
        theta = np.where(is_on, self.pos_threshold.ravel()[firing], -self.neg_threshold.ravel()[firing])
        # D at the interval's start, only where needed (the reference before this leak step).
        ref_start = self._ref.ravel()[firing].astype(np.float64)
        if self._leak_per_s is not None:
            ref_start += self._leak_per_s.ravel()[firing] * dt_s
        a = lp_prev.ravel()[firing] - ref_start
        slope = d_end.astype(np.float64) - a
        slope = np.where(np.abs(slope) < 1e-12, theta, slope)  # guards the tolerance corner
        spacing = theta / slope  # fraction of the interval between successive crossings, > 0
        tau_first = (theta - a) / slope  # crossing j sits at tau_first + (j - 1)·spacing

        refractory = self.config.refractory_us
        if refractory:
            since_last = (self._t_last_us.ravel()[firing] - t_prev).astype(np.float64)
            spacing_us = spacing * dt_us
            # first crossing at least refractory_us after the last event, then every k-th
            j0 = np.maximum(1, np.ceil((since_last + refractory - tau_first * dt_us) / spacing_us - 1e-9) + 1)
            k = np.maximum(1, np.ceil(refractory / spacing_us - 1e-9))
            kept = np.where(j0 <= n, (n - j0) // k + 1, 0).astype(np.int64)
            tau_first = tau_first + (j0 - 1) * spacing
            spacing = spacing * k
        else:
            kept = n

        total = int(kept.sum())
        owner = np.repeat(np.arange(firing.size, dtype=np.int32), kept)
        rank = np.arange(total, dtype=np.float32) - (np.cumsum(kept) - kept).astype(np.float32)[owner]
        tau = tau_first.astype(np.float32)[owner] + rank * spacing.astype(np.float32)[owner]
        offset = np.clip(np.ceil(tau * np.float32(dt_us)), 1, dt_us).astype(np.int64)

        # Reference advances by every crossing (dropped ones included: drop semantics).
        self._ref.reshape(-1)[firing] += (n * theta).astype(np.float32)
        if refractory and total:
            last = np.cumsum(kept) - 1
            has = kept > 0
            self._t_last_us.reshape(-1)[firing[has]] = t_prev + offset[last[has]]
        return firing[owner], offset, is_on[owner]

    def _shot_noise(self, frame: np.ndarray, lp_new: np.ndarray, dt_us: int):
        cfg = self.config
        rng = self._noise_rng
        n_px = self.width * self.height
        # Thinning: draw at the dark (maximum) rate, accept with the pixel's relative rate.
        n = rng.poisson(cfg.shot_noise_rate_hz * dt_us * 1e-6 * n_px)
        pix = rng.integers(0, n_px, n)
        brightness = np.minimum(frame.reshape(-1)[pix] / cfg.cutoff_full_level, 1.0)
        accept = rng.random(n) < 1.0 - 0.75 * brightness
        pix = pix[accept]
        on = rng.random(pix.size) < 0.5
        offset = rng.integers(1, dt_us + 1, pix.size)
        self._ref.reshape(-1)[pix] = lp_new.reshape(-1)[pix]
        return pix.astype(np.int32), offset, on
