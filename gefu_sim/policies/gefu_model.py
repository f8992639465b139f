"""A trained GEFU/PilotNet checkpoint as a steering predictor: exactly the preprocessing its
metadata records (strategy, crop, resize, event scaling), the label scaling undone, degrees out."""

from __future__ import annotations

import copy
from pathlib import Path

import numpy as np
import torch

from gefu_sim.data.protocol import LabelScaling
from gefu_sim.errors import CheckpointError
from gefu_sim.models.checkpoint import load_checkpoint, require_meta
from gefu_sim.models.profiles import TrainProfile
from gefu_sim.models.train import default_device, use_bf16
from gefu_sim.sensors.inputs import EventScaling, InputSpec, build_input


def inference_precision(meta: dict, device: str | torch.device | None = None) -> str:
    """"bf16" or "fp32": what a checkpoint (its metadata) is run in here; bf16 where its profile
    asks for it or, with "auto", where bf16 pays (AMX / AVX512-bf16, CUDA). Part of the policy's
    fingerprint: rows of the two precisions differ by more than rounding and are not mixed."""
    try:
        profile = TrainProfile(**meta["profile"])
    except (KeyError, TypeError, ValueError):
        return "unknown"  # damaged metadata: loading the checkpoint names it
    return "bf16" if use_bf16(profile, default_device(device)) else "fp32"


class GefuModel:
    def __init__(self, checkpoint: str | Path, strategy: str | None = None, device: str | None = None) -> None:
        self.model, self.meta = load_checkpoint(checkpoint, strategy=strategy)
        self.device = default_device(device)
        self.model.to(self.device).to(memory_format=torch.channels_last)
        require_meta(checkpoint, self.meta, ("input", "window_ms", "event_scaling", "label_scaling", "profile"))
        try:
            self.spec = InputSpec(**self.meta["input"])
            self.event_scaling = EventScaling.from_dict(self.meta["event_scaling"])
            self.label_scaling = LabelScaling.from_dict(self.meta["label_scaling"])
            TrainProfile(**self.meta["profile"])
        except (TypeError, ValueError, KeyError, AttributeError) as exc:
            raise CheckpointError(f"{checkpoint}: its metadata is damaged ({exc}); retrain it with `gefu-sim train`") from None
        # Inference in bf16 runs a bf16 copy of the weights: autocast would cast every weight again on
        # every call, which at batch 1 costs more than the bf16 arithmetic saves (ResNet-18 at 64 px,
        # one thread: 13.7 ms under autocast, 6.5 ms with bf16 weights, 7.4 ms in fp32; batch 8: 13.5
        # against 31 ms fp32). The precision is the model's, at every batch size: one that changed
        # with the batch would make a row depend on how the episodes were grouped (a resumed run's
        # last episode, Ray, --envs 1), by more than rounding (2 % of the output on a ResNet-18).
        self.precision = inference_precision(self.meta, self.device)
        self._bf16_model = copy.deepcopy(self.model).to(torch.bfloat16) if self.precision == "bf16" else None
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
        model = self._bf16_model if self._bf16_model is not None else self.model
        if self._bf16_model is not None:
            x = x.to(torch.bfloat16)
        y = model(x).float().cpu().numpy()[:, 0]
        gate = getattr(model, "last_gate", None)
        self.last_gate = None if gate is None else gate.float().cpu().numpy()
        return self.label_scaling.degrees(y)
