"""SB3 agents as safetensors + JSON metadata, so that loading an agent never unpickles.

SB3's own `model.save()` zip holds cloudpickled objects (spaces, schedules, classes) and
`PPO.load` unpickles them: an agent file from elsewhere could run code. Here the file holds
only the policy's `state_dict` (tensors) and, in its header and in a readable `.json` beside
it, what rebuilds the policy: the algorithm, the observation kind, the observation and action
spaces (shape, dtype, low/high), the policy class (MlpPolicy/CnnPolicy) and its resolved
constructor arguments, the observation normalisation (VecNormalize statistics, if training
used it), the SB3 version and the format tag. Classes are named, and only names from the
allowlists below are accepted, so metadata cannot make the loader import anything.

The file is for inference: the optimizer state and the rollout buffer are not kept (an
interrupted training resumes from its own resume file instead: sb3_train).

Tensor keys: `policy.<state_dict key>`; `obs_normalization.mean` / `.var` (float64, the
observation shape) when the metadata has an `obs_normalization`.
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch
from gymnasium import spaces
from torch import nn

from gefu_sim.errors import CheckpointError
from gefu_sim.models.checkpoint import git_commit, load_tensors, read_meta, save_tensors

FORMAT = "gefu-sim sb3 agent v1"
SUFFIX = ".safetensors"
OBS_KINDS = ("state", "aps", "dvs")
ZIP_MAGIC = b"PK\x03\x04"  # every zip file, SB3's included, starts with a local file header

# Names the metadata may use for classes; nothing outside these tables is ever imported.
ACTIVATIONS: dict[str, type[nn.Module]] = {c.__name__: c for c in (nn.Tanh, nn.ReLU, nn.LeakyReLU, nn.ELU, nn.GELU,
                                                                     nn.SiLU, nn.Sigmoid, nn.Identity)}


def _policy_classes() -> dict[str, type]:
    from stable_baselines3.common.policies import ActorCriticCnnPolicy, ActorCriticPolicy

    # SB3's own aliases: PPO("MlpPolicy") is ActorCriticPolicy, PPO("CnnPolicy") ActorCriticCnnPolicy.
    return {"MlpPolicy": ActorCriticPolicy, "CnnPolicy": ActorCriticCnnPolicy}


def _extractor_classes() -> dict[str, type]:
    from stable_baselines3.common.torch_layers import FlattenExtractor, NatureCNN

    return {"FlattenExtractor": FlattenExtractor, "NatureCNN": NatureCNN}


def _name_of(cls: type, table: dict[str, type], what: str) -> str:
    for name, known in table.items():
        if cls is known:
            return name
    raise ValueError(f"save_agent: {what} {cls.__module__}.{cls.__qualname__} is not one of {', '.join(table)}; "
                     f"the loader only rebuilds those")


def is_sb3_zip(path: str | Path) -> bool:
    """True for a `.zip` name or a file that starts like a zip (a renamed SB3 save)."""
    path = Path(path)
    if path.suffix.lower() == ".zip":
        return True
    try:
        with open(path, "rb") as fh:
            return fh.read(len(ZIP_MAGIC)) == ZIP_MAGIC
    except OSError:
        return False


# --- spaces <-> JSON ------------------------------------------------------------------------

def _json_number(x: float) -> float | str:
    """JSON has no inf/nan: those become the strings "inf", "-inf", "nan"."""
    x = float(x)
    return x if math.isfinite(x) else str(x)


def _encode_bound(values: np.ndarray) -> Any:
    # One number when the bound is the same everywhere (the usual case: an 84×84 image would
    # otherwise spell 7,056 zeros in the readable sidecar), else the nested list.
    flat = values.reshape(-1)
    if flat.size and (np.all(flat == flat[0]) or np.all(np.isnan(flat))):
        return _json_number(flat[0])
    return np.vectorize(_json_number, otypes=[object])(values).tolist()


def _decode_bound(value: Any, shape: tuple[int, ...], dtype: np.dtype) -> np.ndarray:
    as_float = np.vectorize(float, otypes=[np.float64])
    return np.broadcast_to(as_float(np.asarray(value, dtype=object)), shape).astype(dtype)


def space_to_json(space: spaces.Space) -> dict:
    """A Box or Discrete space as plain JSON: kind, shape, dtype and bounds."""
    if isinstance(space, spaces.Box):
        return {"kind": "Box", "shape": list(space.shape), "dtype": str(space.dtype),
                "low": _encode_bound(space.low), "high": _encode_bound(space.high)}
    if isinstance(space, spaces.Discrete):
        return {"kind": "Discrete", "n": int(space.n), "start": int(space.start), "dtype": str(space.dtype)}
    raise ValueError(f"save_agent: {type(space).__name__} spaces are not supported (Box and Discrete are)")


def space_from_json(data: dict) -> spaces.Space:
    if data["kind"] == "Box":
        shape, dtype = tuple(int(n) for n in data["shape"]), np.dtype(data["dtype"])
        return spaces.Box(_decode_bound(data["low"], shape, dtype), _decode_bound(data["high"], shape, dtype),
                          shape, dtype)
    if data["kind"] == "Discrete":
        return spaces.Discrete(int(data["n"]), start=int(data["start"]), dtype=np.dtype(data["dtype"]))
    raise ValueError(f"space kind {data['kind']!r} is not Box or Discrete")


# --- the loaded agent -----------------------------------------------------------------------

@dataclass(frozen=True, eq=False)
class SB3Agent:
    """A rebuilt SB3 policy (eval mode, CPU) with the observation normalisation it was trained
    with; `predict` has SB3's signature, so it stands in for the algorithm object."""

    policy: Any  # stable_baselines3.common.policies.ActorCriticPolicy (or its Cnn subclass)
    meta: dict
    obs_mean: np.ndarray | None = field(default=None, repr=False)  # observation shape, float64
    obs_var: np.ndarray | None = field(default=None, repr=False)

    def normalize_obs(self, observation: np.ndarray) -> np.ndarray:
        """VecNormalize's formula on raw observations; unchanged when there is no normalisation."""
        norm = self.meta.get("obs_normalization")
        if norm is None:
            return observation
        scaled = (np.asarray(observation) - self.obs_mean) / np.sqrt(self.obs_var + norm["epsilon"])
        return np.clip(scaled, -norm["clip_obs"], norm["clip_obs"]).astype(np.float32)

    def predict(self, observation: np.ndarray, state=None, episode_start=None,
                deterministic: bool = False) -> tuple[np.ndarray, Any]:
        """(N, *obs_shape) or one observation → (N, *action_shape) actions (or one), and `state`.

        Takes raw observations: the normalisation training used is applied here, where SB3's
        `model.predict` leaves it to the VecNormalize env."""
        return self.policy.predict(self.normalize_obs(observation), state, episode_start, deterministic)


