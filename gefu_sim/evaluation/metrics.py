"""Open-loop steering metrics (degrees), with block-bootstrap confidence intervals.

RMSE = √mean((y − ŷ)²); EVA = 1 − Var(y − ŷ)/Var(y) (scikit-learn's explained_variance_score);
direction accuracy = share of samples with |y| > 1° whose prediction has y's sign.

Consecutive 50 ms windows see nearly the same road, so their errors are far from independent
(measured on the quick study's test split, the APS model's error autocorrelation is 0.94 at one
window, 0.46 at 1 s, 0.15 at 2 s and ~0 from 4 s). A bootstrap that draws single samples treats
600 such windows as 600 facts and gives intervals ~4× too narrow; this one draws blocks of
BLOCK_S seconds, circular within each recording (Politis & Romano's circular block bootstrap).
"""

from __future__ import annotations

import numpy as np

DIRECTION_MIN_DEG = 1.0


def rmse(y, p) -> np.ndarray:
    y, p = np.asarray(y, float), np.asarray(p, float)
    return np.sqrt(np.mean((y - p) ** 2, axis=-1))


def explained_variance(y, p) -> np.ndarray:
    """NaN where the labels do not vary (to rounding: a constant 0.1 has a variance of 1e-34)."""
    y, p = np.asarray(y, float), np.asarray(p, float)
    var_y = np.var(y, axis=-1)
    varies = var_y > 1e-12 * np.mean(y**2, axis=-1)
    return 1.0 - np.var(y - p, axis=-1) / np.where(varies, var_y, np.nan)


def direction_accuracy(y, p, min_abs_deg: float = DIRECTION_MIN_DEG) -> np.ndarray:
    y, p = np.asarray(y, float), np.asarray(p, float)
    turning = np.abs(y) > min_abs_deg
    agree = (np.sign(y) == np.sign(p)) & turning
    with np.errstate(invalid="ignore"):
        return agree.sum(axis=-1) / turning.sum(axis=-1)


METRICS = {"rmse_deg": rmse, "eva": explained_variance, "direction_acc": direction_accuracy}


BLOCK_S = 3.0  # bootstrap block: past the errors' ~2 s correlation, short enough for ~10 blocks per condition
# What the intervals are, for the open-loop stage's stamp: metrics from another method are redone.
INTERVALS = f"circular block bootstrap, {BLOCK_S:g} s blocks within recordings, percentile"


def block_indices(groups: np.ndarray, block: int, n_boot: int, rng: np.random.Generator) -> np.ndarray:
    """(n_boot, N) resampled indices into N samples in time order, `groups` (N,) naming each
    sample's recording: blocks of `block` consecutive samples from uniformly drawn starts, each
    wrapping around within its own recording, concatenated and cut to N. block = 1 is the
    ordinary (i.i.d.) bootstrap."""
    groups = np.asarray(groups)
    n = len(groups)
    first = np.r_[0, np.flatnonzero(groups[1:] != groups[:-1]) + 1]  # each run of one recording
    length = np.diff(np.r_[first, n])
    run = np.repeat(np.arange(len(first)), length)
    n_blocks = -(-n // block)
    start = rng.integers(0, n, (n_boot, n_blocks))
    base, span = first[run[start]][..., None], length[run[start]][..., None]  # each start's recording
    idx = base + (start[..., None] - base + np.arange(block)) % span
    return idx.reshape(n_boot, -1)[:, :n]


def bootstrap(y, p, n_boot: int = 1000, seed: int = 0, level: float = 0.95, block: int = 1,
              groups=None) -> dict[str, tuple[float, float, float]]:
    """{metric: (value, low, high)} with percentile intervals over `block_indices` resamples
    (y, p: (N,) in time order; groups: (N,) recording of each sample, default one recording).
    Resampled in chunks, so a 48k-sample split holds at most ~4M indices at a time."""
    y, p = np.asarray(y, float), np.asarray(p, float)
    groups = np.zeros(len(y), int) if groups is None else np.asarray(groups)
    rng = np.random.default_rng(seed)
    chunk = max(1, 4_000_000 // max(len(y), 1))
    draws: dict[str, list[np.ndarray]] = {name: [] for name in METRICS}
    for a in range(0, n_boot, chunk):
        idx = block_indices(groups, block, min(chunk, n_boot - a), rng)
        for name, fn in METRICS.items():
            draws[name].append(fn(y[idx], p[idx]))
    out = {}
    for name, fn in METRICS.items():
        lo, hi = np.nanpercentile(np.concatenate(draws[name]), [50 * (1 - level), 50 * (1 + level)])
        out[name] = (float(fn(y, p)), float(lo), float(hi))
    return out
