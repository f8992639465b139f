"""The SB3 baseline (`gefu-sim baseline train --algo ppo --obs state|aps|dvs`).

PPO from stable-baselines3, starting from highway-env's published racetrack settings
(scripts/sb3_racetracks_ppo.py: n_steps 128 per env, batch 64, 10 epochs, lr 5e-4, γ 0.9,
[256, 256] networks), on the day scenario with episodes that end when the car leaves the
road. The state baseline sees privileged state (lateral offset, heading error, curvature
ahead, speed) and runs without rendering; the image baselines use SB3's CnnPolicy on the
84×84 APS or DVS frame. Training goes in chunks until the agent keeps the lane on `day`
(one deterministic 20 s episode without leaving the road and mean |offset| < 0.5 m) or the
step budget is spent; the training curve goes to CSV and PNG. Saved as safetensors + JSON
metadata (sb3_io), never SB3's pickled zip.
"""

from __future__ import annotations

import csv
from pathlib import Path

import numpy as np

from gefu_sim.atomic import atomic_open, atomic_path
from gefu_sim.config import ConfigError
from gefu_sim.policies.sb3_io import SUFFIX, save_agent
from gefu_sim.policies.sb3_obs import SB3Observation

PPO_SETTINGS = dict(n_steps=128, batch_size=64, n_epochs=10, learning_rate=5e-4, gamma=0.9, verbose=0)
KEEPS_LANE_M = 0.5


def _make(obs: str, scenario: str, seed: int, episode_s: float):
    from stable_baselines3.common.monitor import Monitor

    from gefu_sim.env.registration import make_env

    def thunk():
        env = make_env(scenario, sensors=obs != "state", episode_s=episode_s)
        env = Monitor(SB3Observation(env, obs))
        env.reset(seed=seed)
        return env
    return thunk


def lane_keeping_check(model, obs: str, scenario: str = "day", seeds=(123, 456), episode_s: float = 30.0) -> dict:
    """Deterministic episodes on roads the agent did not train on."""
    offsets, left, steps = [], False, 0
    for seed in seeds:
        env = _make(obs, scenario, seed, episode_s)()
        x, info = env.reset(seed=seed)
        done = False
        while not done:
            action, _ = model.predict(x, deterministic=True)
            x, _, terminated, truncated, info = env.step(action)
            offsets.append(abs(info["lateral_offset_m"]))
            done = terminated or truncated
            steps += 1
        left = left or bool(terminated)
        env.close()
    return {"left_road": left, "mean_abs_offset_m": float(np.mean(offsets)), "steps": steps}


def train_baseline(obs: str, out: Path, scenario: str = "day", max_timesteps: int | None = None, chunk: int = 10_240,
                   n_envs: int = 2, seed: int = 0, curve_dir: Path | None = None, progress: bool = True) -> dict:
    """Train PPO on `obs` (state|aps|dvs) until it keeps the lane or `max_timesteps` env steps
    (None: 200k for state, 20k for images) are spent, in chunks of `chunk` steps; save it to
    `out` (.safetensors, with its .json) and the curve to `curve_dir`."""
    # Every argument is checked before an env process starts or a file is written: a bad
    # budget used to save an untrained agent under the real name. ConfigError is a ValueError
    # for callers and a one-line UserError at the CLI.
    if obs not in ("state", "aps", "dvs"):
        raise ConfigError(f"--obs must be state, aps or dvs, got {obs!r}")
    if max_timesteps is not None and max_timesteps <= 0:
        raise ConfigError(f"--timesteps must be > 0, got {max_timesteps}")
    if chunk <= 0 or n_envs <= 0:
        raise ConfigError(f"chunk and n_envs must be > 0, got chunk={chunk}, n_envs={n_envs}")
    out = Path(out)
    if out.suffix != SUFFIX:
        raise ConfigError(f"{out}: an agent file must end in {SUFFIX} (SB3's .zip loads through pickle); "
                          f"change --out or the policy spec's checkpoint")
    from stable_baselines3 import PPO
    from stable_baselines3.common.vec_env import SubprocVecEnv

    if max_timesteps is None:
        max_timesteps = 200_000 if obs == "state" else 20_480
    episode_s = 20.0
    env = SubprocVecEnv([_make(obs, scenario, seed + i, episode_s) for i in range(n_envs)])
    policy = "MlpPolicy" if obs == "state" else "CnnPolicy"
    kwargs = {"net_arch": dict(pi=[256, 256], vf=[256, 256])} if obs == "state" else {}
    model = PPO(policy, env, policy_kwargs=kwargs, seed=seed, device="cpu", **PPO_SETTINGS)
    curve, trained, check = [], 0, {}
    try:
        while trained < max_timesteps:
            model.learn(total_timesteps=chunk, reset_num_timesteps=False, progress_bar=False)
            trained = model.num_timesteps
            rewards = [ep["r"] for ep in model.ep_info_buffer]
            lengths = [ep["l"] for ep in model.ep_info_buffer]
            check = lane_keeping_check(model, obs, scenario)
            curve.append({"timesteps": trained, "ep_rew_mean": float(np.mean(rewards)) if rewards else float("nan"),
                          "ep_len_mean": float(np.mean(lengths)) if lengths else float("nan"),
                          "check_mean_abs_offset_m": check["mean_abs_offset_m"], "check_left_road": check["left_road"]})
            if progress:
                c = curve[-1]
                print(f"{obs} PPO {trained:>7} steps: episode reward {c['ep_rew_mean']:.1f}, length {c['ep_len_mean']:.0f}; "
                      f"day check: mean |offset| {check['mean_abs_offset_m']:.2f} m, left road {check['left_road']}")
            if not check["left_road"] and check["mean_abs_offset_m"] < KEEPS_LANE_M:
                break
    finally:
        env.close()
    save_agent(model, out, obs)
    if curve_dir is not None:
        write_curve(curve, curve_dir, out.stem)
    return {"out": str(out), "timesteps": trained, "keeps_lane": not check.get("left_road", True)
            and check.get("mean_abs_offset_m", 9) < KEEPS_LANE_M, "curve": curve}


def write_curve(curve: list[dict], out_dir: Path, name: str) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    with atomic_open(out_dir / f"{name}_curve.csv", "w", newline="") as fh:
        w = csv.DictWriter(fh, fieldnames=list(curve[0]))
        w.writeheader()
        w.writerows(curve)
    fig, ax = plt.subplots(figsize=(6, 3.5))
    ax.plot([c["timesteps"] for c in curve], [c["ep_rew_mean"] for c in curve], marker="o")
    ax.set_xlabel("environment steps")
    ax.set_ylabel("mean episode reward")
    ax.set_title(f"{name}: PPO training curve")
    fig.tight_layout()
    try:
        with atomic_path(out_dir / f"{name}_curve.png") as tmp:
            fig.savefig(tmp, dpi=90, format="png")
    finally:
        plt.close(fig)
