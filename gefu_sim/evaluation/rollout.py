"""The pure closed-loop rollout: a policy drives episodes in a pool of envs, and each finished
episode comes back as a row of metrics. No file I/O, no global state; the same (policy,
scenario, seed, seconds) give the same row. The local runner, the Ray runner, the benchmark
and the tests all drive through `rollout`.
"""

from __future__ import annotations

import math
from collections import defaultdict
from collections.abc import Iterator

import cv2
import numpy as np

from gefu_sim.env.driving import STEERING_RANGE_RAD
from gefu_sim.env.scenario import Scenario
from gefu_sim.evaluation.closed_loop_metrics import episode_metrics
from gefu_sim.evaluation.pool import EnvPool
from gefu_sim.evaluation.video import video_panel
from gefu_sim.policies.base import EnvControl, Policy

INTERVENTION_OFFSET_M = 1.0
VIDEO_SECONDS = 10.0  # rollout videos: the first 10 s of the first episode, at half resolution
VIDEO_SCALE = 0.5


def env_control(sc: Scenario) -> EnvControl:
    return EnvControl(sc.steering_ratio, STEERING_RANGE_RAD[sc.task], step_ms=1000.0 / sc.policy_hz,
                      sensor_hw=(sc.camera.height, sc.camera.width))


def episode_steps(sc: Scenario, seconds: float | None) -> int:
    return math.ceil((seconds or sc.episode_s) * sc.policy_hz)


def rollout(policy: Policy, sc: Scenario, seeds: list[int], seconds: float | None, pool: EnvPool,
            film: list | None = None, on_step=None) -> Iterator[dict]:
    """Drive one episode per seed in `sc`, in rounds of up to `pool.n` episodes, and yield each
    episode's row ({"scenario", "seed", **metrics}) as its round ends.

    seconds: episode length (None: the scenario's). film: a list that receives the first
    episode's first VIDEO_SECONDS as RGB uint8 panels (env 0 alone renders its top-down view).
    on_step(k): called with the number of episodes that advanced one policy step (progress).
    """
    length_s = seconds or sc.episode_s
    control = env_control(sc)
    steps = episode_steps(sc, seconds)
    for first in range(0, len(seeds), pool.n):
        batch = list(seeds[first:first + pool.n])
        obs, infos = pool.reset(sc, batch, length_s)
        policy.reset(control, len(batch))
        traj = [defaultdict(list) for _ in batch]
        frames = film if (film is not None and first == 0) else None
        for _ in range(steps):
            actions = policy.act(obs, infos)
            expert_deg = np.asarray(infos["expert_steering_wheel_deg"], float)  # for the state acted on
            obs, infos = pool.step(actions)
            for i, t in enumerate(traj):
                t["offset_m"].append(infos["lateral_offset_m"][i])
                t["lane_width_m"].append(infos["lane_width_m"][i])
                t["distance_m"].append(infos["distance_m"][i])
                t["intervention"].append(bool(infos["intervention"][i]))
                t["departure"].append(infos["departure"][i] or "")
                t["wheel_deg"].append(policy.predicted_wheel_deg[i])
                t["expert_wheel_deg"].append(expert_deg[i])
            if frames is not None and len(frames) < VIDEO_SECONDS * sc.policy_hz:
                panel = video_panel(obs["aps"][0], obs["dvs"][0], pool.topdown_image(), sc.name, policy.name,
                                    float(policy.predicted_wheel_deg[0]), float(expert_deg[0]))
                frames.append(cv2.resize(panel, None, fx=VIDEO_SCALE, fy=VIDEO_SCALE, interpolation=cv2.INTER_AREA))
            if on_step is not None:
                on_step(len(batch))
        for seed, t in zip(batch, traj):
            m = episode_metrics({k: np.asarray(v) for k, v in t.items()}, 1.0 / sc.policy_hz)
            yield {"scenario": sc.name, "seed": int(seed), **m}
