"""`gefu-sim reproduce`: the whole GEFU study in simulation, each stage cached.

Stages: sim recordings → cache → train APS, DVS, CMB, DBL, Maqueda, PilotNet → SB3 baselines →
open-loop evaluation on the cache's test split → closed-loop evaluation of every policy over
all conditions and highway-env's two tracks → comparison → the claims tested on the paired
episodes (results/claims.json) → the per-condition sensor table (results/sensors.json) →
results/README.md (written by gefu_sim.report). What is
trained, recorded and driven is the study definition's (studies/*.toml, gefu_sim/study.py).
Recordings are cached by file, the cache by the fingerprint of its sources
and protocol, checkpoints by the data fingerprint and profile in their metadata, evaluations
by the fingerprint of the policies and settings, so a rerun redoes only what changed and an
interrupted run resumes where it stopped. Stage wall times go to results/timings.json.
"""

from __future__ import annotations

import json
import time
from pathlib import Path

from gefu_sim.atomic import atomic_write_text
from gefu_sim.conventions import DEFAULT_ENVS
from gefu_sim.evaluation.closed_loop import evaluate_closed_loop
from gefu_sim.machine import machine_line
from gefu_sim.models.checkpoint import read_meta
from gefu_sim.models.profiles import get_profile
from gefu_sim.pipeline import checkpoint_staleness, policy_fingerprint, sim_cache, sim_cache_is_current
from gefu_sim.policies.base import make_policy, seed_name
from gefu_sim.policies.specs import load_policy_spec
from gefu_sim.study import StudyConfig, load_study
from gefu_sim.study_store import (
    StageClock,
    cached_json,
    log,
    results_dir,
    sha16,
    stage_commits,
    write_claims,
    write_open_loop_stamp,
)


def train_stage(study: StudyConfig, cache_path: Path, clock: StageClock) -> None:
    from gefu_sim.models.train import SEQUENCES, VALIDATION, train_policy
    from gefu_sim.policies.sb3_train import train_baseline

    profile_name = study.profile
    profile = get_profile(profile_name)
    for name in study.models:
        spec = load_policy_spec(name)
        for seed in study.seeds_of(name):
            path = spec.checkpoint_path(profile_name, training_seed=seed)
            label = seed_name(name, seed)
            # The study also retrains when the profile's definition, the validation rule or (for a
            # K-frame model) the sequence rule changed since.
            meta = read_meta(path) if path.exists() else {}
            sequences_ok = spec.sequence_frames == 1 or meta.get("sequences") == SEQUENCES
            if meta and checkpoint_staleness(spec, profile_name, seed) is None and meta.get("seed") == seed \
                    and meta.get("profile") == profile.to_dict() and meta.get("validation") == VALIDATION and sequences_ok:
                log(f"train {label}: up to date ({path.name})")
                continue
            log(f"train {label} ({profile_name}, seed {seed})")
            clock.run(f"train {label}", train_policy, spec, cache_path, profile, path, seed=seed)
    for name in study.baselines:
        spec = load_policy_spec(name)
        if spec.type != "sb3":
            continue
        path = spec.checkpoint_path()
        if path.exists():
            log(f"baseline {name}: up to date")
            continue
        log(f"baseline {name}")
        clock.run(f"train {name}", train_baseline, spec.obs, path, curve_dir=results_dir() / "closed_loop")


