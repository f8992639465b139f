"""A torch Dataset over a training cache: model inputs and normalised labels."""

from __future__ import annotations

import numpy as np
import torch
from torch.utils.data import Dataset

from gefu_sim.data.cache import Cache
from gefu_sim.data.protocol import AugmentConfig, augment
from gefu_sim.data.sequences import cache_segments, sequence_rows
from gefu_sim.sensors.inputs import InputSpec, build_input


class CacheDataset(Dataset):
    """Samples `indices` of a cache as (input float32 C×S×S, normalised label float32 (1,)).

    Inputs follow `spec` (strategy, crop within the cached crop, optional resize) with the
    cache's event scaling; labels use its label scaling. With `augment_cfg`, each item is
    augmented with a generator seeded by (seed, epoch, index), so runs are reproducible;
    call set_epoch() between epochs. frames K > 1: the item is the K windows ending at the
    sample (gefu_sim/data/sequences.py), stacked oldest first along channels (K·C × S × S),
    each augmented with the same transform; the label is the last window's.
    """

    def __init__(self, cache: Cache, indices: np.ndarray, spec: InputSpec, augment_cfg: AugmentConfig | None = None,
                 seed: int = 0, frames: int = 1) -> None:
        if spec.crop_height > cache.crop or spec.crop_width > cache.crop:
            raise ValueError(f"input crop {spec.crop_height}×{spec.crop_width} exceeds the cache's {cache.crop}×{cache.crop}")
        self.cache, self.indices, self.spec = cache, np.asarray(indices), spec
        self.augment_cfg, self.seed, self.epoch = augment_cfg, seed, 0
        self.frames = frames
        self.segments = cache_segments(cache) if frames > 1 else None

    def set_epoch(self, epoch: int) -> None:
        self.epoch = epoch

    def __len__(self) -> int:
        return len(self.indices)

    def rows(self, i: int) -> np.ndarray:
        """The cache rows one item of sample i reads, oldest first."""
        return np.array([i]) if self.segments is None else sequence_rows(self.segments, i, self.frames)

    def _frame(self, row: int, steering: float, key: tuple) -> tuple[np.ndarray, float]:
        aps, events = self.cache.sample(row, self.spec.event_source)
        if self.augment_cfg is not None:  # one generator state per item: every frame gets the same transform
            aps, events, steering = augment(aps, events, steering, np.random.default_rng(key), self.augment_cfg)
        return build_input(aps, events, self.cache.event_scaling, self.spec), steering

    def __getitem__(self, k: int):
        i = int(self.indices[k])
        key = (self.seed, self.epoch, i)
        frames = [self._frame(int(r), float(self.cache.steering_deg[i]), key) for r in self.rows(i)]
        x = frames[0][0] if len(frames) == 1 else np.concatenate([f[0] for f in frames])
        y = np.float32(self.cache.label_scaling.normalise(frames[-1][1]))
        return torch.from_numpy(x), torch.tensor([y])
