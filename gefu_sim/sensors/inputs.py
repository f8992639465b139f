"""GEFU model inputs: normalisation, crop/resize and the paper's input strategies.

Strategies (channels of the float32 C×S×S tensor, values in [0, 1]):
  aps      grayscale ×3                                         (GEFU@1 APS)
  dvs      ON, OFF, zeros                                       (GEFU@1 DVS)
  cmb      ON, OFF, grayscale                                   (GEFU@1 CMB)
  dbl      grayscale ×3  then  ON, OFF, zeros  (6 channels; the two backbones of GEFU@2)
  maqueda  0.5 + 0.5·(ON/sup − OFF/sup) ×3  (Maqueda et al. 2018, shifted from [−1, 1] to [0, 1])
Temporal event representations (gefu_sim/sensors/event_representations.py), which keep the
order of events inside the window:
  dvs_voxel        5 voxel-grid bins, each 0.5 + 0.5·clip(V/s, −1, 1), s = (on_sup + off_sup)/2
                   (5 channels; bins are stored up to ±7.9 events, so with s ≈ 13 they span ~[0.2, 0.8])
  cmb_voxel        the 5 voxel bins, grayscale                                          (6 channels, one backbone)
  dvs_timesurface  ON surface, OFF surface, zeros (exponential decay, τ = 50 ms)

The event argument of build_input is the strategy's EVENT_SOURCE: ON/OFF counts (2×H×W) for the
histogram strategies, the stored uint8 codes of the voxel grid (5×H×W) or time surface (2×H×W)
for the temporal ones.
"""

from __future__ import annotations

import json
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Literal

import cv2
import numpy as np

from gefu_sim.atomic import atomic_write_text
from gefu_sim.config import ConfigError
from gefu_sim.sensors.event_representations import REPRESENTATIONS, decode_time_surface, decode_voxel

STRATEGIES = ("aps", "dvs", "cmb", "dbl", "maqueda", "dvs_voxel", "cmb_voxel", "dvs_timesurface")
Strategy = Literal["aps", "dvs", "cmb", "dbl", "maqueda", "dvs_voxel", "cmb_voxel", "dvs_timesurface"]
# What a strategy reads of the events: "counts" (the window's histogram) or a representation
EVENT_SOURCE = {"dvs_voxel": "voxel", "cmb_voxel": "voxel", "dvs_timesurface": "time_surface"}
CHANNELS = {"dbl": 6, "dvs_voxel": REPRESENTATIONS["voxel"], "cmb_voxel": REPRESENTATIONS["voxel"] + 1}


def event_source(strategy: str) -> str:
    """"counts", "voxel" or "time_surface": the event data a strategy's inputs are built from."""
    return EVENT_SOURCE.get(strategy, "counts")


@dataclass(frozen=True)
class EventScaling:
    """3-sigma scaling: counts divided by `sup` = mean + 3·std of the non-zero counts."""

    on_sup: float
    off_sup: float

    def __post_init__(self) -> None:
        if not (self.on_sup > 0 and self.off_sup > 0):
            raise ConfigError(f"EventScaling sups must be > 0, got {self.on_sup}, {self.off_sup}")

    def to_dict(self) -> dict:
        return asdict(self)

    @classmethod
    def from_dict(cls, d: dict) -> EventScaling:
        return cls(on_sup=float(d["on_sup"]), off_sup=float(d["off_sup"]))

    def save(self, path: str | Path) -> None:
        atomic_write_text(path, json.dumps(self.to_dict(), indent=2))

    @classmethod
    def load(cls, path: str | Path) -> EventScaling:
        return cls.from_dict(json.loads(Path(path).read_text()))


class EventStatsAccumulator:
    """Streaming mean/std of non-zero ON and OFF counts over many (2, H, W) frames."""

    def __init__(self) -> None:
        self._n = np.zeros(2)
        self._sum = np.zeros(2)
        self._sumsq = np.zeros(2)

    def update(self, counts: np.ndarray) -> None:
        """Add one (2, H, W) frame or a batch (N, 2, H, W) of count frames."""
        for c in range(2):
            plane = counts[..., c, :, :]
            nz = plane[plane > 0].astype(np.int64)
            self._n[c] += nz.size
            self._sum[c] += float(nz.sum())
            self._sumsq[c] += float(np.square(nz).sum())

    def finish(self) -> EventScaling:
        n = np.maximum(self._n, 1)
        mean = self._sum / n
        std = np.sqrt(np.maximum(self._sumsq / n - mean**2, 0.0))
        sup = np.where(self._n > 0, mean + 3 * std, 1.0)
        return EventScaling(on_sup=float(max(sup[0], 1.0)), off_sup=float(max(sup[1], 1.0)))