# --- save / load ----------------------------------------------------------------------------

def _constructor_kwargs(policy) -> dict:
    """The policy's resolved constructor arguments, classes named from the allowlists."""
    dist = policy.dist_kwargs or {}
    extractor_kwargs = dict(policy.features_extractor_kwargs or {})
    return {
        "net_arch": policy.net_arch,
        "activation_fn": _name_of(policy.activation_fn, ACTIVATIONS, "activation_fn"),
        "ortho_init": bool(policy.ortho_init),
        "use_sde": bool(policy.use_sde),
        "log_std_init": float(policy.log_std_init),
        "full_std": bool(dist.get("full_std", True)),
        "use_expln": bool(dist.get("use_expln", False)),
        "squash_output": bool(policy.squash_output),
        "features_extractor_class": _name_of(policy.features_extractor_class, _extractor_classes(),
                                             "features_extractor_class"),
        "features_extractor_kwargs": extractor_kwargs,
        "share_features_extractor": bool(policy.share_features_extractor),
        "normalize_images": bool(policy.normalize_images),
    }


def _dedupe(state: dict[str, torch.Tensor]) -> tuple[dict[str, torch.Tensor], dict[str, str]]:
    """Drop keys that are the very same tensor as an earlier key (a shared features extractor
    appears as features_extractor.*, pi_features_extractor.* and vf_features_extractor.*):
    safetensors refuses shared storage. Returns (tensors, {alias: kept key})."""
    kept: dict[str, torch.Tensor] = {}
    aliases: dict[str, str] = {}
    seen: dict[tuple, str] = {}
    for key, tensor in state.items():
        t = tensor.detach().cpu()
        ident = (t.untyped_storage().data_ptr(), t.storage_offset(), tuple(t.shape), t.stride(), t.dtype)
        if t.numel() and ident in seen:
            aliases[key] = seen[ident]
            continue
        seen[ident] = key
        kept[key] = t.contiguous().clone()  # clone: a partial overlap with another key is not shared any more
    return kept, aliases


