"""Building what a policy needs when it is missing: sim recordings → cache → checkpoint.

Every stage is cached on disk (recordings by file, the cache by the fingerprint of its
sources and protocol, checkpoints by path), so a rerun redoes only what is missing.
"""

from __future__ import annotations

import hashlib
import json
from dataclasses import dataclass
from pathlib import Path

from gefu_sim.conventions import DART_NOISE_STD, RECORDING_SEED, TEST_RECORDING_SEED
from gefu_sim.data.cache import CROP, Cache, build_cache, fingerprint
from gefu_sim.data.collect import record_scenario, recorded_simulator_version, recording_name
from gefu_sim.data.protocol import ProtocolConfig
from gefu_sim.data.reader import DataError
from gefu_sim.env.version import SIMULATOR_VERSION
from gefu_sim.errors import UserError
from gefu_sim.paths import workspace
from gefu_sim.policies.specs import PolicySpec
from gefu_sim.study import profile_study

# A profile's data (which conditions, how many minutes of training drives with DART noise and of
# noise-free test drives on other seeds) is that of its study (gefu_sim/study.py, PROFILE_STUDY).


@dataclass(frozen=True)
class PlannedRecording:
    scenario: str
    split: str  # "train" | "test"
    seed: int
    noise_std: float
    minutes: float
    path: Path


def recording_plan(profile: str) -> list[PlannedRecording]:
    """The sim recordings a profile's cache is built from: per condition of its study one
    training drive with DART noise (seed RECORDING_SEED) and one noise-free test drive (seed
    TEST_RECORDING_SEED)."""
    rec_dir, _ = sim_dirs(profile)
    study = profile_study(profile)
    plan = []
    for name in study.conditions:
        for split, seed, noise, minutes in (("train", RECORDING_SEED, DART_NOISE_STD, study.data.train_minutes),
                                            ("test", TEST_RECORDING_SEED, 0.0, study.data.test_minutes)):
            plan.append(PlannedRecording(name, split, seed, noise, minutes, rec_dir / recording_name(name, seed, split)))
    return plan


def sim_dirs(profile: str) -> tuple[Path, Path]:
    """Recordings folder and cache file of a profile, under the current folder."""
    data = workspace() / "data"
    return data / "sim" / profile, data / "cache" / f"sim_{profile}.h5"


def build_commands(spec: PolicySpec, profile: str) -> str:
    rec_dir, cache = sim_dirs(profile)
    if spec.type == "sb3":
        return f"gefu-sim baseline train --algo {spec.algo} --obs {spec.obs}"
    study = profile_study(profile) if spec.data == "sim" else None
    steps = [] if study is None else [
        f"gefu-sim collect --scenario {','.join(study.conditions)} --minutes {study.data.train_minutes:g} --split train "
        f"--seed {RECORDING_SEED} --out {rec_dir}",
        f"gefu-sim collect --scenario {','.join(study.conditions)} --minutes {study.data.test_minutes:g} --split test "
        f"--seed {TEST_RECORDING_SEED} --out {rec_dir}",
        f"gefu-sim dataset build {rec_dir} --window 50ms --out {cache}"]
    data = cache if spec.data == "sim" else spec.data
    return " && ".join(steps + [f"gefu-sim train --policy {spec.name} --data {data} --profile {profile}"])


def _recording_paths(profile: str) -> list[Path]:
    return [r.path for r in recording_plan(profile)]


def recording_is_current(path: Path) -> bool:
    """The recording exists and today's simulator made it (an older one is re-recorded)."""
    return path.exists() and recorded_simulator_version(path) == SIMULATOR_VERSION


def sim_data_fingerprint(profile: str) -> str | None:
    """The fingerprint a cache of today's sim recordings would have (today's protocol, the
    default crop); None while a recording is missing or made by an older simulator."""
    paths = _recording_paths(profile)
    return fingerprint(paths, ProtocolConfig(), CROP) if all(recording_is_current(p) for p in paths) else None


def sim_cache_is_current(profile: str) -> bool:
    """True when every recording exists and the cache was built from them with today's protocol."""
    _, cache = sim_dirs(profile)
    expected = sim_data_fingerprint(profile)
    if not (cache.exists() and expected is not None):
        return False
    try:
        return Cache(cache).fingerprint == expected
    except DataError:  # an unreadable or older-protocol cache is rebuilt
        return False


def _record(r: PlannedRecording) -> Path:
    record_scenario(r.scenario, r.minutes * 60.0, r.path, seed=r.seed, noise_std=r.noise_std, progress=False, split=r.split)
    return r.path


