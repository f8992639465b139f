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

Resume: after each chunk the policy, its Adam state, the step count, the episode statistics and
the curve go to `<out stem>.resume.safetensors` (sb3_resume; removed when training ends); an
interrupted run continues from its last finished chunk. Each chunk starts from reset envs and reseeded
generators (seed + 1000 × chunk index), which is what makes a resumed run equal, weight for
weight, to one that was never interrupted: nothing lives across a chunk boundary but what the
resume file holds.
"""

from __future__ import annotations

import csv
from pathlib import Path

import numpy as np
from tqdm import tqdm

from gefu_sim.atomic import atomic_open, atomic_path
from gefu_sim.config import ConfigError
from gefu_sim.conventions import SB3_CHECK_SEEDS, STEERING_RANGE_RAD
from gefu_sim.env.scenario import load_scenario
from gefu_sim.models.checkpoint import remove_resume_state, resume_state_path
from gefu_sim.policies import sb3_resume
from gefu_sim.policies.sb3_io import SUFFIX, save_agent
from gefu_sim.policies.sb3_obs import SB3Observation

PPO_SETTINGS = dict(n_steps=128, batch_size=64, n_epochs=10, learning_rate=5e-4, gamma=0.9, verbose=0)
KEEPS_LANE_M = 0.5
CHECK_EPISODE_S = 30.0  # each of the lane-keeping check's two episodes
CHUNK_SEED_STRIDE = 1000  # chunk k's envs reset with seed + 1000 k + env index: no two chunks share a road


def _make(obs: str, scenario: str, seed: int, episode_s: float):
    from stable_baselines3.common.monitor import Monitor

    from gefu_sim.env.registration import make_env

    def thunk():
        env = make_env(scenario, sensors=obs != "state", episode_s=episode_s)
        env = Monitor(SB3Observation(env, obs))
        env.reset(seed=seed)
        return env
    return thunk


def lane_keeping_check(model, obs: str, scenario: str = "day", seeds=SB3_CHECK_SEEDS,
                       episode_s: float = CHECK_EPISODE_S) -> dict:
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


def keeps_lane(point: dict) -> bool:
    """Whether a curve point's check passed: the stopping rule."""
    return not point["check_left_road"] and point["check_mean_abs_offset_m"] < KEEPS_LANE_M


def _step_bar_callback(bar: tqdm):
    """An SB3 callback that advances `bar` by the env steps of every vectorised step."""
    from stable_baselines3.common.callbacks import BaseCallback

    class StepBar(BaseCallback):
        def _on_step(self) -> bool:
            bar.update(self.training_env.num_envs)
            return True
    return StepBar()


