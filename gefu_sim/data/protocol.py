"""The GEFU data protocol (paper §III-A/§III-C; Maqueda et al.'s code): windows, split,
balancing, label scaling and training augmentation. Pure functions over arrays.
"""

from __future__ import annotations

import json
from dataclasses import asdict, dataclass

import cv2
import numpy as np

from gefu_sim.config import require

# Split codes. DROPPED: a training sample removed by balancing or as too slow; SLOW: a test
# sample below the evaluation speed, excluded from the scores (kept in the cache, marked).
TRAIN, TEST, DROPPED, SLOW = 0, 1, 2, 3
SPLIT_NAMES = {TRAIN: "train", TEST: "test", DROPPED: "dropped", SLOW: "test_slow"}


@dataclass(frozen=True)
class ProtocolConfig:
    """window_ms: event integration window (the paper studies 10/25/50/100/200 ms).
    lookahead_ms: label taken this long after the window's end (Maqueda's code: 6 frames).
    Split: each recording is cut into sequence_s sequences, the first train_s of each to
    training, the rest to test. Speed (Maqueda et al.'s code, utils.py): training keeps
    speed >= train_min_speed_kmh, scoring keeps speed >= test_min_speed_kmh — near a
    standstill the wheel angle says nothing about the road. Balancing (training only):
    samples with |steering| < small_steer_deg are kept with probability keep_fraction."""

    window_ms: float = 50.0
    lookahead_ms: float = 0.0
    sequence_s: float = 60.0
    train_s: float = 40.0
    small_steer_deg: float = 5.0
    train_min_speed_kmh: float = 23.0
    test_min_speed_kmh: float = 15.0
    keep_fraction: float = 0.3
    seed: int = 0

    def __post_init__(self) -> None:
        require(1 <= self.window_ms <= 1000, "window_ms", self.window_ms, "in [1, 1000] ms")
        require(0 <= self.lookahead_ms <= 5000, "lookahead_ms", self.lookahead_ms, "in [0, 5000] ms")
        require(0 < self.train_s < self.sequence_s, "train_s", self.train_s, "in (0, sequence_s)")
        require(0 <= self.keep_fraction <= 1, "keep_fraction", self.keep_fraction, "in [0, 1]")
        require(self.small_steer_deg >= 0, "small_steer_deg", self.small_steer_deg, ">= 0")
        require(self.train_min_speed_kmh >= 0 and self.test_min_speed_kmh >= 0, "train/test_min_speed_kmh",
                (self.train_min_speed_kmh, self.test_min_speed_kmh), ">= 0 km/h")

    @property
    def window_us(self) -> int:
        return int(round(self.window_ms * 1000))

    def to_json(self) -> str:
        return json.dumps(asdict(self))


def validation_rows(t_s: np.ndarray, recording: np.ndarray, split: np.ndarray, cfg: ProtocolConfig) -> np.ndarray:
    """(N,) bool over a cache's rows (arrays (N,) in row order): the training-side rows (TRAIN or
    DROPPED) that validate — the last 20 % of each training stretch, by window end. In a
    recording split by the protocol a stretch is the first train_s of each sequence_s sequence,
    less the look-ahead (split_codes keeps a training window only where its label, lookahead_ms
    after its end, is still training time: the windows end by train_s − lookahead); in one
    recorded wholly for training (no test rows) it is the whole sequence, the last one as long as
    the recording lasts. One rule for training's validation split and the K-frame models'
    sequences."""
    phase, boundary = _validation_boundary(t_s, recording, split, cfg)
    return np.isin(split, (TRAIN, DROPPED)) & (phase >= boundary)


def validation_gap_rows(t_s: np.ndarray, recording: np.ndarray, split: np.ndarray, cfg: ProtocolConfig) -> np.ndarray:
    """(N,) bool: the training-side rows before the validation boundary whose label (lookahead_ms
    after the window's end) is read from validation time. Training on them would fit labels the
    validation scores (6 windows a stretch at 300 ms); none without a look-ahead."""
    phase, boundary = _validation_boundary(t_s, recording, split, cfg)
    label = phase + cfg.lookahead_ms / 1000.0
    return np.isin(split, (TRAIN, DROPPED)) & (phase < boundary) & (label > boundary + _EPS_S)