def sim_cache(profile: str, progress: bool = True) -> Path:
    """Record the missing (or outdated) scenarios, then (re)build the cache unless it is current.

    The recordings are driven side by side, one process per usable core (each depends on its own
    seed alone, and each file is written whole or not at all), with one progress bar over them."""
    from concurrent.futures import ProcessPoolExecutor, as_completed
    from multiprocessing import get_context

    from tqdm import tqdm

    from gefu_sim.evaluation.pool import single_threaded
    from gefu_sim.machine import usable_cores

    _, cache = sim_dirs(profile)
    plan = recording_plan(profile)
    todo = [r for r in plan if not recording_is_current(r.path)]
    if len(todo) == 1 or usable_cores() == 1:
        for r in tqdm(todo, desc="record", unit="drive", disable=not progress):
            _record(r)
    elif todo:
        workers = min(len(todo), usable_cores())
        # one thread each (OpenCV's pool, OpenBLAS), as the closed loop's env processes
        with ProcessPoolExecutor(workers, mp_context=get_context("forkserver"), initializer=single_threaded) as ex:
            jobs = [ex.submit(_record, r) for r in todo]
            for job in tqdm(as_completed(jobs), total=len(jobs), desc=f"record ({workers} processes)", unit="drive",
                            disable=not progress):
                job.result()  # a failed drive raises here
    if not sim_cache_is_current(profile):
        build_cache([r.path for r in plan], cache, ProtocolConfig(), progress=progress)
    return cache


def expected_data_fingerprint(spec: PolicySpec, profile: str) -> str | None:
    """The fingerprint of the data the spec trains on, today; None when that data is not here."""
    if spec.data == "sim":
        return sim_data_fingerprint(profile)
    try:
        return Cache(spec.data).fingerprint if Path(spec.data).exists() else None
    except DataError:
        return None


def checkpoint_staleness(spec: PolicySpec, profile: str, training_seed: int = 0) -> str | None:
    """Why the GEFU checkpoint of `spec` does not match what the spec asks for today, or None.

    A checkpoint whose training was interrupted is stale until it resumes and finishes. Then
    compared with its metadata: the training data (the data fingerprint covers every source
    file and the protocol; where the data is not on this machine, the recorded protocol is
    compared instead). Training settings are not compared: a checkpoint trained with
    `gefu-sim train --epochs N` is what its user asked for. A checkpoint of another model is
    not stale but wrong, and loading it refuses (`load_checkpoint`): rebuilding would
    overwrite a file the spec may have named by mistake."""
    from gefu_sim.models.checkpoint import read_meta, unfinished_training

    path = spec.checkpoint_path(profile, training_seed=training_seed)
    if (unfinished := unfinished_training(path)) is not None:
        return unfinished
    meta = read_meta(path)
    expected = expected_data_fingerprint(spec, profile)
    if expected is not None and meta.get("data_fingerprint") != expected:
        return (f"it was trained on other data or an older protocol (data fingerprint {meta.get('data_fingerprint')}, "
                f"today's {expected})")
    if expected is None and "protocol" in meta and meta["protocol"] != ProtocolConfig().to_json():
        return "it was trained with an older data protocol"
    return None


def ensure_checkpoint(spec: PolicySpec, profile: str | None = None, build: bool = True, progress: bool = True) -> Path | None:
    """The policy's checkpoint, built with `profile` when missing or stale (a GEFU checkpoint
    whose metadata does not match the spec's model, profile or data: `checkpoint_staleness`).
    With build=False a missing or stale checkpoint is a UserError naming the commands that
    build it. None for expert/straight."""
    if not spec.learned:
        return None
    profile = profile or spec.profile
    path = spec.checkpoint_path(profile)
    stale = checkpoint_staleness(spec, profile) if path.exists() and spec.type == "gefu" else None
    if path.exists() and stale is None:
        return path
    state = "is missing" if stale is None else f"is stale: {stale}"
    if not build:
        verb = "build" if stale is None else "rebuild"
        raise UserError(f"policy {spec.name}: checkpoint {path} {state}; {verb} it with: {build_commands(spec, profile)} "
                        f"(or drop --no-build)")
    if progress:
        print(f"policy {spec.name}: checkpoint {path} {state}; building it ({profile} profile)")
    if spec.type == "sb3":
        from gefu_sim.policies.sb3_train import train_baseline

        train_baseline(spec.obs, path, curve_dir=workspace() / "results" / "closed_loop", progress=progress)
        return path
    from gefu_sim.models.profiles import get_profile
    from gefu_sim.models.train import train_policy

    data = sim_cache(profile, progress) if spec.data == "sim" else Path(spec.data)
    train_policy(spec, data, get_profile(profile), path, progress=progress)
    return path


def policy_fingerprint(spec: PolicySpec, profile: str | None = None, training_seed: int = 0) -> str:
    """Identity of what a policy is: its spec and, for learned ones, the checkpoint's bytes (a
    content hash, so a checkpoint copied to another machine keeps its identity and the shards
    evaluated there merge; retrained weights change it) and, for GEFU models, the precision its
    inference runs in here (bf16 or fp32: a checkpoint driven on a CPU with and one without bf16
    matmul gives different rows)."""
    h = hashlib.sha256(json.dumps({"type": spec.type, "model": spec.model, "strategy": spec.strategy,
                                   "obs": spec.obs}, sort_keys=True).encode())
    if spec.learned:
        path = spec.checkpoint_path(profile or spec.profile, training_seed=training_seed if spec.type == "gefu" else 0)
        if path.exists():
            with open(path, "rb") as fh:
                for block in iter(lambda: fh.read(1 << 22), b""):
                    h.update(block)
            if spec.type == "gefu":
                from gefu_sim.models.checkpoint import read_meta
                from gefu_sim.policies.gefu_model import inference_precision

                h.update(inference_precision(read_meta(path)).encode())
    return h.hexdigest()[:16]
