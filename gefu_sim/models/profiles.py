"""Training profiles: named sets of values, one code path."""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass

from gefu_sim.config import ConfigError, require

# The backbones gefu_sim/models/backbones.py builds, named here so that validating a spec or a
# profile needs no torch (importing torch + torchvision takes ~5 s, which a typo should not cost).
RESNETS = ("resnet18", "resnet34", "resnet50")
TRANSFORMERS = ("vit_tiny", "vit_b_16", "swin_t")
BACKBONES = RESNETS + TRANSFORMERS


@dataclass(frozen=True)
class TrainProfile:
    name: str
    backbone: str  # resnet18 | resnet34 | resnet50 (PilotNet ignores it)
    input_size: int | None  # square resize of the 200×200 crop; None keeps 200
    batch_size: int
    lr: float
    weight_decay: float
    epochs: int
    patience: int  # early stopping: epochs without a better validation loss
    augment: bool = True
    bf16: str = "auto"  # auto (bf16 autocast + channels_last where the CPU has AMX/AVX512-bf16 or on CUDA) | on | off
    num_workers: int = 2
    max_train_samples: int | None = None  # subsample the training split per epoch (quick runs)

    def __post_init__(self) -> None:
        require(self.batch_size > 0 and self.epochs > 0 and self.patience > 0, "batch_size/epochs/patience",
                (self.batch_size, self.epochs, self.patience), "> 0")
        require(self.lr > 0 and self.weight_decay >= 0, "lr/weight_decay", (self.lr, self.weight_decay), "lr > 0, wd >= 0")
        require(self.bf16 in ("auto", "on", "off"), "bf16", self.bf16, "auto, on or off")

    def to_dict(self) -> dict:
        return dataclasses.asdict(self)


PROFILES = {
    # The paper and Maqueda et al.'s code: ResNet50 at 200×200, batch 32, Adam 1e-4, decay 1e-4, 100 epochs.
    "paper": TrainProfile("paper", "resnet50", None, 32, 1e-4, 1e-4, 100, 10),
    # Minutes on 2 CPU cores: ResNet18 on the crop resized to 64×64, a higher learning rate;
    # 6 epochs of 3,000 samples (~2.5 min for GEFU@1) so the quick study affords 3 training seeds.
    "quick": TrainProfile("quick", "resnet18", 64, 32, 1e-3, 1e-4, 6, 3, max_train_samples=3000),
}


# The backbone of policies whose spec says backbone = "transformer", per profile: torchvision's
# Swin-T for the paper profile, a small ViT that trains on 2 CPU cores for the quick one. (Kept
# outside TrainProfile so that checkpoints' recorded profiles, which the study compares, stay as
# they were.)
TRANSFORMER = {"paper": "swin_t", "quick": "vit_tiny"}


def get_profile(name: str, **overrides) -> TrainProfile:
    if name not in PROFILES:
        raise ConfigError(f"unknown profile {name!r}; choose one of {', '.join(PROFILES)}")
    return dataclasses.replace(PROFILES[name], **overrides) if overrides else PROFILES[name]
