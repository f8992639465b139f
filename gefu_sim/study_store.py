"""Where a study's stages keep what they made: results/ and its stage clock.

`reproduce` (gefu_sim/reproduce.py) runs the stages; `gefu-sim report` (gefu_sim/report_rewrite.py)
rewrites the report from what they stored. Both read and write through this module, so each
stored file has one writer.
"""

from __future__ import annotations

import hashlib
import json
import time
from pathlib import Path

from gefu_sim.atomic import atomic_write_text
from gefu_sim.config import ConfigError, load_json
from gefu_sim.machine import machine_line
from gefu_sim.models.checkpoint import git_commit, read_meta
from gefu_sim.paths import workspace
from gefu_sim.policies.specs import load_policy_spec
from gefu_sim.study import StudyConfig


def log(msg: str) -> None:
    print(f"[reproduce {time.strftime('%H:%M:%S')}] {msg}", flush=True)


def results_dir() -> Path:
    return workspace() / "results"


def cached_json(path: Path) -> dict | None:
    """A stage's stored JSON, or None when it is missing or unreadable: a cache that cannot be
    read is recomputed (and said so), never trusted and never a traceback."""
    if not path.exists():
        return None
    try:
        value = load_json(path, "it is recomputed")
    except ConfigError as exc:
        log(str(exc))
        return None
    return value if isinstance(value, dict) else None


class StageClock:
    """Wall time of every stage that did work, kept in results/timings.json across runs, so
    a rerun that finds most stages current still reports what the whole study cost."""

    def __init__(self, path: Path, study_name: str) -> None:
        self.path = path
        old = cached_json(path) or {}
        same = old.get("study") == study_name
        self.stages: dict[str, float] = old.get("stages", {}) if same else {}
        self.commits: dict[str, str] = old.get("commits", {}) if same else {}  # the code each stage ran
        self.machine: str | None = old.get("machine") if same else None  # where the stages last ran
        self.study_name = study_name

    def record(self, stage: str, seconds: float) -> None:
        self.stages[stage] = round(seconds, 1)
        self.commits[stage] = git_commit()
        self.machine = machine_line()
        atomic_write_text(self.path, json.dumps({"study": self.study_name, "machine": self.machine,
                                                 "stages": self.stages, "commits": self.commits}, indent=1))

    def run(self, stage: str, fn, *args, **kwargs):
        t0 = time.perf_counter()
        out = fn(*args, **kwargs)
        self.record(stage, time.perf_counter() - t0)
        return out


def stage_commits(study: StudyConfig, clock: StageClock) -> list[str]:
    """The commits whose code produced the results: from the stage clock and the checkpoints."""
    commits = set(clock.commits.values())
    for name in study.models:
        for seed in study.seeds_of(name):
            path = load_policy_spec(name).checkpoint_path(study.profile, training_seed=seed)
            if path.exists():
                commits.add(str(read_meta(path).get("git_commit", "unknown")))
    return sorted(commits)


def write_open_loop_stamp(out: Path, stamp: dict) -> None:
    """out/stamp.json: what the open-loop metrics were made from (`stamp`) and their hash."""
    atomic_write_text(out / "stamp.json", json.dumps({**stamp, "metrics": sha16(out / "metrics.csv")}))


def sha16(path: Path) -> str:
    return hashlib.sha256(path.read_bytes()).hexdigest()[:16]


def write_claims(claims: dict) -> Path:
    """results/claims.json."""
    return atomic_write_text(results_dir() / "claims.json", json.dumps(claims, indent=1))
