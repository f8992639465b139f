"""Environment benchmark: policy steps/s with 5 sub-steps per step at 346×260, one core.

Next to it, in the same run, bare highway-env stepping of the same task (the inner env
alone, 5 sub-steps per policy step, no rendering and no sensors).
"""

from __future__ import annotations

import dataclasses
import time
from pathlib import Path

import numpy as np

from gefu_sim.bench.common import pin_one_core, print_table, write_results
from gefu_sim.env.registration import make_env
from gefu_sim.env.scenario import load_scenario

STEPS = 100


def _timed_steps(env, steps: int, act) -> float:
    env.reset(seed=0)
    t0 = time.perf_counter()
    for _ in range(steps):
        _, _, term, trunc, _ = env.step(act(env))
        if term or trunc:
            env.reset()
    return steps / (time.perf_counter() - t0)


def _median_rate(env, act, repeats: int) -> float:
    _timed_steps(env, 10, act)  # warm-up
    return float(np.median([_timed_steps(env, STEPS, act) for _ in range(repeats)]))


def run(out_dir: Path, repeats: int = 3) -> list[dict]:
    pin_one_core()
    rows = []
    day = dataclasses.replace(load_scenario("day"), policy_hz=20, sim_hz=100)
    cases = {
        "dashcam + APS + DVS (day)": day,
        "dashcam + APS + DVS (night)": dataclasses.replace(load_scenario("night"), policy_hz=20, sim_hz=100),
        "topdown + APS + DVS (day)": dataclasses.replace(day, camera=dataclasses.replace(day.camera, type="topdown")),
    }
    bare_env = make_env(day).unwrapped
    inner = bare_env.inner
    zero = np.zeros(1, np.float32)

    def bare_step_rate():
        inner.reset(seed=0)
        t0 = time.perf_counter()
        for _ in range(STEPS):
            for _ in range(day.substeps):
                inner.step(zero)
        return STEPS / (time.perf_counter() - t0)

    bare_step_rate()
    bare = float(np.median([bare_step_rate() for _ in range(repeats)]))
    rows.append({"what": "bare highway-env (country road, 5 sub-steps)", "steps_per_s": bare, "ms_per_step": 1000 / bare})
    for name, sc in cases.items():
        env = make_env(sc)
        rate = _median_rate(env, lambda e: e.unwrapped.expert_action(), repeats)
        rows.append({"what": name, "steps_per_s": rate, "ms_per_step": 1000 / rate, "vs_bare": rate / bare})
        env.close()
    write_results("env", rows, out_dir, {"target": "dashcam + APS + DVS >= 60 steps/s (<= 16 ms) on one core",
                                         "substeps_per_step": day.substeps, "resolution": [346, 260]})
    print_table(rows, ["what", "steps_per_s", "ms_per_step", "vs_bare"])
    return rows