def open_loop_stage(study: StudyConfig, cache_path: Path, clock: StageClock) -> Path:
    from gefu_sim.evaluation.metrics import INTERVALS
    from gefu_sim.evaluation.open_loop import evaluate_offline

    profile_name = study.profile
    out = results_dir() / "open_loop" / cache_path.stem
    stamp = {seed_name(n, k): policy_fingerprint(load_policy_spec(n), profile_name, k)
             for n in study.models for k in study.seeds_of(n)} | {"intervals": INTERVALS}
    stamp_path, metrics = out / "stamp.json", out / "metrics.csv"
    # The stamp also holds the metrics file's hash: a metrics.csv replaced since (a checkout of
    # older results, say) no longer matches, and the stage runs again.
    if metrics.exists() and cached_json(stamp_path) == {**stamp, "metrics": sha16(metrics)}:
        log("open loop: up to date")
        return out
    log("open loop: " + ", ".join(study.models))
    clock.run("open loop", evaluate_offline, [load_policy_spec(n) for n in study.models], cache_path,
              results_dir() / "open_loop", profile=profile_name,
              training_seeds={n: study.seeds_of(n) for n in study.models})
    write_open_loop_stamp(out, stamp)
    return out


def closed_loop_stage(study: StudyConfig, clock: StageClock, backend: str = "local",
                      n_envs: int = DEFAULT_ENVS) -> dict[str, dict]:
    """Every policy over every condition; episodes already in the per-episode store are skipped
    (an interrupted study resumes there), and one env pool serves all policies. Only the videos
    the report links are filmed (filming every policy and condition cost ~27 s per policy, a
    third of its closed loop); `gefu-sim evaluate` films them all."""
    from gefu_sim.evaluation.pool import EnvPool
    from gefu_sim.evaluation.rollout import INTERVENTION_OFFSET_M
    from gefu_sim.report import REPORT_VIDEOS

    out_dir = results_dir() / "closed_loop"
    results = {}
    pool = EnvPool(n_envs, intervention_offset_m=INTERVENTION_OFFSET_M) if backend == "local" else None
    try:
        plan = study.closed_loop
        runs = [(name, seed) for name in study.policies for seed in study.seeds_of(name)]
        for name, seed in runs:  # every training seed's checkpoint drives the same episodes
            spec = load_policy_spec(name)
            policy = make_policy(spec, study.profile, training_seed=seed)
            t0 = time.perf_counter()
            result = evaluate_closed_loop(policy, study.scenarios, plan.episodes, plan.seed, plan.seconds, n_envs=n_envs,
                                          out_dir=out_dir, policy_fp=policy_fingerprint(spec, study.profile, seed),
                                          pool=pool, backend=backend, progress=True,
                                          videos=[s for s in study.scenarios if f"{policy.name}_{s}" in REPORT_VIDEOS])
            if result["episodes_run"]:
                clock.record(f"closed loop {policy.name}", time.perf_counter() - t0)
                log(f"closed loop {policy.name}: {result['episodes_run']} episodes driven")
            else:
                log(f"closed loop {policy.name}: up to date ({result['episodes_stored']} episodes in the store)")
            results[policy.name] = result
    finally:
        if pool is not None:
            pool.close()
    return results


def label_stage(study: StudyConfig) -> list[dict]:
    """What the open-loop test labels measure, per condition (their std, their road part's, the
    road's share of their variance): read from the test recordings, a second's work."""
    from gefu_sim.evaluation.labels import label_table
    from gefu_sim.pipeline import recording_plan

    return label_table([r.path for r in recording_plan(study.profile) if r.split == "test"])


def sensor_stamp(study: StudyConfig) -> dict:
    """What results/sensors.json is made from: the simulator's version and the conditions."""
    from gefu_sim.env.version import SIMULATOR_VERSION

    return {"simulator_version": SIMULATOR_VERSION, "conditions": list(study.conditions)}


def sensor_stage(study: StudyConfig, clock: StageClock) -> list[dict]:
    """results/sensors.json: what each condition does to each sensor (gefu_sim/realism/
    sensor_table.py), redone when the simulator version or the conditions change."""
    from gefu_sim.realism.sensor_table import sensor_table

    path = results_dir() / "sensors.json"
    stamp = sensor_stamp(study)
    cached = cached_json(path)
    if cached is not None and cached.get("stamp") == stamp:
        log("sensor table: up to date")
        return cached["rows"]
    log("sensor table: " + ", ".join(study.conditions))
    rows = clock.run("sensor table", sensor_table, list(study.conditions))
    atomic_write_text(path, json.dumps({"stamp": stamp, "rows": rows}, indent=1, default=float))
    return rows


