"""A trained GEFU/PilotNet checkpoint as a steering predictor: exactly the preprocessing its
metadata records (strategy, crop, resize, event scaling), the label scaling undone, degrees out."""

from __future__ import annotations

import copy
from pathlib import Path

import numpy as np
import torch

from gefu_sim.data.protocol import LabelScaling
from gefu_sim.models.checkpoint import load_checkpoint
from gefu_sim.models.profiles import TrainProfile
from gefu_sim.models.train import default_device, use_bf16
from gefu_sim.sensors.inputs import EventScaling, InputSpec, build_input


class GefuModel:
    def __init__(self, checkpoint: str | Path, strategy: str | None = None, device: str | None = None) -> None:
        self.model, self.meta = load_checkpoint(checkpoint, strategy=strategy)
        self.device = default_device(device)
        self.model.to(self.device).to(memory_format=torch.channels_last)
        self.spec = InputSpec(**self.meta["input"])
        self.event_scaling = EventScaling.from_dict(self.meta["event_scaling"])
        self.label_scaling = LabelScaling.from_dict(self.meta["label_scaling"])
        # Inference in bf16 runs a bf16 copy of the weights: autocast would cast every weight again on
        # every call, which at batch 1 costs more than the bf16 arithmetic saves (ResNet-18 at 64 px,
        # one thread: 13.7 ms under autocast, 6.5 ms with bf16 weights, 7.4 ms in fp32; batch 8: 13.5
        # against 31 ms fp32). Where bf16 pays (AMX / AVX512-bf16, CUDA): ResNet-50 from batch 1 on,
        # the small quick-profile networks from batch 2 (at batch 1 with two threads fp32 is faster).
        bf16 = use_bf16(TrainProfile(**self.meta["profile"]), self.device)
        self._bf16_min_batch = 1 if self.meta["backbone"] == "resnet50" else 2
        self._bf16_model = copy.deepcopy(self.model).to(torch.bfloat16) if bf16 else None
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
        model = self._bf16_model if self._bf16_model is not None and len(x) >= self._bf16_min_batch else self.model
        if model is self._bf16_model:
            x = x.to(torch.bfloat16)
        y = model(x).float().cpu().numpy()[:, 0]
        gate = getattr(model, "last_gate", None)
        self.last_gate = None if gate is None else gate.float().cpu().numpy()
        return self.label_scaling.degrees(y)
