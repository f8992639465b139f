"""Checkpoints: safetensors weights with the JSON metadata in the file's own header (and a
readable copy beside it as .json). Never pickle.

Metadata: strategy, model, architecture, backbone, input spec, window, event and label
scaling, data fingerprint, conditions, the resolved training profile, the git commit.
"""

from __future__ import annotations

import json
import subprocess
from pathlib import Path

import torch
from safetensors import safe_open
from safetensors.torch import save_file

from gefu_sim.atomic import atomic_path, atomic_write_text
from gefu_sim.errors import CheckpointError
from gefu_sim.models.networks import build_model, input_channels
from gefu_sim.sensors.inputs import InputSpec

FORMAT = "gefu-sim checkpoint v1"


def git_commit(root: Path = Path(__file__).resolve().parents[2]) -> str:
    try:
        out = subprocess.run(["git", "rev-parse", "HEAD"], cwd=root, capture_output=True, text=True, timeout=5)
        # Changed outputs under results/ do not make the code dirty.
        dirty = subprocess.run(["git", "status", "--porcelain", "--untracked-files=no", "--", ".", ":!results"],
                               cwd=root, capture_output=True, text=True, timeout=5).stdout.strip()
        return out.stdout.strip() + ("+dirty" if dirty else "") if out.returncode == 0 else "unknown"
    except (OSError, subprocess.SubprocessError):
        return "unknown"


def save_tensors(path: Path, tensors: dict[str, torch.Tensor], meta: dict) -> None:
    """Atomic write of tensors + metadata (header) and the .json sidecar."""
    contiguous = {k: v.detach().contiguous().cpu() for k, v in tensors.items()}
    with atomic_path(path) as tmp:
        save_file(contiguous, str(tmp), metadata={"gefu": json.dumps(meta)})
    atomic_write_text(path.with_suffix(".json"), json.dumps(meta, indent=2))


def read_meta(path: str | Path) -> dict:
    path = Path(path)
    if not path.exists():
        raise CheckpointError(f"{path}: checkpoint not found")
    try:
        with safe_open(str(path), framework="pt") as f:
            meta = f.metadata() or {}
    except Exception as exc:  # safetensors raises its own error types for corrupt headers
        raise CheckpointError(f"{path}: not a readable safetensors checkpoint ({exc})") from None
    if "gefu" not in meta:
        raise CheckpointError(f"{path}: safetensors file without gefu-sim metadata")
    try:
        value = json.loads(meta["gefu"])
    except json.JSONDecodeError:
        raise CheckpointError(f"{path}: its gefu-sim metadata is not valid JSON (a damaged file); retrain it or "
                              f"restore it from a copy") from None
    if not isinstance(value, dict):
        raise CheckpointError(f"{path}: its gefu-sim metadata is not a JSON object (a damaged file); retrain it or "
                              f"restore it from a copy")
    return value


def require_meta(path: str | Path, meta: dict, keys: tuple[str, ...]) -> None:
    """A checkpoint's metadata must hold `keys`; one without them is damaged (or not a GEFU
    checkpoint) and is named in one line, not a KeyError."""
    missing = [k for k in keys if k not in meta]
    if missing:
        raise CheckpointError(f"{path}: its metadata lacks {', '.join(missing)} (a damaged file, or not a GEFU "
                              f"checkpoint); retrain it with `gefu-sim train`")


def resume_state_path(checkpoint: str | Path) -> Path:
    """Where a training writing `checkpoint` keeps its per-epoch state until it finishes."""
    checkpoint = Path(checkpoint)
    return checkpoint.with_name(checkpoint.stem + ".resume.safetensors")


def read_resume_meta(state: Path) -> dict | None:
    """The metadata of a resume state file (`resume_state_path`), None when there is none; an
    unreadable one is a CheckpointError that names the fix."""
    if not state.exists():
        return None
    try:
        return read_meta(state)
    except CheckpointError as exc:
        raise CheckpointError(f"{exc}; delete it or pass --no-resume to start over") from None


def remove_resume_state(state: Path) -> None:
    """Remove a resume state file and its .json, once its training has finished."""
    state.unlink(missing_ok=True)
    state.with_suffix(".json").unlink(missing_ok=True)


