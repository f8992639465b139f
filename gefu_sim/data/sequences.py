"""Sequences of consecutive windows for models that read several frames (Xu et al.'s FCN-LSTM).

A sequence never crosses a recording, the train/test split (nor the protocol's stretch
boundaries, where split_codes drops the windows whose look-ahead crosses them), or the training
split's validation boundary (the last 20 % of each training stretch, `data.protocol.validation_rows`, the rule
training validates on, so a validation sample never reads training frames): rows
that may share one carry the same *segment* id. The frames of the sample ending at row i are
rows i−K+1 … i of its segment; near a segment's start the missing older frames repeat the
segment's first row, as the closed loop does at an episode's start (gefu_sim/policies/base.py).
Rows dropped by label balancing still serve as the older frames of a sequence: they were
dropped as samples (their labels), not as images.
"""

from __future__ import annotations

import numpy as np

from gefu_sim.data.protocol import DROPPED, TRAIN, protocol_stretch, validation_rows


def segment_ids(recording: np.ndarray, split: np.ndarray, t_s: np.ndarray, window_s: float,
                validation: np.ndarray, stretch: np.ndarray | None = None) -> np.ndarray:
    """(N,) int64: equal ids mark rows of one contiguous stretch of one recording on one side of
    every boundary. Inputs are the cache's per-row arrays, in its row order (time order within a
    recording); validation: (N,) bool, the rows that validate (data.protocol.validation_rows);
    stretch: (N,) the protocol stretch each row covers (data.protocol.protocol_stretch)."""
    n = len(recording)
    train_side = np.isin(split, (TRAIN, DROPPED))
    breaks = np.ones(n, bool)
    if n > 1:
        gap = np.abs(np.diff(t_s) - window_s) > 0.5 * window_s
        breaks[1:] = ((recording[1:] != recording[:-1]) | (train_side[1:] != train_side[:-1])
                      | (validation[1:] != validation[:-1]) | gap)
        if stretch is not None:
            breaks[1:] |= stretch[1:] != stretch[:-1]
    return np.cumsum(breaks) - 1


def sequence_rows(segments: np.ndarray, i: int, frames: int) -> np.ndarray:
    """(frames,) row indices of the sample ending at row i, oldest first, inside i's segment
    (the segment's first row repeated where the history is shorter)."""
    rows = np.arange(i - frames + 1, i + 1)
    first = i
    while first > 0 and first > i - frames + 1 and segments[first - 1] == segments[i]:
        first -= 1
    return np.maximum(rows, first)


def cache_segments(cache) -> np.ndarray:
    """segment_ids of a gefu_sim.data.cache.Cache."""
    p = cache.protocol
    return segment_ids(cache.recording, cache.split, cache.t_s, p.window_ms / 1000.0,
                       validation_rows(cache.t_s, cache.recording, cache.split, p),
                       protocol_stretch(cache.t_s, cache.recording, cache.split, p))
