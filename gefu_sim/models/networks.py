"""GEFU@1, GEFU@2, fusion at other depths, Xu et al.'s FCN-LSTM and PilotNet, on torchvision
backbones (gefu_sim/models/backbones.py: ResNets, ViTs, Swin).

GEFU@1: backbone → global average pooling → FC 1024 → ReLU → FC 1 (one 3-channel image).
GEFU@2: two backbones (the grayscale image, the event image), pooled features concatenated
before the same head; its input is the 6-channel "dbl" stack (channels 0–2, then 3–5).
mid: two ResNet stems fused at layer2 (1×1 convolution), one shared layer3–layer4.
late: two GEFU@1 regressors mixed by a learned input-dependent gate in [0, 1].
xu: K frames through a dilated ResNet encoder, an LSTM over their pooled features.
PilotNet (Bojarski et al. 2016): five convolutions (24, 36, 48 at 5×5 stride 2; 64, 64 at
3×3), FC 100 → 50 → 10 → 1, on the grayscale image.
"""

from __future__ import annotations

from pathlib import Path

import torch
from torch import nn

from gefu_sim.config import ConfigError
from gefu_sim.models.backbones import BACKBONES, ResNetStem, ResNetTail, input_size_for, trunk
from gefu_sim.sensors.inputs import EVENT_SOURCE

ARCHITECTURES = ("gefu1", "gefu2", "mid", "late", "xu", "pilotnet")
HEAD_UNITS = 1024
GATE_UNITS = 64
LSTM_UNITS = 128


def regression_head(in_features: int) -> nn.Sequential:
    return nn.Sequential(nn.Linear(in_features, HEAD_UNITS), nn.ReLU(inplace=True), nn.Linear(HEAD_UNITS, 1))


class GEFU1(nn.Module):
    def __init__(self, backbone: str = "resnet50", imagenet_weights: str | Path | None = None, input_size: int = 224,
                 in_channels: int = 3) -> None:
        super().__init__()
        self.backbone, width = trunk(backbone, imagenet_weights, input_size, in_channels=in_channels)
        self.head = regression_head(width)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """x: (B, C, S, S) in [0, 1] (C = 3, or the temporal inputs' 5-6) → (B, 1) normalised steering."""
        return self.head(self.backbone(x))


class GEFU2(nn.Module):
    def __init__(self, backbone: str = "resnet50", imagenet_weights: str | Path | None = None, input_size: int = 224) -> None:
        super().__init__()
        self.aps_backbone, width = trunk(backbone, imagenet_weights, input_size)
        self.dvs_backbone, _ = trunk(backbone, imagenet_weights, input_size)
        self.head = regression_head(2 * width)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """x: (B, 6, S, S): grayscale ×3, then ON, OFF, 0 → (B, 1)."""
        return self.head(torch.cat([self.aps_backbone(x[:, :3]), self.dvs_backbone(x[:, 3:])], dim=1))


class GEFUMid(nn.Module):
    """Fusion in the middle of the network: a grayscale and an event ResNet stem (through
    layer2, stride 8), their feature maps concatenated and mixed by a 1×1 convolution back to
    one stem's width, then one shared layer3–layer4, pooling and the GEFU head."""

    def __init__(self, backbone: str = "resnet50", imagenet_weights: str | Path | None = None, input_size: int = 224) -> None:
        super().__init__()
        if not backbone.startswith("resnet"):
            raise ConfigError(f"mid fusion splits a ResNet at layer2; {backbone!r} has no such stage")
        self.aps_stem, self.dvs_stem = ResNetStem(backbone, imagenet_weights), ResNetStem(backbone, imagenet_weights)
        c = self.aps_stem.channels
        self.mix = nn.Sequential(nn.Conv2d(2 * c, c, 1, bias=False), nn.BatchNorm2d(c), nn.ReLU(inplace=True))
        self.tail = ResNetTail(backbone, imagenet_weights)
        self.head = regression_head(self.tail.width)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """x: (B, 6, S, S) as GEFU2's → (B, 1)."""
        return self.head(self.tail(self.mix(torch.cat([self.aps_stem(x[:, :3]), self.dvs_stem(x[:, 3:])], dim=1))))


class GEFULate(nn.Module):
    """Fusion of decisions: two complete GEFU@1 regressors (grayscale, events) whose outputs are
    mixed by a learned, input-dependent gate g ∈ [0, 1] (a small head on both pooled features):
    y = g·y_aps + (1 − g)·y_dvs. `last_gate` holds the last forward's g, (B,), for logging (how
    much the model trusts the frames over the events)."""

    def __init__(self, backbone: str = "resnet50", imagenet_weights: str | Path | None = None, input_size: int = 224) -> None:
        super().__init__()
        self.aps, self.dvs = (GEFU1(backbone, imagenet_weights, input_size) for _ in range(2))
        width = self.aps.head[0].in_features
        self.gate = nn.Sequential(nn.Linear(2 * width, GATE_UNITS), nn.ReLU(inplace=True), nn.Linear(GATE_UNITS, 1),
                                  nn.Sigmoid())
        self.last_gate: torch.Tensor | None = None

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """x: (B, 6, S, S) as GEFU2's → (B, 1)."""
        fa, fd = self.aps.backbone(x[:, :3]), self.dvs.backbone(x[:, 3:])
        g = self.gate(torch.cat([fa, fd], dim=1))
        self.last_gate = g.detach()[:, 0]
        return g * self.aps.head(fa) + (1 - g) * self.dvs.head(fd)


