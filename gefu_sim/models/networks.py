"""GEFU@1, GEFU@2 and PilotNet, with torchvision ResNet backbones.

GEFU@1: backbone → global average pooling → FC 1024 → ReLU → FC 1 (one 3-channel image).
GEFU@2: two backbones (the grayscale image, the event image), pooled features concatenated
before the same head; its input is the 6-channel "dbl" stack (channels 0–2, then 3–5).
PilotNet (Bojarski et al. 2016): five convolutions (24, 36, 48 at 5×5 stride 2; 64, 64 at
3×3), FC 100 → 50 → 10 → 1, on the grayscale image.
"""

from __future__ import annotations

from pathlib import Path

import torch
import torchvision
from torch import nn

from gefu_sim.config import ConfigError

BACKBONES = ("resnet18", "resnet34", "resnet50")
ARCHITECTURES = ("gefu1", "gefu2", "pilotnet")
HEAD_UNITS = 1024


def load_imagenet_weights(model: nn.Module, path: str | Path) -> None:
    """Initialise a torchvision ResNet from a user-supplied ImageNet state dict (.pth from
    torchvision's model zoo, or .safetensors). Loaded with weights_only (no code execution);
    the classifier `fc.*` is dropped."""
    path = Path(path)
    if not path.exists():
        raise FileNotFoundError(f"{path}: ImageNet weights file not found")
    if path.suffix == ".safetensors":
        from safetensors.torch import load_file

        state = load_file(str(path))
    else:
        state = torch.load(path, map_location="cpu", weights_only=True)
    state = {k: v for k, v in state.items() if not k.startswith("fc.")}
    missing, unexpected = model.load_state_dict(state, strict=False)
    missing = [k for k in missing if not k.startswith("fc.")]
    if missing or unexpected:
        raise ValueError(f"{path}: does not match {type(model).__name__} (missing {missing[:3]}, unexpected {unexpected[:3]})")


def resnet_trunk(name: str, imagenet_weights: str | Path | None = None) -> tuple[nn.Module, int]:
    """A torchvision ResNet without its classifier; returns (module → pooled features, width)."""
    if name not in BACKBONES:
        raise ConfigError(f"unknown backbone {name!r}; choose one of {', '.join(BACKBONES)}")
    net = getattr(torchvision.models, name)(weights=None)
    if imagenet_weights:
        load_imagenet_weights(net, imagenet_weights)
    width = net.fc.in_features
    net.fc = nn.Identity()  # torchvision's forward already pools (AdaptiveAvgPool2d) and flattens
    return net, width


def regression_head(in_features: int) -> nn.Sequential:
    return nn.Sequential(nn.Linear(in_features, HEAD_UNITS), nn.ReLU(inplace=True), nn.Linear(HEAD_UNITS, 1))


class GEFU1(nn.Module):
    def __init__(self, backbone: str = "resnet50", imagenet_weights: str | Path | None = None) -> None:
        super().__init__()
        self.backbone, width = resnet_trunk(backbone, imagenet_weights)
        self.head = regression_head(width)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """x: (B, 3, S, S) in [0, 1] → (B, 1) normalised steering."""
        return self.head(self.backbone(x))


class GEFU2(nn.Module):
    def __init__(self, backbone: str = "resnet50", imagenet_weights: str | Path | None = None) -> None:
        super().__init__()
        self.aps_backbone, width = resnet_trunk(backbone, imagenet_weights)
        self.dvs_backbone, _ = resnet_trunk(backbone, imagenet_weights)
        self.head = regression_head(2 * width)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """x: (B, 6, S, S): grayscale ×3, then ON, OFF, 0 → (B, 1)."""
        return self.head(torch.cat([self.aps_backbone(x[:, :3]), self.dvs_backbone(x[:, 3:])], dim=1))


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


def build_model(architecture: str, backbone: str, imagenet_weights: str | Path | None = None) -> nn.Module:
    if architecture == "gefu1":
        return GEFU1(backbone, imagenet_weights)
    if architecture == "gefu2":
        return GEFU2(backbone, imagenet_weights)
    if architecture == "pilotnet":
        return PilotNet()
    raise ConfigError(f"unknown architecture {architecture!r}; choose one of {', '.join(ARCHITECTURES)}")


def architecture_for(strategy: str, model: str = "gefu") -> str:
    """The network a policy's (model, input strategy) pair needs."""
    if model == "pilotnet":
        if strategy != "aps":
            raise ConfigError(f"PilotNet takes the grayscale image (strategy aps), not {strategy!r}")
        return "pilotnet"
    return "gefu2" if strategy == "dbl" else "gefu1"


def count_parameters(model: nn.Module) -> int:
    return sum(p.numel() for p in model.parameters())
