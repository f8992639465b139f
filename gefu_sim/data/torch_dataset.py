"""A torch Dataset over a training cache: model inputs and normalised labels."""

from __future__ import annotations

import numpy as np
import torch
from torch.utils.data import Dataset

from gefu_sim.data.cache import Cache
from gefu_sim.data.protocol import AugmentConfig, augment
from gefu_sim.sensors.inputs import InputSpec, build_input


class CacheDataset(Dataset):
    """Samples `indices` of a cache as (input float32 C×S×S, normalised label float32 (1,)).

    Inputs follow `spec` (strategy, crop within the cached crop, optional resize) with the
    cache's event scaling; labels use its label scaling. With `augment_cfg`, each item is
    augmented with a generator seeded by (seed, epoch, index), so runs are reproducible;
    call set_epoch() between epochs.
    """

    def __init__(self, cache: Cache, indices: np.ndarray, spec: InputSpec, augment_cfg: AugmentConfig | None = None,
                 seed: int = 0) -> None:
        if spec.crop_height > cache.crop or spec.crop_width > cache.crop:
            raise ValueError(f"input crop {spec.crop_height}×{spec.crop_width} exceeds the cache's {cache.crop}×{cache.crop}")
        self.cache, self.indices, self.spec = cache, np.asarray(indices), spec
        self.augment_cfg, self.seed, self.epoch = augment_cfg, seed, 0

    def set_epoch(self, epoch: int) -> None:
        self.epoch = epoch

    def __len__(self) -> int:
        return len(self.indices)

    def __getitem__(self, k: int):
        i = int(self.indices[k])
        aps, events = self.cache.sample(i)
        steering = float(self.cache.steering_deg[i])
        if self.augment_cfg is not None:
            rng = np.random.default_rng((self.seed, self.epoch, i))
            aps, events, steering = augment(aps, events, steering, rng, self.augment_cfg)
        x = build_input(aps, events, self.cache.event_scaling, self.spec)
        y = np.float32(self.cache.label_scaling.normalise(steering))
        return torch.from_numpy(x), torch.tensor([y])