def _validation_boundary(t_s, recording, split, cfg: ProtocolConfig) -> tuple[np.ndarray, np.ndarray]:
    """(phase of each window's end in its sequence, the validation boundary there), both (N,) s."""
    t_s, recording = np.asarray(t_s, float), np.asarray(recording)
    block = np.floor_divide(t_s, cfg.sequence_s)
    phase = t_s - block * cfg.sequence_s
    split_by_protocol = _split_by_protocol(recording, split)
    rec_end_s = np.zeros(int(recording.max()) + 1 if len(recording) else 0)
    np.maximum.at(rec_end_s, recording, t_s)
    whole_stretch = np.clip(rec_end_s[recording] - block * cfg.sequence_s, 0.0, cfg.sequence_s)
    # (before, the protocol's stretch was train_s whatever the look-ahead: 8.7 % of the training
    # windows validated at 5 s instead of 20 %)
    stretch = np.where(split_by_protocol, cfg.train_s - cfg.lookahead_ms / 1000.0, whole_stretch)
    return phase, 0.8 * stretch


# Window ends sit on a 1 ms grid: boundaries are compared with a tolerance for float sums.
_EPS_S = 1e-9


def _split_by_protocol(recording: np.ndarray, split: np.ndarray) -> np.ndarray:
    """(N,) bool: the rows of recordings split by the protocol (they hold test rows), not made
    wholly for one split."""
    return np.isin(recording, np.unique(recording[(split == TEST) | (split == SLOW)]))


def _window_phase(t_end_s: np.ndarray, cfg: ProtocolConfig) -> tuple[np.ndarray, np.ndarray]:
    """(sequence index, phase of the window's start in that sequence in s), each (N,), for the
    windows (t_end − window_ms, t_end]: a window is placed by the time it covers."""
    start = np.asarray(t_end_s, float) - cfg.window_ms / 1000.0
    sequence = np.floor_divide(start + _EPS_S, cfg.sequence_s)
    return sequence, start - sequence * cfg.sequence_s


def protocol_stretch(t_end_s: np.ndarray, recording: np.ndarray, split: np.ndarray, cfg: ProtocolConfig) -> np.ndarray:
    """(N,) int64 over a cache's rows: which stretch of the protocol's split each window covers
    (2 × its sequence, + 1 for test time) in a recording split by the protocol, 0 in one made
    wholly for one split. Rows of two stretches never share a K-frame sequence, a window that
    split_codes dropped at a boundary included."""
    sequence, first = _window_phase(t_end_s, cfg)
    test_time = first >= cfg.train_s - _EPS_S
    return np.where(_split_by_protocol(recording, split), 2 * sequence + test_time, 0).astype(np.int64)


def split_codes(t_end_s: np.ndarray, cfg: ProtocolConfig) -> np.ndarray:
    """(N,) split codes of a recording's windows, t_end_s: (N,) each window's end (s from the
    recording's start). TRAIN when the window and its label (lookahead_ms after its end) lie in
    the first train_s of a sequence_s sequence, TEST when both lie in the rest of it, DROPPED
    when they straddle a boundary. A window is classed by the time it covers, not by its end
    (the window ending at 40.00 s covers training time), and no training label is read from
    test time, nor a test label from training time: a look-ahead of 300 ms drops 6 windows of
    50 ms at each boundary."""
    _, first = _window_phase(t_end_s, cfg)  # phases in the window's sequence, s
    last = first + (cfg.window_ms + cfg.lookahead_ms) / 1000.0  # the label's
    train = last <= cfg.train_s + _EPS_S
    test = (first >= cfg.train_s - _EPS_S) & (last <= cfg.sequence_s + _EPS_S)
    return np.select([train, test], [TRAIN, TEST], DROPPED).astype(np.uint8)


