"""The event array shared by every module: tonic's field names and dtypes.

x int16 (column), y int16 (row), t int64 microseconds, p bool (True = ON). Sorted by t.
"""

from __future__ import annotations

import numpy as np

EVENT_DTYPE = np.dtype([("x", np.int16), ("y", np.int16), ("t", np.int64), ("p", bool)])


def make_events(x, y, t, p) -> np.ndarray:
    """Pack equal-length field arrays into one structured event array (no sorting)."""
    n = len(t)
    out = np.empty(n, dtype=EVENT_DTYPE)
    out["x"] = x
    out["y"] = y
    out["t"] = t
    out["p"] = p
    return out


def empty_events() -> np.ndarray:
    return np.empty(0, dtype=EVENT_DTYPE)


def concatenate_sorted(chunks: list[np.ndarray]) -> np.ndarray:
    """Concatenate event chunks and sort by t (stable, so equal times keep chunk order)."""
    if not chunks:
        return empty_events()
    ev = np.concatenate(chunks)
    return ev[np.argsort(ev["t"], kind="stable")]
