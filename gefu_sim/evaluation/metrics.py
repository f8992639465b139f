"""Open-loop steering metrics (degrees), with bootstrap confidence intervals.

RMSE = √mean((y − ŷ)²); EVA = 1 − Var(y − ŷ)/Var(y) (scikit-learn's explained_variance_score);
direction accuracy = share of samples with |y| > 1° whose prediction has y's sign.
"""

from __future__ import annotations

import numpy as np

DIRECTION_MIN_DEG = 1.0


def rmse(y, p) -> np.ndarray:
    y, p = np.asarray(y, float), np.asarray(p, float)
    return np.sqrt(np.mean((y - p) ** 2, axis=-1))


def explained_variance(y, p) -> np.ndarray:
    y, p = np.asarray(y, float), np.asarray(p, float)
    var_y = np.var(y, axis=-1)
    return 1.0 - np.var(y - p, axis=-1) / np.where(var_y > 0, var_y, np.nan)


def direction_accuracy(y, p, min_abs_deg: float = DIRECTION_MIN_DEG) -> np.ndarray:
    y, p = np.asarray(y, float), np.asarray(p, float)
    turning = np.abs(y) > min_abs_deg
    agree = (np.sign(y) == np.sign(p)) & turning
    with np.errstate(invalid="ignore"):
        return agree.sum(axis=-1) / turning.sum(axis=-1)


METRICS = {"rmse_deg": rmse, "eva": explained_variance, "direction_acc": direction_accuracy}


def bootstrap(y, p, n_boot: int = 1000, seed: int = 0, level: float = 0.95) -> dict[str, tuple[float, float, float]]:
    """{metric: (value, low, high)} with percentile intervals over resampled samples."""
    y, p = np.asarray(y, float), np.asarray(p, float)
    idx = np.random.default_rng(seed).integers(0, len(y), (n_boot, len(y)))
    out = {}
    for name, fn in METRICS.items():
        draws = fn(y[idx], p[idx])
        lo, hi = np.nanpercentile(draws, [50 * (1 - level), 50 * (1 + level)])
        out[name] = (float(fn(y, p)), float(lo), float(hi))
    return out
