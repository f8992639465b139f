"""Policy specs: policies/<name>.toml names the policy type, model, input strategy, profile,
checkpoint location and the data it is trained on."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

from gefu_sim.config import from_table, load_toml, require
from gefu_sim.models.profiles import BACKBONES, PROFILES, TRANSFORMER
from gefu_sim.paths import shown_path, spec_names, spec_path, workspace
from gefu_sim.sensors.inputs import STRATEGIES

TYPES = ("gefu", "expert", "straight", "sb3")
MODELS = ("gefu", "mid", "late", "xu", "pilotnet")


@dataclass(frozen=True)
class PolicySpec:
    name: str
    type: str
    description: str
    model: str = "gefu"  # gefu (GEFU@1/@2 by strategy) | mid | late (fusion depths, dbl) | xu (FCN-LSTM, aps) | pilotnet
    strategy: str = "cmb"  # gefu_sim.sensors.inputs.STRATEGIES
    backbone: str = "profile"  # the profile's CNN | transformer (the profile's: vit_tiny, swin_t) | a backbone name
    frames: int = 4  # xu only: the K frames (policy steps, 50 ms apart) its LSTM reads
    profile: str = "quick"
    checkpoint: str = "checkpoints/{name}_{profile}.safetensors"  # relative to the current folder
    data: str = "sim"  # "sim": gefu-sim's own recordings (built on demand), or a cache path
    algo: str = "ppo"  # sb3 only
    obs: str = "state"  # sb3 only: state | aps | dvs
    source: str = "<built in>"

    def __post_init__(self) -> None:
        require(self.type in TYPES, "type", self.type, f"one of {', '.join(TYPES)}")
        require(self.model in MODELS, "model", self.model, f"one of {', '.join(MODELS)}")
        require(self.backbone in ("profile", "transformer", *BACKBONES), "backbone", self.backbone,
                f"profile, transformer or one of {', '.join(BACKBONES)}")
        require(isinstance(self.frames, int) and 1 <= self.frames <= 32, "frames", self.frames, "an integer in [1, 32]")
        require(self.strategy in STRATEGIES, "strategy", self.strategy, f"one of {', '.join(STRATEGIES)}")
        require(self.model != "pilotnet" or self.strategy == "aps", "strategy", self.strategy, "aps for PilotNet")
        require(self.obs in ("state", "aps", "dvs"), "obs", self.obs, "state, aps or dvs")
        require(self.profile in PROFILES, "profile", self.profile, f"one of {', '.join(PROFILES)}")
        require(self.algo == "ppo", "algo", self.algo, "ppo (the only algorithm gefu-sim trains)")
        try:  # the checkpoint template may name {name} and {profile}, nothing else
            self.checkpoint.format(name=self.name, profile=self.profile)
        except (KeyError, IndexError, ValueError, AttributeError):
            require(False, "checkpoint", self.checkpoint, "a path that uses only {name} and {profile}")

    def backbone_for(self, profile) -> str:
        """The backbone this policy trains with under a TrainProfile (PilotNet: none)."""
        if self.model == "pilotnet":
            return "none"
        if self.backbone == "transformer":
            return TRANSFORMER.get(profile.name, "swin_t")
        return profile.backbone if self.backbone == "profile" else self.backbone

    @property
    def sequence_frames(self) -> int:
        """Frames per model input: K for Xu et al.'s FCN-LSTM, 1 for every other model."""
        return self.frames if self.model == "xu" else 1

    @property
    def learned(self) -> bool:
        return self.type in ("gefu", "sb3")

    def checkpoint_path(self, profile: str | None = None, root: Path | None = None, training_seed: int = 0) -> Path:
        """The checkpoint file; a relative spec path is taken from `root` (default: the current
        folder). Training seed k > 0 (a study's further seeds) is <stem>_seed<k><suffix> beside it."""
        path = Path(self.checkpoint.format(name=self.name, profile=profile or self.profile))
        if training_seed:
            path = path.with_name(f"{path.stem}_seed{training_seed}{path.suffix}")
        return path if path.is_absolute() else (root or workspace()) / path


def policy_names() -> list[str]:
    return spec_names("policies")


def load_policy_spec(name_or_path: str | Path) -> PolicySpec:
    path = spec_path("policies", name_or_path)
    shown = shown_path(path)
    table = load_toml(path)
    table.setdefault("name", path.stem)
    return from_table(PolicySpec, {**table, "source": shown}, shown)