def policy_tensors(policy) -> tuple[dict[str, torch.Tensor], dict[str, str]]:
    """A policy's state_dict as `policy.<key>` tensors, each shared tensor kept once, and the
    {alias: kept key} map that `policy_state` needs to rebuild it."""
    return _dedupe({f"policy.{k}": v for k, v in policy.state_dict().items()})


def policy_state(tensors: dict[str, torch.Tensor], aliases: dict[str, str]) -> dict[str, torch.Tensor]:
    """The inverse of `policy_tensors`: the policy's state_dict, aliases filled in (every kept
    key must be in `tensors`)."""
    state = {k[len("policy."):]: v for k, v in tensors.items() if k.startswith("policy.")}
    for alias, kept in aliases.items():
        state[alias[len("policy."):]] = tensors[kept]
    return state


def save_agent(model, path: str | Path, obs_kind: str, max_steer_rad: float | None = None) -> Path:
    """Write a trained PPO agent (`model`, an SB3 PPO) to `path` (.safetensors) and the
    `.json` beside it, each atomically. `obs_kind` is the observation it sees: state|aps|dvs;
    `max_steer_rad`: the steering range its action ±1 meant in training (highway-env's
    road-wheel angle), so that another task's range converts it (SB3Policy)."""
    from stable_baselines3 import PPO
    from stable_baselines3 import __version__ as sb3_version

    path = Path(path)
    if path.suffix != SUFFIX:
        raise ValueError(f"{path}: an agent file ends in {SUFFIX} (SB3's .zip format loads through pickle)")
    if obs_kind not in OBS_KINDS:
        raise ValueError(f"obs_kind must be state, aps or dvs, got {obs_kind!r}")
    if not isinstance(model, PPO):
        raise ValueError(f"save_agent saves PPO agents, got {type(model).__name__}")
    policy = model.policy
    policy_class = _name_of(type(policy), _policy_classes(), "policy class")
    tensors, aliases = policy_tensors(policy)
    norm = None
    vec_normalize = model.get_vec_normalize_env()
    if vec_normalize is not None and vec_normalize.norm_obs:
        if not isinstance(policy.observation_space, spaces.Box):
            raise ValueError("save_agent: VecNormalize over a non-Box observation space is not supported")
        norm = {"kind": "VecNormalize", "clip_obs": float(vec_normalize.clip_obs), "epsilon": float(vec_normalize.epsilon)}
        tensors["obs_normalization.mean"] = torch.as_tensor(np.asarray(vec_normalize.obs_rms.mean, np.float64))
        tensors["obs_normalization.var"] = torch.as_tensor(np.asarray(vec_normalize.obs_rms.var, np.float64))
    meta = {
        "format": FORMAT,
        "algorithm": "ppo",
        "obs_kind": obs_kind,
        "observation_space": space_to_json(policy.observation_space),
        "action_space": space_to_json(policy.action_space),
        "policy_class": policy_class,
        "policy_kwargs": _constructor_kwargs(policy),
        "obs_normalization": norm,
        "tensor_aliases": aliases,
        "num_timesteps": int(model.num_timesteps),
        "max_steer_rad": max_steer_rad,
        "sb3_version": sb3_version,
        "torch_version": torch.__version__,
        "git_commit": git_commit(),
    }
    save_tensors(path, tensors, meta)  # through gefu_sim.atomic: the file and its .json, each atomically
    return path


def _train_hint(obs_kind: str | None) -> str:
    return f"train it with `gefu-sim baseline train --obs {obs_kind or 'state|aps|dvs'}`"


