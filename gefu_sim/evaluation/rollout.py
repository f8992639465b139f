"""The pure closed-loop rollout: a policy drives episodes in a pool of envs, and each finished
episode comes back as a row of metrics. No file I/O, no global state; the same jobs on a pool
of the same size give the same rows. The local runner, the Ray runner, the benchmark and the
tests all drive through `rollout_jobs` (or `rollout`, its one-scenario form).
"""

from __future__ import annotations

import copy
import math
from collections import defaultdict
from collections.abc import Iterator

import cv2
import numpy as np

from gefu_sim.conventions import STEERING_RANGE_RAD
from gefu_sim.env.scenario import Scenario
from gefu_sim.evaluation.closed_loop_metrics import episode_metrics
from gefu_sim.evaluation.pool import EnvPool, halves_take_turns
from gefu_sim.evaluation.video import video_panel
from gefu_sim.policies.base import EnvControl, Policy

INTERVENTION_OFFSET_M = 1.0
VIDEO_SECONDS = 10.0  # rollout videos: the first 10 s of a filmed episode, at half resolution
VIDEO_SCALE = 0.5


def env_control(sc: Scenario) -> EnvControl:
    return EnvControl(sc.steering_ratio, STEERING_RANGE_RAD[sc.task], step_ms=1000.0 / sc.policy_hz,
                      sensor_hw=(sc.camera.height, sc.camera.width))


def episode_steps(sc: Scenario, seconds: float | None) -> int:
    return math.ceil((seconds or sc.episode_s) * sc.policy_hz)


def rollout(policy: Policy, sc: Scenario, seeds: list[int], seconds: float | None, pool: EnvPool,
            film: list | None = None, on_step=None) -> Iterator[dict]:
    """Drive one episode per seed in `sc`; see `rollout_jobs`. film: a list that receives the
    first episode's first VIDEO_SECONDS as RGB uint8 panels."""
    films = {(sc.name, seeds[0]): film} if film is not None and seeds else None
    yield from rollout_jobs(policy, [(sc, s) for s in seeds], seconds, pool, films, on_step)


def rollout_jobs(policy: Policy, jobs: list[tuple[Scenario, int]], seconds: float | None, pool: EnvPool,
                 films: dict | None = None, on_step=None, on_round=None) -> Iterator[dict]:
    """Drive one episode per (scenario, seed) job, in rounds of up to `pool.n` episodes driven
    together (`_round`), and yield each episode's row ({"scenario", "seed", **metrics}) as its
    round ends.

    Scenarios mix within a round when the policy sees them alike (the same steering, sensor and
    episode length): the policy then acts on batches of many envs at once, which is what makes
    inference cheap (a batch of 8 costs ~2 of 1). A weightless policy's rows depend on the jobs
    alone; a learned policy's also on the batches its inputs were computed in (the pool's size
    and processes decide them, a resumed run regroups what is left) and on the machine's
    kernels, bf16 or not: the same jobs on the same pool and machine repeat bit for bit.

    seconds: episode length (None: each scenario's). films: {(scenario name, seed): list} for the
    episodes to film; each list receives that episode's first VIDEO_SECONDS as RGB uint8 panels
    (only filmed envs render their top-down view). on_step(k): called with the number of
    episodes that advanced one policy step (progress). on_round(m): called before each round
    with its number of envs (the caller sizes inference threads for it: a last, smaller round
    may step in lockstep where a full one takes turns).
    """
    groups: dict[tuple, list[tuple[Scenario, int]]] = {}
    for sc, seed in jobs:  # in order of first appearance
        key = (env_control(sc), episode_steps(sc, seconds), seconds or sc.episode_s)
        groups.setdefault(key, []).append((sc, seed))
    for (control, steps, length_s), group in groups.items():
        for first in range(0, len(group), pool.n):
            batch = group[first:first + pool.n]
            scs, seeds = [sc for sc, _ in batch], [seed for _, seed in batch]
            if on_round is not None:
                on_round(len(batch))
            obs, infos = pool.reset(scs, seeds, length_s, events=policy.needs_events)
            frames = {i: films[(sc.name, seed)] for i, (sc, seed) in enumerate(batch)
                      if films and (sc.name, seed) in films}
            traj = _round(policy, scs, control, steps, pool, obs, infos, frames, on_step)
            for sc, seed, t in zip(scs, seeds, traj):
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


