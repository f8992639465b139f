"""Running a sweep: every policy drives the same seeds in the scenario derived at each value
(closed loop, into the per-episode store, so a sweep resumes and shards like `evaluate`), and
the GEFU models are scored open loop on a noise-free expert drive recorded at each value (the
protocol of the study's test split). The tables, plots and breaking points are made from the
store by gefu_sim/sweep/results.py.

Layout: results/sweeps/<name>/closed_loop/store/<policy>.jsonl, .../open_loop/<cache>/metrics.csv,
and data/sweeps/<name>/ for the recordings and their cache (not tracked).
"""

from __future__ import annotations

import hashlib
import json
from pathlib import Path

from gefu_sim.atomic import atomic_write_text
from gefu_sim.conventions import DEFAULT_ENVS, TEST_RECORDING_SEED
from gefu_sim.errors import UserError
from gefu_sim.paths import workspace
from gefu_sim.sweep.config import SweepConfig


def sweep_dirs(cfg: SweepConfig, results_root: Path | None = None) -> tuple[Path, Path]:
    """(results folder, data folder) of a sweep."""
    return (results_root or workspace() / "results" / "sweeps") / cfg.name, workspace() / "data" / "sweeps" / cfg.name


def _recording_path(data_dir: Path, k: int, sc, seconds: float) -> Path:
    """One file per (value's scenario content, length): a changed value records anew."""
    from gefu_sim.evaluation.store import settings_fingerprint

    digest = hashlib.sha256(f"{settings_fingerprint(sc, None)}:{seconds:g}".encode()).hexdigest()[:10]
    return data_dir / f"v{k:02d}_{digest}.hdf5"


def _checkpoints(cfg: SweepConfig, build: bool, progress: bool) -> None:
    """Every learned policy's checkpoint exists (built like `evaluate` builds it, unless not
    `build`: then a missing one is one line naming the command that makes it)."""
    from gefu_sim.pipeline import ensure_checkpoint
    from gefu_sim.policies.specs import load_policy_spec

    for name in cfg.all_policies:
        ensure_checkpoint(load_policy_spec(name), cfg.profile, build=build, progress=progress)


def closed_loop(cfg: SweepConfig, out_dir: Path, n_envs: int = DEFAULT_ENVS, progress: bool = True, shard=(1, 1),
                backend: str = "local", ray_address: str | None = None) -> dict[str, dict]:
    """Each policy over every value's scenario; episodes in the store are skipped. One env pool
    serves all policies (local backend)."""
    from gefu_sim.evaluation.closed_loop import INTERVENTION_OFFSET_M, evaluate_closed_loop
    from gefu_sim.evaluation.pool import EnvPool
    from gefu_sim.pipeline import policy_fingerprint
    from gefu_sim.policies.base import make_policy
    from gefu_sim.policies.specs import load_policy_spec

    scs = cfg.scenarios()
    plan = cfg.closed_loop
    # a round mixes the values' scenarios, so the pool is as big as all of a policy's episodes
    jobs = plan.episodes * len(scs)
    pool = EnvPool(min(n_envs, jobs), intervention_offset_m=INTERVENTION_OFFSET_M) if backend == "local" else None
    results = {}
    try:
        for name in cfg.all_policies:
            spec = load_policy_spec(name)
            policy = make_policy(spec, cfg.profile)
            results[name] = evaluate_closed_loop(policy, scs, plan.episodes, plan.seed, plan.seconds, n_envs=n_envs,
                                                 out_dir=out_dir, videos=False, progress=progress,
                                                 policy_fp=policy_fingerprint(spec, cfg.profile), shard=shard, pool=pool,
                                                 backend=backend, ray_address=ray_address)
    finally:
        if pool is not None:
            pool.close()
    return results


