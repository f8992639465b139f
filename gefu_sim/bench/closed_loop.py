"""Closed-loop benchmark: policy steps per second (summed over vectorised environments, with
batched inference) per policy, next to the expert's in the same run (2 cores, 2 envs).

GEFU policies are timed with their quick-profile architecture; where no trained checkpoint
exists, a freshly initialised one of the same architecture stands in (the timing does not
depend on the weights).
"""

from __future__ import annotations

import tempfile
import time
from pathlib import Path

from gefu_sim.bench.common import print_table, write_results
from gefu_sim.env.scenario import load_scenario
from gefu_sim.evaluation.pool import EnvPool, inference_threads
from gefu_sim.evaluation.rollout import INTERVENTION_OFFSET_M, rollout
from gefu_sim.models.checkpoint import save_checkpoint
from gefu_sim.models.networks import architecture_for, build_model
from gefu_sim.models.profiles import get_profile
from gefu_sim.policies.base import ExpertPolicy, GefuPolicy, StraightPolicy
from gefu_sim.policies.specs import load_policy_spec

SECONDS = 10.0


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


def run(out_dir: Path, repeats: int = 1, n_envs: int = 2) -> list[dict]:
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        policies = [(ExpertPolicy(), "privileged"), (StraightPolicy(), "constant")]
        policies += [_gefu_policy(n, Path(tmp)) for n in ("cmb", "dbl")]
        day = load_scenario("day")
        import torch

        torch.set_num_threads(inference_threads(n_envs))
        with EnvPool(n_envs, intervention_offset_m=INTERVENTION_OFFSET_M) as pool:  # started once, as in a study
            list(rollout(ExpertPolicy(), day, list(range(n_envs)), 1.0, pool))  # warm-up: workers import and build
            for policy, kind in policies:
                t0 = time.perf_counter()
                list(rollout(policy, day, list(range(n_envs)), SECONDS, pool))
                dt = time.perf_counter() - t0
                steps = n_envs * SECONDS * day.policy_hz
                rows.append({"policy": policy.name, "weights": kind, "envs": n_envs, "steps": int(steps), "seconds": dt,
                             "policy_steps_per_s": steps / dt, "real_time_factor": steps / dt / day.policy_hz})
    expert = rows[0]["policy_steps_per_s"]
    for r in rows:
        r["vs_expert"] = r["policy_steps_per_s"] / expert
    write_results("closed_loop", rows, out_dir, {"scenario": "day",
                                                 "targets": {"expert policy_steps_per_s": 120,
                                                             "cmb policy_steps_per_s": 100,
                                                             "dbl policy_steps_per_s": 80},
                                                 "note": "one env pool for all policies (started once, as in "
                                                         "a study); steps summed over the envs"})
    print_table(rows, ["policy", "weights", "envs", "policy_steps_per_s", "real_time_factor", "vs_expert"])
    return rows