@dataclass(frozen=True)
class InputSpec:
    """How a model sees the sensors: strategy, crop (pixels) and optional square resize."""

    strategy: Strategy = "cmb"
    crop_height: int = 200
    crop_width: int = 200
    crop_anchor: Literal["center", "top"] = "center"  # "top" keeps rows 0..H-1 as Maqueda's code
    size: int | None = None  # output side in pixels; None keeps the crop size

    def __post_init__(self) -> None:
        if self.strategy not in STRATEGIES:
            raise ConfigError(f"unknown input strategy {self.strategy!r}; choose one of {', '.join(STRATEGIES)}")
        if self.crop_height <= 0 or self.crop_width <= 0 or (self.size is not None and self.size <= 0):
            raise ConfigError(f"crop and size must be positive, got {self.crop_height}×{self.crop_width}, {self.size}")
        if self.crop_anchor not in ("center", "top"):
            raise ConfigError(f"crop_anchor must be 'center' or 'top', got {self.crop_anchor!r}")

    @property
    def channels(self) -> int:
        return CHANNELS.get(self.strategy, 3)

    @property
    def event_source(self) -> str:
        return event_source(self.strategy)

    @property
    def output_hw(self) -> tuple[int, int]:
        return (self.size, self.size) if self.size else (self.crop_height, self.crop_width)


def crop(image: np.ndarray, height: int, width: int, anchor: str = "center") -> np.ndarray:
    """Crop the last two axes (H, W) to height×width; returns a view."""
    h, w = image.shape[-2:]
    if height > h or width > w:
        raise ValueError(f"crop {height}×{width} is larger than the image {h}×{w}")
    top = 0 if anchor == "top" else (h - height) // 2
    left = (w - width) // 2
    return image[..., top : top + height, left : left + width]


def _resize(planes: np.ndarray, size: int) -> np.ndarray:
    """Area-resize a C×H×W float32 stack to C×size×size (OpenCV takes ≤ 4 channels a call)."""
    parts = []
    for c0 in range(0, planes.shape[0], 3):
        hwc = np.ascontiguousarray(planes[c0 : c0 + 3].transpose(1, 2, 0))
        out = cv2.resize(hwc, (size, size), interpolation=cv2.INTER_AREA)
        parts.append(out.reshape(size, size, -1).transpose(2, 0, 1))
    return np.concatenate(parts)


def _temporal_planes(gray: np.ndarray, codes: np.ndarray, scaling: EventScaling, strategy: str) -> tuple:
    if strategy == "dvs_timesurface":
        ts = decode_time_surface(codes)
        return ts[0], ts[1], np.zeros_like(gray)
    s = np.float32(2.0 / (scaling.on_sup + scaling.off_sup))
    bins = 0.5 + 0.5 * np.clip(decode_voxel(codes) * s, -1.0, 1.0)
    return (*bins, gray) if strategy == "cmb_voxel" else tuple(bins)


def _histogram_planes(gray: np.ndarray, counts: np.ndarray, scaling: EventScaling, strategy: str) -> tuple:
    ev = counts.astype(np.float32)
    on = np.minimum(ev[0] * np.float32(1 / scaling.on_sup), 1.0)
    off = np.minimum(ev[1] * np.float32(1 / scaling.off_sup), 1.0)
    if strategy == "maqueda":
        diff = 0.5 + 0.5 * (on - off)
        return diff, diff, diff
    zeros = np.zeros_like(gray)
    return {
        "aps": (gray, gray, gray),
        "dvs": (on, off, zeros),
        "cmb": (on, off, gray),
        "dbl": (gray, gray, gray, on, off, zeros),
    }[strategy]


def build_input(aps_u8: np.ndarray, events: np.ndarray, scaling: EventScaling, spec: InputSpec) -> np.ndarray:
    """One model input, float32 C×S×S in [0, 1], from an APS frame (H×W uint8) and the window's
    events as the strategy's EVENT_SOURCE reads them: ON/OFF counts (2×H×W, ON then OFF), or
    the uint8 codes of its voxel grid (5×H×W) or time surface (2×H×W)."""
    gray = crop(aps_u8, spec.crop_height, spec.crop_width, spec.crop_anchor).astype(np.float32) * np.float32(1 / 255)
    ev = crop(events, spec.crop_height, spec.crop_width, spec.crop_anchor)
    source = spec.event_source
    if source == "counts":
        planes = _histogram_planes(gray, ev, scaling, spec.strategy)
    else:
        if ev.shape[0] != REPRESENTATIONS[source]:
            raise ValueError(f"{spec.strategy} reads {REPRESENTATIONS[source]} {source} planes, got {ev.shape[0]}")
        planes = _temporal_planes(gray, ev, scaling, spec.strategy)
    out = np.stack(planes)
    if spec.size and out.shape[-2:] != (spec.size, spec.size):
        out = _resize(out, spec.size)
    return out.astype(np.float32, copy=False)