def unfinished_training(checkpoint: str | Path) -> str | None:
    """Why `checkpoint` is not a finished training's result, or None.

    A training saves its best epoch as it goes, so after an interrupt the checkpoint exists and
    reads well; only the resume state beside it (removed when the training ends) says it is
    mid-training."""
    state = resume_state_path(checkpoint)
    if not state.exists():
        return None
    try:
        done = read_meta(state).get("next_epoch", "?")
    except CheckpointError:
        done = "?"
    return f"its training stopped after epoch {done} and resumes from {state.name}"


def optimizer_tensors(opt: torch.optim.Optimizer) -> tuple[dict, dict]:
    """An optimizer's state as safetensors tensors (`optim.<param index>.<name>`) and JSON (the
    param groups and the non-tensor state), for a resume file: no pickle."""
    state = opt.state_dict()
    tensors, scalars = {}, {}
    for i, st in state["state"].items():
        for k, v in st.items():
            if torch.is_tensor(v):
                tensors[f"optim.{i}.{k}"] = v
            else:
                scalars[f"{i}.{k}"] = v
    return tensors, {"param_groups": state["param_groups"], "scalars": scalars}


def restore_optimizer(opt: torch.optim.Optimizer, tensors: dict, meta: dict) -> None:
    """The inverse of `optimizer_tensors`, into an optimizer over the same parameters."""
    state: dict = {}
    for key, v in tensors.items():
        if key.startswith("optim."):
            _, i, k = key.split(".", 2)
            state.setdefault(int(i), {})[k] = v
    for key, v in meta["scalars"].items():
        i, k = key.split(".", 1)
        state.setdefault(int(i), {})[k] = v
    opt.load_state_dict({"state": state, "param_groups": meta["param_groups"]})
    # Saved tensors come back contiguous; give each moment buffer its parameter's strides
    # (channels_last convolutions), which the fused Adam kernel assumes.
    for group in opt.param_groups:
        for param in group["params"]:
            st = opt.state.get(param, {})
            for k, v in st.items():
                if torch.is_tensor(v) and v.shape == param.shape:
                    st[k] = torch.empty_like(param).copy_(v)


def load_tensors(path: str | Path) -> dict[str, torch.Tensor]:
    with safe_open(str(path), framework="pt") as f:
        return {k: f.get_tensor(k) for k in f.keys()}


def save_checkpoint(path: Path, model: torch.nn.Module, meta: dict) -> None:
    save_tensors(path, model.state_dict(), {"format": FORMAT, "git_commit": git_commit(), **meta})


def load_checkpoint(path: str | Path, strategy: str | None = None, backbone: str | None = None,
                    architecture: str | None = None) -> tuple[torch.nn.Module, dict]:
    """The model (eval mode) and its metadata; a strategy/backbone/architecture that differs
    from the expected one is a clear error rather than a silent mismatch."""
    meta = read_meta(path)
    require_meta(path, meta, ("architecture", "backbone"))
    for key, expected in (("strategy", strategy), ("backbone", backbone), ("architecture", architecture)):
        if expected is not None and meta.get(key) != expected:
            raise CheckpointError(f"{path}: checkpoint {key} is {meta.get(key)!r} but {expected!r} was asked for; "
                                  f"retrain with `gefu-sim train` or point the policy spec at the right file")
    try:
        crop = meta.get("input", {}).get("crop_height", 200)
        channels = input_channels(meta["architecture"], InputSpec(**meta["input"]).channels) if "input" in meta else 3
        model = build_model(meta["architecture"], meta["backbone"], input_size=meta.get("input", {}).get("size") or crop,
                            frames=int(meta.get("frames", 1)), in_channels=channels)
    except (TypeError, ValueError, KeyError, AttributeError) as exc:
        raise CheckpointError(f"{path}: its metadata does not describe a model gefu-sim builds ({exc}); retrain it "
                              f"with `gefu-sim train`") from None
    try:
        model.load_state_dict(load_tensors(path))
    except RuntimeError as exc:
        first = next((line.strip() for line in str(exc).splitlines()[1:] if line.strip()), str(exc))
        raise CheckpointError(f"{path}: weights do not fit {meta['architecture']}/{meta['backbone']} ({first}); "
                              f"retrain it with `gefu-sim train`") from None
    model.eval()
    return model, meta