def load_agent(path: str | Path, obs_kind: str | None = None) -> SB3Agent:
    """Rebuild the agent in `path` (CPU, eval mode) from its metadata and tensors; strict:
    every tensor must fit the rebuilt policy and every parameter must be in the file. With
    `obs_kind`, an agent trained on another observation is an error. Never unpickles."""
    path = Path(path)
    if not path.exists():
        raise CheckpointError(f"{path}: agent file not found; {_train_hint(obs_kind)}")
    if is_sb3_zip(path):
        raise CheckpointError(f"{path} is an SB3 zip, which loads through pickle and can run code; "
                              f"convert it or pass --trust-pickle if you trust its source")
    try:
        meta = read_meta(path)
    except json.JSONDecodeError:
        raise CheckpointError(f"{path}: its gefu-sim metadata is not valid JSON; {_train_hint(obs_kind)}") from None
    except CheckpointError as exc:
        raise CheckpointError(f"{exc}; {_train_hint(obs_kind)}") from None
    if not isinstance(meta, dict):
        raise CheckpointError(f"{path}: its gefu-sim metadata is not a JSON object; {_train_hint(obs_kind)}")
    if meta.get("format") != FORMAT:
        raise CheckpointError(f"{path}: a {meta.get('format', 'unknown')!r} file, not an SB3 agent ({FORMAT!r}); "
                              f"point the policy spec at an agent file or {_train_hint(obs_kind)}")
    if meta.get("algorithm") != "ppo":
        raise CheckpointError(f"{path}: algorithm {meta.get('algorithm')!r}, only ppo agents load; {_train_hint(obs_kind)}")
    if obs_kind is not None and meta.get("obs_kind") != obs_kind:
        raise CheckpointError(f"{path}: the agent sees {meta.get('obs_kind')!r} observations but the policy spec "
                              f"says obs = {obs_kind!r}; fix the spec or {_train_hint(obs_kind)}")
    try:
        policy = _build_policy(meta)
    except (KeyError, TypeError, ValueError, AssertionError) as exc:
        raise CheckpointError(f"{path}: its metadata does not describe a policy this SB3 builds ({exc!r}); "
                              f"{_train_hint(obs_kind)}") from None
    try:
        tensors = load_tensors(path)
    except Exception as exc:  # safetensors raises its own error types for truncated or corrupt data
        raise CheckpointError(f"{path}: unreadable tensors ({exc}); {_train_hint(obs_kind)}") from None
    aliases = meta.get("tensor_aliases", {})
    for kept in aliases.values():
        if kept not in tensors:
            raise CheckpointError(f"{path}: tensor {kept!r} is missing; {_train_hint(obs_kind)}")
    state = policy_state(tensors, aliases)
    try:
        policy.load_state_dict(state, strict=True)
    except RuntimeError as exc:
        first = str(exc).strip().splitlines()[-1].strip()
        raise CheckpointError(f"{path}: weights do not fit the {meta['policy_class']} its metadata describes "
                              f"({first}); {_train_hint(obs_kind)}") from None
    policy.set_training_mode(False)
    mean = var = None
    if meta.get("obs_normalization") is not None:
        try:
            mean = tensors["obs_normalization.mean"].numpy()
            var = tensors["obs_normalization.var"].numpy()
        except KeyError:
            raise CheckpointError(f"{path}: observation normalisation statistics are missing; "
                                  f"{_train_hint(obs_kind)}") from None
    return SB3Agent(policy, meta, mean, var)


def _build_policy(meta: dict):
    """The SB3 policy object the metadata describes, freshly initialised, on the CPU."""
    kwargs = dict(meta["policy_kwargs"])
    unknown = set(kwargs) - {"net_arch", "activation_fn", "ortho_init", "use_sde", "log_std_init", "full_std",
                             "use_expln", "squash_output", "features_extractor_class", "features_extractor_kwargs",
                             "share_features_extractor", "normalize_images"}
    if unknown:
        raise ValueError(f"unknown policy_kwargs {sorted(unknown)}")
    policy_classes, extractors = _policy_classes(), _extractor_classes()
    if meta["policy_class"] not in policy_classes:
        raise ValueError(f"policy_class {meta['policy_class']!r} is not one of {', '.join(policy_classes)}")
    if kwargs["activation_fn"] not in ACTIVATIONS or kwargs["features_extractor_class"] not in extractors:
        raise ValueError(f"activation {kwargs['activation_fn']!r} or extractor {kwargs['features_extractor_class']!r} "
                         f"is not allowed")
    kwargs["activation_fn"] = ACTIVATIONS[kwargs["activation_fn"]]
    kwargs["features_extractor_class"] = extractors[kwargs["features_extractor_class"]]
    # The learning rate only feeds the optimizer, which inference never steps.
    policy = policy_classes[meta["policy_class"]](space_from_json(meta["observation_space"]),
                                                  space_from_json(meta["action_space"]), lambda _: 0.0, **kwargs)
    return policy.to("cpu")