def study_rows(study: StudyConfig, closed: dict[str, dict]) -> dict[str, list[dict]]:
    """Per-episode rows per policy of the study, a model's training seeds pooled (each row
    carries its `training_seed`, which the claims pair by)."""
    rows = {}
    for name in study.policies:
        found = [r for s in study.seeds_of(name) for r in closed.get(seed_name(name, s), {}).get("per_episode", [])]
        if found:
            rows[name] = found
    return rows


def study_claims(study: StudyConfig, closed: dict[str, dict]) -> dict:
    """The paper's claims tested on the closed-loop episodes (paired by road), validated."""
    from gefu_sim.evaluation.claims import build_claims, validate_claims

    claims = build_claims(study_rows(study, closed), conditions=study.conditions)
    validate_claims(claims)
    return claims


def claims_stage(study: StudyConfig, closed: dict[str, dict]) -> dict:
    """results/claims.json (`study_claims`); the report is written from it."""
    claims = study_claims(study, closed)
    write_claims(claims)
    return claims


def sweep_stage(study: StudyConfig, clock: StageClock, backend: str = "local") -> list[dict]:
    """The study's named sweeps (gefu_sim/sweep/) with its checkpoints; each resumes from its
    store, so a finished sweep costs only the reading of its tables."""
    from gefu_sim.study import study_sweep
    from gefu_sim.sweep.run import run_sweep

    summaries = []
    for name in study.sweeps:
        cfg = study_sweep(study, name)
        log(f"sweep {name}: {cfg.param} over {len(cfg.values)} values, {cfg.closed_loop.episodes} episodes each")
        t0 = time.perf_counter()
        summary = run_sweep(cfg, results_dir() / "sweeps", backend=backend, build=False)
        if summary["episodes_run"]:  # a rerun that only rewrote the tables keeps the first run's time
            clock.record(f"sweep {name}", time.perf_counter() - t0)
        summaries.append(summary)
    return summaries


def reproduce(study: StudyConfig | str = "quick", command: str = "gefu-sim reproduce --study quick",
              backend: str = "local") -> Path:
    from gefu_sim.evaluation.compare import compare
    from gefu_sim.report import write_report

    study = load_study(study) if isinstance(study, str) else study
    t0 = time.perf_counter()
    results = results_dir()
    clock = StageClock(results / "timings.json", study.name)
    log(machine_line())
    from gefu_sim.models.train import default_device, use_bf16

    if not use_bf16(get_profile(study.profile), default_device()):  # the device train_policy picks
        log("the models train in fp32 here (no bf16 matmul: AMX/AVX512-bf16), about 2.2x slower than on "
             "the CPU the quick study's 150-minute budget is for (README, Results)")
    if sim_cache_is_current(study.profile):
        log(f"data ({study.profile}): up to date")
        cache_path = sim_cache(study.profile)
    else:
        log(f"data ({study.profile}): record and build the cache")
        cache_path = clock.run("data", sim_cache, study.profile)
    labels = label_stage(study)
    train_stage(study, cache_path, clock)
    open_dir = open_loop_stage(study, cache_path, clock)
    closed = closed_loop_stage(study, clock, backend)
    claims = claims_stage(study, closed)
    sensors = sensor_stage(study, clock)
    sweeps = sweep_stage(study, clock, backend)
    names = list(study.policies)
    compare(names, results / "closed_loop", study.conditions)  # separate figures: the tracks' autonomy
    if study.tracks:
        compare(names, results / "closed_loop", study.tracks, stem="compare_tracks")  # scale is another
    path = write_report(study, cache_path, open_dir, closed, time.perf_counter() - t0, command, clock.stages,
                        machine_line(), results, stage_commits(study, clock), claims=claims, sensors=sensors,
                        labels=labels, sweeps=sweeps)
    log(f"wrote {path}")
    return path