def open_loop(cfg: SweepConfig, data_dir: Path, out_dir: Path, progress: bool = True) -> Path | None:
    """Record a noise-free expert drive per value (seed TEST_RECORDING_SEED, missing ones only),
    build one test-only cache of them (one condition per value) with the models' own input and
    label scaling, and score the GEFU models on it. Returns the folder of metrics.csv."""
    from gefu_sim.data.cache import Cache, build_cache, fingerprint
    from gefu_sim.data.collect import record_scenario
    from gefu_sim.data.protocol import ProtocolConfig
    from gefu_sim.evaluation.metrics import INTERVALS
    from gefu_sim.evaluation.open_loop import evaluate_offline
    from gefu_sim.pipeline import policy_fingerprint, recording_is_current
    from gefu_sim.policies.gefu_model import GefuModel
    from gefu_sim.policies.specs import load_policy_spec

    seconds = cfg.open_loop.seconds
    specs = [s for s in (load_policy_spec(p) for p in cfg.all_policies) if s.type == "gefu"]
    if seconds <= 0 or not specs:
        return None
    paths = []
    for k, sc in enumerate(cfg.scenarios()):
        path = _recording_path(data_dir, k, sc, seconds)
        if not recording_is_current(path):
            record_scenario(sc, seconds, path, seed=TEST_RECORDING_SEED, noise_std=0.0, progress=progress, split="test")
        paths.append(path)
    # Every model normalises with the scaling of the cache it was trained on; the first model's
    # is stored (they share the study's cache; evaluate_offline uses each model's own anyway).
    first = GefuModel(specs[0].checkpoint_path(cfg.profile), strategy=specs[0].strategy)
    scaling = (first.event_scaling, first.label_scaling)
    cache_path = data_dir / "cache.h5"
    cfg_protocol = ProtocolConfig()
    current = False
    if cache_path.exists():
        try:
            cache = Cache(cache_path)
            current = (cache.fingerprint == fingerprint(paths, cfg_protocol, cache.crop)
                       and (cache.event_scaling, cache.label_scaling) == scaling)
        except UserError:  # an unreadable cache is rebuilt
            current = False
    if not current:
        build_cache(paths, cache_path, cfg_protocol, progress=progress, scaling=scaling)
    metrics_dir = out_dir / cache_path.stem
    stamp = {s.name: policy_fingerprint(s, cfg.profile) for s in specs} | {"cache": Cache(cache_path).fingerprint,
                                                                            "intervals": INTERVALS}
    stamp_path = metrics_dir / "stamp.json"
    if (metrics_dir / "metrics.csv").exists() and stamp_path.exists() and json.loads(stamp_path.read_text()) == stamp:
        return metrics_dir
    evaluate_offline(specs, cache_path, out_dir, profile=cfg.profile, progress=progress)
    atomic_write_text(stamp_path, json.dumps(stamp))
    return metrics_dir


def run_sweep(cfg: SweepConfig, results_root: Path | None = None, n_envs: int = DEFAULT_ENVS, progress: bool = True,
              build: bool = True, shard=(1, 1), backend: str = "local", ray_address: str | None = None) -> dict:
    """The whole sweep: checkpoints, closed loop, open loop, then the table, plots and summary
    (results/sweeps/<name>/). Returns the summary dict (also summary.json)."""
    from gefu_sim.sweep.results import write_results

    out, data_dir = sweep_dirs(cfg, results_root)
    _checkpoints(cfg, build, progress)
    closed = closed_loop(cfg, out / "closed_loop", n_envs, progress, shard, backend, ray_address)
    if shard != (1, 1):  # a shard writes its episodes only; the merged store makes the tables
        return {"sweep": cfg.name, "shard": list(shard), "episodes_run": sum(r["episodes_run"] for r in closed.values())}
    open_dir = open_loop(cfg, data_dir, out / "open_loop", progress)
    summary = write_results(cfg, closed, open_dir, out, data_dir / "cache.h5" if open_dir is not None else None)
    return {**summary, "episodes_run": sum(r["episodes_run"] for r in closed.values())}  # this call's, not in the file
