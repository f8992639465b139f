"""Closed-loop benchmark: policy steps per second (summed over the envs of a pool, one batched
inference per half of the pool's envs, overlapping the other half's physics) per policy, next to
the expert's in the same run, for the runner's pool (16 envs in one process per core) and beside
it the previous default of 2 envs, one per process; medians over interleaved repeats (the
machines here are noisy).

GEFU policies are timed with their quick-profile architecture; where no trained checkpoint
exists, a freshly initialised one of the same architecture stands in (the timing does not
depend on the weights).
"""

from __future__ import annotations

import contextlib
import statistics
import tempfile
import time
from pathlib import Path

from gefu_sim.bench.common import print_table, write_results
from gefu_sim.conventions import DEFAULT_ENVS
from gefu_sim.env.scenario import load_scenario
from gefu_sim.evaluation.pool import EnvPool, inference_threads
from gefu_sim.evaluation.rollout import INTERVENTION_OFFSET_M, rollout
from gefu_sim.models.checkpoint import save_checkpoint
from gefu_sim.models.networks import architecture_for, build_model
from gefu_sim.models.profiles import get_profile
from gefu_sim.policies.base import ExpertPolicy, GefuPolicy, StraightPolicy
from gefu_sim.policies.specs import load_policy_spec

SECONDS = 5.0
BASELINE_ENVS = 2  # the closed loop's pool before issue 12's batching: 2 envs, one per process


def _gefu_policy(name: str, tmp: Path) -> tuple[GefuPolicy, str]:
    spec = load_policy_spec(name)
    path = spec.checkpoint_path("quick")
    if path.exists():
        return GefuPolicy(name, path, spec.strategy), "trained"
    profile = get_profile("quick")
    arch = architecture_for(spec.strategy, spec.model)
    backbone = profile.backbone if arch != "pilotnet" else "none"
    path = tmp / f"{name}.safetensors"
    save_checkpoint(path, build_model(arch, backbone), {
        "architecture": arch, "backbone": backbone, "strategy": spec.strategy, "profile": profile.to_dict(),
        "input": {"strategy": spec.strategy, "crop_height": 200, "crop_width": 200, "crop_anchor": "center",
                  "size": profile.input_size},
        "event_scaling": {"on_sup": 10.0, "off_sup": 10.0}, "label_scaling": {"mean_deg": 0.0, "std_deg": 30.0},
        "window_ms": 50.0})
    return GefuPolicy(name, path, spec.strategy), "untrained stand-in"


def _steps_per_s(policy, sc, pool: EnvPool) -> float:
    t0 = time.perf_counter()
    list(rollout(policy, sc, list(range(100, 100 + pool.n)), SECONDS, pool))
    return pool.n * SECONDS * sc.policy_hz / (time.perf_counter() - t0)


def run(out_dir: Path, repeats: int = 3, n_envs: int = DEFAULT_ENVS) -> list[dict]:
    import torch

    day = load_scenario("day")
    sizes = [n_envs, BASELINE_ENVS] if n_envs != BASELINE_ENVS else [n_envs]
    with tempfile.TemporaryDirectory() as tmp, contextlib.ExitStack() as stack:
        pools = [stack.enter_context(EnvPool(n, intervention_offset_m=INTERVENTION_OFFSET_M)) for n in sizes]
        policies = [(ExpertPolicy(), "privileged"), (StraightPolicy(), "constant")]
        policies += [_gefu_policy(n, Path(tmp)) for n in ("cmb", "dbl")]
        threads = torch.get_num_threads()
        try:
            for pool in pools:  # started once, as in a study; the workers import and build first
                list(rollout(ExpertPolicy(), day, list(range(pool.n)), 1.0, pool))
            samples = {(p.name, pool.n): [] for p, _ in policies for pool in pools}
            for _ in range(repeats):  # interleaved, so that a slow spell of the machine hits every row
                for pool in pools:
                    torch.set_num_threads(inference_threads(pool.n, pool.workers))
                    for policy, _ in policies:
                        samples[(policy.name, pool.n)].append(_steps_per_s(policy, day, pool))
        finally:
            torch.set_num_threads(threads)
    rows = []
    for pool in pools:
        for policy, kind in policies:
            values = samples[(policy.name, pool.n)]
            rows.append({"policy": policy.name, "weights": kind, "envs": pool.n, "processes": max(pool.workers, 1),
                         "steps": int(pool.n * SECONDS * day.policy_hz), "repeats": repeats,
                         "policy_steps_per_s": statistics.median(values), "all_policy_steps_per_s": values,
                         "real_time_factor": statistics.median(values) / day.policy_hz})
    for r in rows:
        same = next(x for x in rows if x["envs"] == r["envs"] and x["policy"] == "expert")
        base = next(x for x in rows if x["envs"] == sizes[-1] and x["policy"] == r["policy"])
        r["vs_expert"] = r["policy_steps_per_s"] / same["policy_steps_per_s"]
        r[f"vs_{sizes[-1]}_envs"] = r["policy_steps_per_s"] / base["policy_steps_per_s"]
    write_results("closed_loop", rows, out_dir, {"scenario": "day",
                                                 "targets": {"expert policy_steps_per_s": 120,
                                                             "cmb policy_steps_per_s": 100,
                                                             "dbl policy_steps_per_s": 80},
                                                 "note": f"{SECONDS:g} s episodes (resets included) on pools "
                                                         "started once, as in a study; steps summed over the envs; "
                                                         "medians over interleaved repeats"})
    print_table(rows, ["policy", "weights", "envs", "processes", "policy_steps_per_s", "real_time_factor", "vs_expert",
                       f"vs_{sizes[-1]}_envs"])
    return rows
