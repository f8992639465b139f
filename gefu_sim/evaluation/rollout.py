"""The pure closed-loop rollout: a policy drives episodes in a pool of envs, and each finished
episode comes back as a row of metrics. No file I/O, no global state; the same (policy,
scenario, seed, seconds) give the same row. The local runner, the Ray runner, the benchmark
and the tests all drive through `rollout`.
"""

from __future__ import annotations

import copy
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
        frames = film if (film is not None and first == 0) else None
        obs, infos = pool.reset(sc, batch, length_s, events=policy.needs_events)
        run = _round_overlapped if pool.n > 1 and len(batch) > 1 else _round_batched
        traj = run(policy, sc, control, steps, pool, obs, infos, frames, on_step)
        for seed, t in zip(batch, traj):
            m = episode_metrics({k: np.asarray(v) for k, v in t.items()}, 1.0 / sc.policy_hz)
            yield {"scenario": sc.name, "seed": int(seed), **m}


def _record(t: dict, infos: dict, i: int, wheel_deg: float, expert_deg: float) -> None:
    """Append env i's step (from stacked infos) to its trajectory."""
    t["offset_m"].append(infos["lateral_offset_m"][i])
    t["lane_width_m"].append(infos["lane_width_m"][i])
    t["distance_m"].append(infos["distance_m"][i])
    t["intervention"].append(bool(infos["intervention"][i]))
    t["departure"].append(infos["departure"][i] or "")
    t["wheel_deg"].append(wheel_deg)
    t["expert_wheel_deg"].append(expert_deg)


def _film(frames: list | None, sc: Scenario, obs: dict, topdown, policy_name: str, wheel_deg: float,
          expert_deg: float) -> None:
    if frames is not None and len(frames) < VIDEO_SECONDS * sc.policy_hz:
        panel = video_panel(obs["aps"][0], obs["dvs"][0], topdown(), sc.name, policy_name, wheel_deg, expert_deg)
        frames.append(cv2.resize(panel, None, fx=VIDEO_SCALE, fy=VIDEO_SCALE, interpolation=cv2.INTER_AREA))


def _round_batched(policy, sc, control, steps, pool, obs, infos, frames, on_step) -> list[dict]:
    """All envs step together; one batched `act` per step (one env, or an in-process pool)."""
    policy.reset(control, len(obs["aps"]))
    traj = [defaultdict(list) for _ in range(len(obs["aps"]))]
    for _ in range(steps):
        actions = policy.act(obs, infos)
        expert_deg = np.asarray(infos["expert_steering_wheel_deg"], float)  # for the state acted on
        obs, infos = pool.step(actions)
        for i, t in enumerate(traj):
            _record(t, infos, i, policy.predicted_wheel_deg[i], expert_deg[i])
        _film(frames, sc, obs, pool.topdown_image, policy.name, float(policy.predicted_wheel_deg[0]), float(expert_deg[0]))
        if on_step is not None:
            on_step(len(traj))
    return traj


def _round_overlapped(policy, sc, control, steps, pool, obs, infos, frames, on_step) -> list[dict]:
    """Each env process steps on its own: while env i simulates, this process runs the policy
    for the env that finished before it, so inference overlaps the other envs' physics instead
    of waiting for all of them (measured: `gefu-sim bench closed_loop`). One policy copy per
    env (shallow: the weights are shared; the per-episode state is each copy's own), batch 1."""
    m = len(obs["aps"])
    policies = [copy.copy(policy) for _ in range(m)]
    traj = [defaultdict(list) for _ in range(m)]
    expert_deg = [0.0] * m

    def act(i: int, o: dict, inf: dict) -> None:
        expert_deg[i] = float(inf["expert_steering_wheel_deg"][0])  # for the state acted on
        pool.send_step(i, policies[i].act(o, inf))

    for i, p in enumerate(policies):
        p.reset(control, 1)
        act(i, {k: v[i:i + 1] for k, v in obs.items()}, {k: v[i:i + 1] for k, v in infos.items()})
    for k in range(steps):
        for i in range(m):
            o, inf = pool.recv_step(i)
            wheel = float(policies[i].predicted_wheel_deg[0])
            _record(traj[i], inf, 0, wheel, expert_deg[i])
            if i == 0:  # env 0 is idle until its next step is sent: it can draw its top-down view
                _film(frames, sc, o, pool.topdown_image, policy.name, wheel, expert_deg[0])
            if k + 1 < steps:
                act(i, o, inf)
        if on_step is not None:
            on_step(m)
    return traj
