"""Scaling benchmark: closed-loop episodes per minute on the local backend (an env pool) and on
Ray with 1 and 2 workers, the expert driving `day`, in one process on this machine.

Each backend is started once and warmed up (one short episode per env/actor: imports, first
render), then timed over the same episodes, as a study would run them: the start-up cost is
reported apart (it is paid once per study, not per episode).
"""

from __future__ import annotations

import time
from pathlib import Path

from gefu_sim.bench.common import print_table, write_results
from gefu_sim.env.scenario import load_scenario
from gefu_sim.evaluation.pool import EnvPool
from gefu_sim.evaluation.rollout import INTERVENTION_OFFSET_M, rollout
from gefu_sim.policies.base import ExpertPolicy

SECONDS = 5.0


def _local(n_envs: int, episodes: int) -> dict:
    day, policy = load_scenario("day"), ExpertPolicy()
    t0 = time.perf_counter()
    with EnvPool(n_envs, intervention_offset_m=INTERVENTION_OFFSET_M) as pool:
        list(rollout(policy, day, list(range(n_envs)), 0.5, pool))
        start = time.perf_counter() - t0
        t0 = time.perf_counter()
        list(rollout(policy, day, list(range(100, 100 + episodes)), SECONDS, pool))
        run = time.perf_counter() - t0
    return {"backend": "local", "workers": n_envs, "startup_s": start, "run_s": run}


def _ray(n_workers: int, episodes: int) -> dict:
    from gefu_sim.evaluation.ray_backend import RayRunner

    day = load_scenario("day")
    t0 = time.perf_counter()
    runner = RayRunner(ExpertPolicy(), n_workers)
    try:
        list(runner.run({"day": day}, [("day", k) for k in range(n_workers)], 0.5))
        start = time.perf_counter() - t0
        t0 = time.perf_counter()
        list(runner.run({"day": day}, [("day", 100 + k) for k in range(episodes)], SECONDS))
        run = time.perf_counter() - t0
    finally:
        runner.close()
    return {"backend": "ray", "workers": n_workers, "startup_s": start, "run_s": run}


def run(out_dir: Path, repeats: int = 1, episodes: int = 8) -> list[dict]:
    import ray

    rows = [_local(2, episodes)]
    ray.init(num_cpus=2, include_dashboard=False, log_to_driver=False)
    try:
        rows += [_ray(1, episodes), _ray(2, episodes)]
    finally:
        ray.shutdown()
    local = episodes / rows[0]["run_s"] * 60
    for r in rows:
        r["episodes"] = episodes
        r["episodes_per_min"] = episodes / r["run_s"] * 60
        r["vs_local_2_envs"] = r["episodes_per_min"] / local
    write_results("scaling", rows, out_dir, {
        "scenario": "day", "policy": "expert", "episode_s": SECONDS,
        "target": "Ray at 2 workers >= 90 % of the local backend's episodes/min; linear on a cluster"})
    print_table(rows, ["backend", "workers", "startup_s", "episodes_per_min", "vs_local_2_envs"])
    return rows