class XuFCNLSTM(nn.Module):
    """Xu et al. 2017 (FCN-LSTM), the driving-model half: a fully convolutional ResNet encoder
    (layer4 dilated instead of strided) pools each of the last K frames' features, an LSTM runs
    over them oldest first, and a linear layer regresses the steering from its last state.
    Their side task (semantic segmentation) needs labels gefu-sim does not have."""

    def __init__(self, backbone: str = "resnet50", imagenet_weights: str | Path | None = None, input_size: int = 224,
                 frames: int = 4) -> None:
        super().__init__()
        if frames < 1:
            raise ConfigError(f"xu needs at least 1 frame per sample, got {frames}")
        self.frames = frames
        self.encoder, width = trunk(backbone, imagenet_weights, input_size, dilate_last=True)
        self.lstm = nn.LSTM(width, LSTM_UNITS, batch_first=True)
        self.head = nn.Linear(LSTM_UNITS, 1)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """x: (B, 3K, S, S), K frames of 3 channels, oldest first → (B, 1)."""
        b, c, h, w = x.shape
        if c != 3 * self.frames:
            raise ValueError(f"xu with K = {self.frames} takes {3 * self.frames} channels, got {c}")
        feats = self.encoder(x.reshape(b * self.frames, 3, h, w)).reshape(b, self.frames, -1)
        out, _ = self.lstm(feats)
        return self.head(out[:, -1])


class PilotNet(nn.Module):
    def __init__(self) -> None:
        super().__init__()
        chans = [(3, 24, 5, 2), (24, 36, 5, 2), (36, 48, 5, 2), (48, 64, 3, 1), (64, 64, 3, 1)]
        layers = []
        for cin, cout, k, s in chans:
            layers += [nn.Conv2d(cin, cout, k, stride=s), nn.ELU()]
        self.features = nn.Sequential(*layers, nn.AdaptiveAvgPool2d((1, 18)))  # 1×18 as at PilotNet's 66×200
        self.head = nn.Sequential(nn.Flatten(), nn.Linear(64 * 18, 100), nn.ELU(), nn.Linear(100, 50), nn.ELU(),
                                  nn.Linear(50, 10), nn.ELU(), nn.Linear(10, 1))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.head(self.features(x))


def build_model(architecture: str, backbone: str, imagenet_weights: str | Path | None = None, input_size: int = 224,
                frames: int = 4, in_channels: int = 3) -> nn.Module:
    """The network of an architecture; input_size: the square input (ViTs fix it; the others
    accept any), frames: the sequence length K of `xu`, in_channels: the input's channels
    (`input_channels`; only GEFU@1 takes other than 3 per image)."""
    size = input_size_for(backbone, input_size) if backbone in BACKBONES else input_size
    if in_channels != 3 and architecture != "gefu1":
        raise ConfigError(f"{architecture} takes 3-channel images, not {in_channels} channels")
    if architecture == "gefu1":
        return GEFU1(backbone, imagenet_weights, size, in_channels)
    if architecture == "gefu2":
        return GEFU2(backbone, imagenet_weights, size)
    if architecture == "mid":
        return GEFUMid(backbone, imagenet_weights, size)
    if architecture == "late":
        return GEFULate(backbone, imagenet_weights, size)
    if architecture == "xu":
        return XuFCNLSTM(backbone, imagenet_weights, size, frames)
    if architecture == "pilotnet":
        return PilotNet()
    raise ConfigError(f"unknown architecture {architecture!r}; choose one of {', '.join(ARCHITECTURES)}")


def input_channels(architecture: str, spec_channels: int) -> int:
    """build_model's in_channels for an input spec's channel count: GEFU@1 reads the whole stack
    (3, or 5-6 for the temporal event inputs); the two-image networks split 6 into 3 + 3."""
    return spec_channels if architecture == "gefu1" else 3


def architecture_for(strategy: str, model: str = "gefu") -> str:
    """The network a policy's (model, input strategy) pair needs."""
    if model != "gefu" and strategy in EVENT_SOURCE:  # the temporal event inputs
        raise ConfigError(f"the {strategy} input feeds a GEFU@1 network (model gefu), not {model!r}")
    if model == "pilotnet":
        if strategy != "aps":
            raise ConfigError(f"PilotNet takes the grayscale image (strategy aps), not {strategy!r}")
        return "pilotnet"
    if model in ("mid", "late"):
        if strategy != "dbl":
            raise ConfigError(f"{model} fusion takes both images (strategy dbl), not {strategy!r}")
        return model
    if model == "xu":
        if strategy != "aps":
            raise ConfigError(f"Xu et al.'s FCN-LSTM takes grayscale frames (strategy aps), not {strategy!r}")
        return "xu"
    return "gefu2" if strategy == "dbl" else "gefu1"


def count_parameters(model: nn.Module) -> int:
    return sum(p.numel() for p in model.parameters())