def balance(split: np.ndarray, steering_deg: np.ndarray, speed_kmh: np.ndarray, cfg: ProtocolConfig,
            rng: np.random.Generator) -> np.ndarray:
    """Training: slow samples and ~(1 − keep_fraction) of the small-steering ones become
    DROPPED. Test: slow samples become SLOW; the others are never touched. Returns a new array."""
    out = split.copy()
    train = split == TRAIN
    easy = train & (np.abs(steering_deg) < cfg.small_steer_deg)
    drop = (easy & (rng.random(split.shape) >= cfg.keep_fraction)) | (train & (speed_kmh < cfg.train_min_speed_kmh))
    out[drop] = DROPPED
    out[(split == TEST) & (speed_kmh < cfg.test_min_speed_kmh)] = SLOW
    return out


@dataclass(frozen=True)
class LabelScaling:
    """Maqueda et al.: clip the steering to mean ± 3σ of the training labels, then map
    [mean − 3σ, mean + 3σ] linearly onto [−1, 1]. Degrees in, unitless out."""

    mean_deg: float
    std_deg: float

    @classmethod
    def fit(cls, steering_deg: np.ndarray) -> LabelScaling:
        if len(steering_deg) == 0:
            raise ValueError("no training labels to fit the label scaling on")
        return cls(float(np.mean(steering_deg)), float(max(np.std(steering_deg), 1e-3)))

    @property
    def bounds_deg(self) -> tuple[float, float]:
        return self.mean_deg - 3 * self.std_deg, self.mean_deg + 3 * self.std_deg

    def normalise(self, steering_deg):
        lo, hi = self.bounds_deg
        return (np.clip(steering_deg, lo, hi) - self.mean_deg) / (3 * self.std_deg)

    def degrees(self, normalised):
        return np.asarray(normalised) * 3 * self.std_deg + self.mean_deg

    def to_dict(self) -> dict:
        return asdict(self)

    @classmethod
    def from_dict(cls, d: dict) -> LabelScaling:
        return cls(float(d["mean_deg"]), float(d["std_deg"]))


@dataclass(frozen=True)
class AugmentConfig:
    """Training augmentation, applied identically to the APS and event images."""

    max_scale: float = 0.1  # ± relative zoom
    max_rotation_deg: float = 5.0
    max_shift_px: float = 10.0
    max_brightness: float = 0.25  # APS gain 1 ± this
    flip_probability: float = 0.5  # horizontal flip, label negated


def augment(aps: np.ndarray, events: np.ndarray, steering: float, rng: np.random.Generator,
            cfg: AugmentConfig = AugmentConfig()) -> tuple[np.ndarray, np.ndarray, float]:
    """Random similarity transform + brightness + flip of one sample (uint8 H×W APS, uint8
    (C, H, W) event planes: counts or a representation's codes, warped with nearest neighbours
    so no value is invented). A horizontal flip mirrors the road, so the steering label flips sign."""
    h, w = aps.shape
    angle = rng.uniform(-cfg.max_rotation_deg, cfg.max_rotation_deg)
    scale = 1 + rng.uniform(-cfg.max_scale, cfg.max_scale)
    m = cv2.getRotationMatrix2D((w / 2, h / 2), angle, scale)
    m[:, 2] += rng.uniform(-cfg.max_shift_px, cfg.max_shift_px, 2)
    warp = lambda img, interp: cv2.warpAffine(img, m, (w, h), flags=interp, borderMode=cv2.BORDER_REFLECT)  # noqa: E731
    gain = 1 + rng.uniform(-cfg.max_brightness, cfg.max_brightness)
    aps_out = np.clip(warp(aps, cv2.INTER_LINEAR).astype(np.float32) * gain, 0, 255).astype(np.uint8)
    ev_out = np.stack([warp(events[c], cv2.INTER_NEAREST) for c in range(len(events))])
    if rng.random() < cfg.flip_probability:
        aps_out, ev_out, steering = aps_out[:, ::-1].copy(), ev_out[:, :, ::-1].copy(), -steering
    return aps_out, ev_out, steering
