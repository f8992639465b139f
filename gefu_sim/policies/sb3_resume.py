"""The SB3 baseline's resume file: what `sb3_train` keeps after each chunk so that an
interrupted training continues where it stopped, exactly.

`<agent stem>.resume.safetensors` (safetensors + JSON, no pickle; removed when training ends):
tensors `policy.<state_dict key>` (a shared tensor once, as in the agent file: sb3_io) and the
Adam state `optim.<param index>.<name>` (models.checkpoint.optimizer_tensors); metadata: the
run's settings (`config`), the optimizer's param groups, the tensor aliases, the curve so far,
SB3's step and update counters and its episode-statistics buffer. What SB3 rebuilds at each
learn() (the rollout buffer, the last observation, the progress schedule) is not kept: every
chunk starts from reset envs (sb3_train).
"""

from __future__ import annotations

from collections import deque
from pathlib import Path

from gefu_sim.models.checkpoint import load_tensors, optimizer_tensors, read_resume_meta, restore_optimizer, save_tensors
from gefu_sim.policies.sb3_io import policy_state, policy_tensors

FORMAT = "gefu-sim sb3 resume v1"


def resume_config(settings: dict) -> dict:
    """What a resume file must have been written with to be continued: the run's settings (JSON
    values; not the step budget, which may change), this format and the SB3 version."""
    import stable_baselines3

    return {"format": FORMAT, **settings, "stable_baselines3": stable_baselines3.__version__}


def read_resume(path: Path, config: dict) -> dict | None:
    """The resume file's metadata if it continues this run; None when there is none or it was
    written with other settings (then training starts over and overwrites it)."""
    meta = read_resume_meta(path)
    return meta if meta is not None and meta.get("config") == config else None


def save_resume(path: Path, model, config: dict, curve: list[dict]) -> None:
    """Write `model` (an SB3 PPO) after a finished chunk, atomically, with its `config` and curve."""
    opt_tensors, opt_meta = optimizer_tensors(model.policy.optimizer)
    # CnnPolicy's shared features extractor appears under three keys: safetensors keeps it once
    policy, aliases = policy_tensors(model.policy)
    save_tensors(path, {**policy, **opt_tensors}, {
        "config": config, "optimizer": opt_meta, "tensor_aliases": aliases, "curve": curve,
        "num_timesteps": model.num_timesteps, "episode_num": model._episode_num, "n_updates": model._n_updates,
        "ep_info": list(model.ep_info_buffer)})


def restore(model, path: Path, meta: dict) -> list[dict]:
    """Load a resume file into a freshly built PPO; returns the curve so far."""
    tensors = load_tensors(path)
    model.policy.load_state_dict(policy_state(tensors, meta["tensor_aliases"]))
    restore_optimizer(model.policy.optimizer, tensors, meta["optimizer"])
    model.num_timesteps, model._episode_num, model._n_updates = meta["num_timesteps"], meta["episode_num"], meta["n_updates"]
    model.ep_info_buffer = deque(meta["ep_info"], maxlen=model._stats_window_size)
    model.ep_success_buffer = deque(maxlen=model._stats_window_size)
    return meta["curve"]
