"""Event histograms: events of a time window counted per pixel and polarity.

Channel order is (ON, OFF), gefu-sim's convention. tonic's ToFrame indexes channels by
p (0 = OFF, 1 = ON), so ``ours == tonic_frames[:, ::-1]`` on the same events.
Windows are half-open, [start, start + window), as in tonic.
"""

from __future__ import annotations

import numpy as np

from gefu_sim.config import ConfigError


def event_histogram(
    events: np.ndarray, width: int, height: int, t_start_us: int | None = None, t_end_us: int | None = None
) -> np.ndarray:
    """Count events with t in [t_start_us, t_end_us) into a (2, H, W) int32 frame (ON, OFF).

    Bounds default to all events. Events must be sorted by t when bounds are given.
    """
    if t_start_us is not None or t_end_us is not None:
        t = events["t"]
        lo = 0 if t_start_us is None else int(np.searchsorted(t, t_start_us, side="left"))
        hi = len(t) if t_end_us is None else int(np.searchsorted(t, t_end_us, side="left"))
        events = events[lo:hi]
    n_px = width * height
    # OFF events go to the second plane: index = (1 - p)·H·W + y·W + x.
    index = events["y"].astype(np.int64) * width + events["x"]
    index += (~events["p"]).astype(np.int64) * n_px
    counts = np.bincount(index, minlength=2 * n_px)
    return counts.astype(np.int32, copy=False).reshape(2, height, width)


def event_frames(
    events: np.ndarray,
    width: int,
    height: int,
    window_us: int,
    t_start_us: int | None = None,
    t_end_us: int | None = None,
) -> np.ndarray:
    """Slice sorted events into consecutive windows: (T, 2, H, W) int32 counts.

    Follows tonic's time_window slicing: start defaults to the first event, end to the
    last; T = floor((end − start − window)/window) + 1 (at least 1); events at or past
    the last window's end are dropped.
    """
    if window_us <= 0:
        raise ConfigError(f"window must be > 0 µs, got {window_us}")
    t = events["t"]
    start = int(t[0]) if t_start_us is None and len(t) else int(t_start_us or 0)
    end = int(t[-1]) if t_end_us is None and len(t) else int(t_end_us if t_end_us is not None else start)
    n_windows = max(1, (end - start - window_us) // window_us + 1)
    bounds = np.searchsorted(t, start + window_us * np.arange(n_windows + 1), side="left")
    out = np.empty((n_windows, 2, height, width), dtype=np.int32)
    for i in range(n_windows):
        out[i] = event_histogram(events[bounds[i] : bounds[i + 1]], width, height)
    return out
