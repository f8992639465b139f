"""A trained GEFU/PilotNet checkpoint as a steering predictor: exactly the preprocessing its
metadata records (strategy, crop, resize, event scaling), the label scaling undone, degrees out."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import torch

from gefu_sim.data.protocol import LabelScaling
from gefu_sim.models.checkpoint import load_checkpoint
from gefu_sim.models.profiles import TrainProfile
from gefu_sim.models.train import use_bf16
from gefu_sim.sensors.inputs import EventScaling, InputSpec, build_input


class GefuModel:
    def __init__(self, checkpoint: str | Path, strategy: str | None = None, device: str | None = None) -> None:
        self.model, self.meta = load_checkpoint(checkpoint, strategy=strategy)
        self.device = torch.device(device or ("cuda" if torch.cuda.is_available() else "cpu"))
        self.model.to(self.device).to(memory_format=torch.channels_last)
        self.spec = InputSpec(**self.meta["input"])
        self.event_scaling = EventScaling.from_dict(self.meta["event_scaling"])
        self.label_scaling = LabelScaling.from_dict(self.meta["label_scaling"])
        # bf16 autocast pays off for ResNet50 even at batch 1 (28 vs 43 ms, results/bench/models.json);
        # for the small quick-profile networks only from batches of 8 on.
        self._bf16 = use_bf16(TrainProfile(**self.meta["profile"]), self.device)
        self._bf16_min_batch = 1 if self.meta["backbone"] == "resnet50" else 8
        self.window_ms = float(self.meta["window_ms"])
        self.frames = int(self.meta.get("frames", 1))  # K inputs per prediction (Xu et al.'s FCN-LSTM), else 1
        self.last_gate: np.ndarray | None = None  # late fusion: the gate of the last predict_deg, (B,)

    def inputs(self, aps_u8: np.ndarray, counts: np.ndarray) -> np.ndarray:
        """One input from a full (260×346) or cached (200×200) APS frame and its event counts."""
        return build_input(aps_u8, counts, self.event_scaling, self.spec)

    @torch.no_grad()
    def predict_deg(self, inputs: np.ndarray) -> np.ndarray:
        """(B, K·C, S, S) inputs (K frames oldest first; K = 1 but for Xu et al.'s model) → (B,)
        steering-wheel angles in degrees (ISO, + = left)."""
        x = torch.from_numpy(np.ascontiguousarray(inputs)).to(self.device).contiguous(memory_format=torch.channels_last)
        bf16 = self._bf16 and len(x) >= self._bf16_min_batch
        with torch.autocast(self.device.type, dtype=torch.bfloat16, enabled=bf16):
            y = self.model(x).float().cpu().numpy()[:, 0]
        gate = getattr(self.model, "last_gate", None)
        self.last_gate = None if gate is None else gate.float().cpu().numpy()
        return self.label_scaling.degrees(y)