def _film(frames: dict[int, list], envs: list[int], scs: list[Scenario], obs: dict, pool: EnvPool, policy_name: str,
          wheel_deg: np.ndarray, expert_deg: np.ndarray) -> None:
    """Add a panel to each filmed env's video; obs, wheel_deg and expert_deg are those of `envs`
    (pool indices), frames is keyed by pool index."""
    for k, i in enumerate(envs):
        panels = frames.get(i)
        if panels is not None and len(panels) < VIDEO_SECONDS * scs[i].policy_hz:
            panel = video_panel(obs["aps"][k], obs["dvs"][k], pool.topdown_image(i), scs[i].name, policy_name,
                                float(wheel_deg[k]), float(expert_deg[k]))
            panels.append(cv2.resize(panel, None, fx=VIDEO_SCALE, fy=VIDEO_SCALE, interpolation=cv2.INTER_AREA))


def _round(policy, scs, control, steps, pool, obs, infos, frames, on_step) -> list[dict]:
    """Drive the round's envs for `steps` policy steps: in two halves that take turns when each
    half fills the pool's processes (while one half simulates, this process runs the policy on
    the other half's batch, so inference overlaps physics instead of waiting for it; measured:
    `gefu-sim bench closed_loop`), else all in lockstep. One shallow policy copy per half: shared
    weights, its own per-episode state."""
    m = len(obs["aps"])
    cut = (m + 1) // 2
    halves = [list(range(cut)), list(range(cut, m))] if halves_take_turns(m, pool.workers) else [list(range(m))]
    copies = [copy.copy(policy) for _ in halves]
    for p, h in zip(copies, halves):
        p.reset(control, len(h))
    traj = [defaultdict(list) for _ in range(m)]
    for i, t in enumerate(traj):  # where each car starts: its first step's travel counts too
        t["start_distance_m"] = float(infos["distance_m"][i])
    expert = [np.zeros(len(h)) for h in halves]  # the expert's wheel angle for the state each half acted on

    def act(j: int, o: dict, inf: dict) -> np.ndarray:
        expert[j] = np.asarray(inf["expert_steering_wheel_deg"], float)
        return copies[j].act(o, inf)

    def done(j: int, o: dict, inf: dict) -> None:
        """Half j's step came back: record it, film its filmed envs (no other half is in flight)."""
        wheel = copies[j].predicted_wheel_deg
        for k, i in enumerate(halves[j]):
            _record(traj[i], inf, k, wheel[k], expert[j][k])
            if inf["intervention"][k]:  # re-centred, its sensors restarted: so is what the policy keeps of them
                copies[j].clear(k)
        _film(frames, halves[j], scs, o, pool, policy.name, wheel, expert[j])

    views = [({k: v[h] for k, v in obs.items()}, {k: v[h] for k, v in infos.items()}) for h in halves]
    if len(halves) == 1:
        for _ in range(steps):
            actions = act(0, *views[0])
            views[0] = pool.step(actions)
            done(0, *views[0])
            if on_step is not None:
                on_step(m)
        return traj
    a, b = halves
    pool.send_step(a, act(0, *views[0]))
    next_b = act(1, *views[1])  # overlaps a's first step
    for k in range(steps):
        views[0] = pool.recv_step(a)
        done(0, *views[0])
        pool.send_step(b, next_b)
        if k + 1 < steps:
            next_a = act(0, *views[0])  # overlaps b's step
        views[1] = pool.recv_step(b)
        done(1, *views[1])
        if k + 1 < steps:
            pool.send_step(a, next_a)
            next_b = act(1, *views[1])  # overlaps a's step
        if on_step is not None:
            on_step(m)
    return traj