def train_baseline(obs: str, out: Path, scenario: str = "day", max_timesteps: int | None = None, chunk: int = 10_240,
                   n_envs: int = 2, seed: int = 0, curve_dir: Path | None = None, progress: bool = True,
                   resume: bool = True, check_s: float = CHECK_EPISODE_S) -> dict:
    """Train PPO on `obs` (state|aps|dvs) until it keeps the lane or `max_timesteps` env steps
    (None: 200k for state, 20k for images) are spent, in chunks of `chunk` steps, each followed
    by the lane-keeping check (two `check_s` episodes); save it to `out` (.safetensors, with its
    .json) and the curve to `curve_dir`. With `resume`, an interrupted run's resume file beside
    `out` is continued from its last finished chunk."""
    # Every argument is checked before an env process starts or a file is written: a bad
    # budget used to save an untrained agent under the real name. ConfigError is a ValueError
    # for callers and a one-line UserError at the CLI.
    if obs not in ("state", "aps", "dvs"):
        raise ConfigError(f"--obs must be state, aps or dvs, got {obs!r}")
    load_scenario(scenario)  # a bad name or file, here rather than as a traceback in an env process
    if max_timesteps is not None and max_timesteps <= 0:
        raise ConfigError(f"--timesteps must be > 0, got {max_timesteps}")
    if chunk <= 0 or n_envs <= 0 or check_s <= 0:
        raise ConfigError(f"chunk, n_envs and check_s must be > 0, got chunk={chunk}, n_envs={n_envs}, check_s={check_s}")
    out = Path(out)
    if out.suffix != SUFFIX:
        raise ConfigError(f"{out}: an agent file must end in {SUFFIX} (SB3's .zip loads through pickle); "
                          f"change --out or the policy spec's checkpoint")
    episode_s = 20.0
    policy = "MlpPolicy" if obs == "state" else "CnnPolicy"
    kwargs = {"net_arch": dict(pi=[256, 256], vf=[256, 256])} if obs == "state" else {}
    resume_path = resume_state_path(out)
    config = sb3_resume.resume_config({"obs": obs, "scenario": scenario, "seed": seed, "chunk": chunk, "n_envs": n_envs,
                                       "check_s": check_s, "episode_s": episode_s, "policy": policy,
                                       "policy_kwargs": kwargs, "ppo": PPO_SETTINGS})
    state = sb3_resume.read_resume(resume_path, config) if resume else None  # a corrupt one: refused before any env
    if resume and state is None and resume_path.exists() and progress:
        print(f"{resume_path.name} was written with other settings: starting over (it is overwritten)")
    from stable_baselines3 import PPO
    from stable_baselines3.common.logger import Logger
    from stable_baselines3.common.vec_env import DummyVecEnv, SubprocVecEnv

    if max_timesteps is None:
        max_timesteps = 200_000 if obs == "state" else 20_480
    # one env steps in this process: a worker process would only add its start (~4 s) and a pipe
    thunks = [_make(obs, scenario, seed + i, episode_s) for i in range(n_envs)]
    env = SubprocVecEnv(thunks) if n_envs > 1 else DummyVecEnv(thunks)
    model = PPO(policy, env, policy_kwargs=kwargs, seed=seed, device="cpu", **PPO_SETTINGS)
    # SB3's default logger makes an empty /tmp/SB3-<time> folder on every learn() call, i.e. every
    # chunk of every run; the curve is written here, so a logger with no outputs is all it needs.
    model.set_logger(Logger(folder=None, output_formats=[]))
    curve: list[dict] = []
    # the budget is the bar's end; a run that passes its check earlier ends the bar there
    bar = tqdm(total=max_timesteps, desc=f"PPO {obs}", unit="step", disable=not progress)
    try:
        if state is not None:
            curve = sb3_resume.restore(model, resume_path, state)
            bar.update(model.num_timesteps)
            if progress:
                bar.write(f"resuming {obs} PPO at {model.num_timesteps} steps (chunk {len(curve) + 1})")
        while not (curve and (keeps_lane(curve[-1]) or model.num_timesteps >= max_timesteps)):
            model.set_random_seed(seed + CHUNK_SEED_STRIDE * len(curve))
            model._last_obs = None  # SB3's learn() resets the envs, with the seeds just set
            model.learn(total_timesteps=chunk, reset_num_timesteps=False, progress_bar=False,
                        callback=_step_bar_callback(bar))
            rewards = [ep["r"] for ep in model.ep_info_buffer]
            lengths = [ep["l"] for ep in model.ep_info_buffer]
            check = lane_keeping_check(model, obs, scenario, episode_s=check_s)
            curve.append({"timesteps": model.num_timesteps,
                          "ep_rew_mean": float(np.mean(rewards)) if rewards else float("nan"),
                          "ep_len_mean": float(np.mean(lengths)) if lengths else float("nan"),
                          "check_mean_abs_offset_m": check["mean_abs_offset_m"], "check_left_road": check["left_road"]})
            sb3_resume.save_resume(resume_path, model, config, curve)
            if progress:
                c = curve[-1]
                bar.write(f"{obs} PPO {c['timesteps']:>7} steps: episode reward {c['ep_rew_mean']:.1f}, length "
                          f"{c['ep_len_mean']:.0f}; {scenario} check: mean |offset| {c['check_mean_abs_offset_m']:.2f} m, "
                          f"left road {c['check_left_road']}")
    finally:
        bar.close()
        env.close()
    save_agent(model, out, obs, max_steer_rad=STEERING_RANGE_RAD[load_scenario(scenario).task])
    if curve_dir is not None:
        write_curve(curve, curve_dir, out.stem)
    remove_resume_state(resume_path)
    return {"out": str(out), "timesteps": model.num_timesteps, "keeps_lane": keeps_lane(curve[-1]), "curve": curve}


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
