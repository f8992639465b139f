"""The per-episode store: every finished closed-loop episode, one JSON line, appended at once.

One file per policy (`<out_dir>/store/<policy>.jsonl`). A row is keyed by what produced it:
(policy fingerprint, scenario, seed, seconds, settings fingerprint) — the policy fingerprint
hashes the spec and the checkpoint's bytes, the settings fingerprint the scenario's content,
the intervention rule and the rollout's version — so changed weights or settings never mix
with old rows, a rerun skips what is stored (resume), and stores written on other machines
merge by concatenation. Tables, plots, `compare` and the study report are computed from it.

A crash can lose only the episodes still running: each row is one `append_line` (a single
O_APPEND write, fsynced). A torn last line is detected when read (not valid JSON, or no
newline) and dropped with a warning; identical rows are deduplicated; rows with one key but
different values (runs that are not reproducible across machines) keep the first, and say so.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import sys
from dataclasses import dataclass
from pathlib import Path

from gefu_sim.atomic import append_line, atomic_write_text
from gefu_sim.env.scenario import Scenario
from gefu_sim.env.version import SIMULATOR_VERSION
from gefu_sim.errors import UserError

# Bump when the rollout or its metrics change meaning: old rows then stop matching (as they do
# when the simulator's version changes).
# 2: a learned policy acts on batches (the halves of a round, bf16 weights where the CPU has
# bf16), not one env at a time in fp32; its rows change in their last bits and are not mixed in.
# 3: after an intervention the policy acts on the re-centred car (its sensors restarted there,
# no teleport events, the policy's own history of the env cleared), a crash is one intervention
# (the impact cleared, the car hit taken off the road); distance and survival count the first
# step.
ROLLOUT_VERSION = 3


def warn(message: str) -> None:
    print(f"gefu-sim: warning: {message}", file=sys.stderr)


def settings_fingerprint(sc: Scenario, intervention_offset_m: float | None) -> str:
    """Identity of the conditions an episode ran under: the scenario's content (not where its
    file lies), the intervention rule, the rollout's and the simulator's versions."""
    content = {k: v for k, v in dataclasses.asdict(sc).items() if k != "source"}
    key = json.dumps({"scenario": content, "intervention_offset_m": intervention_offset_m,
                      "rollout_version": ROLLOUT_VERSION, "simulator_version": SIMULATOR_VERSION},
                     sort_keys=True, default=str)
    return hashlib.sha256(key.encode()).hexdigest()[:16]


@dataclass(frozen=True, order=True)
class EpisodeKey:
    policy_fp: str
    scenario: str
    seed: int
    seconds: float | None
    settings_fp: str

    @classmethod
    def of(cls, row: dict) -> EpisodeKey:
        return cls(row["policy_fp"], row["scenario"], int(row["seed"]), row["seconds"], row["settings_fp"])


def store_path(out_dir: Path, policy: str) -> Path:
    return Path(out_dir) / "store" / f"{policy}.jsonl"


def read_rows(path: Path) -> dict[EpisodeKey, dict]:
    """The rows of one store file by key; torn or corrupt lines are dropped with a warning."""
    rows: dict[EpisodeKey, dict] = {}
    if not path.exists():
        return rows
    data = path.read_bytes()
    lines = data.split(b"\n")
    conflicts = 0
    for n, raw in enumerate(lines, 1):
        if not raw.strip():
            continue
        torn = n == len(lines)  # the last piece has no newline: a write cut short
        parsed = None if torn else _parse(raw)
        if parsed is None:
            warn(f"{path}:{n}: {'truncated' if torn else 'unreadable'} row dropped (an interrupted write); "
                 "its episode runs again")
            continue
        key, row = parsed
        if key in rows:
            conflicts += rows[key] != row
            continue
        rows[key] = row
    if conflicts:
        warn(f"{path}: {conflicts} episode(s) stored twice with different values (not reproducible across the "
             "machines that ran them); the first of each is kept")
    return rows


class EpisodeStore:
    """Append-only rows of one policy's episodes."""

    def __init__(self, path: Path) -> None:
        self.path = Path(path)
        self.rows = read_rows(self.path)
        if self.path.exists() and self.path.stat().st_size:
            with open(self.path, "rb") as fh:
                fh.seek(-1, 2)
                torn = fh.read(1) != b"\n"
            if torn:  # end the torn line, so the next row does not join it and get dropped with it
                append_line(self.path, "")

    def __contains__(self, key: EpisodeKey) -> bool:
        return key in self.rows

    def append(self, row: dict) -> None:
        key = EpisodeKey.of(row)
        if key in self.rows:
            return
        append_line(self.path, json.dumps(row, default=float, allow_nan=True))
        self.rows[key] = row


def _parse(line: bytes) -> tuple[EpisodeKey, dict] | None:
    """One store line as (its key, its row), or None when it is not one (torn, corrupt, another JSON)."""
    try:
        row = json.loads(line)
        return EpisodeKey.of(row), row
    except (ValueError, KeyError, TypeError, AttributeError):
        return None


def _first_row(path: Path) -> dict | None:
    """The first line of `path` that is a store row, or None when none is (a results JSON, an
    HDF5 file, an empty file): read from the first 1 MiB only. A torn line before it (a write
    cut short, which a resumed run appends after) is passed over, as read_rows drops it."""
    with open(path, "rb") as fh:
        head = fh.read(1 << 20)
    return next((parsed[1] for parsed in map(_parse, head.split(b"\n")) if parsed is not None), None)


def merge_stores(sources: list[Path], out: Path) -> dict:
    """Merge store files into `out` (deduplicated, in key order), with the rows `out` already
    holds; returns counts. Every source must be a store of the same policy as the others
    (checked before anything is written): merging a results JSON used to empty `out`."""
    sources = [Path(s) for s in sources]
    if out.exists() and out.resolve() not in {s.resolve() for s in sources}:
        sources.append(out)  # merged into, not overwritten
    policies = {}
    for src in sources:
        row = _first_row(src)
        if row is None:
            raise UserError(f"merge: {src} is not an episode store (its first line is no episode row); pass "
                            f"<out_dir>/closed_loop/store/<policy>.jsonl files")
        policies.setdefault(str(row.get("policy")), src)
    if len(policies) > 1:
        raise UserError(f"merge: the stores hold different policies ({', '.join(f'{p} in {s}' for p, s in policies.items())}); "
                        f"merge each policy's stores into its own file")
    merged: dict[EpisodeKey, dict] = {}
    total = 0
    for src in sources:
        rows = read_rows(src)
        total += len(rows)
        for key, row in rows.items():
            if key in merged and merged[key] != row:
                warn(f"{src}: episode {key.scenario} seed {key.seed} differs from an earlier store's; the first is kept")
            merged.setdefault(key, row)
    text = "".join(json.dumps(merged[k], default=float) + "\n" for k in sorted(merged, key=_sort_key))
    atomic_write_text(out, text)
    return {"out": str(out), "rows": len(merged), "read": total, "duplicates": total - len(merged)}


def _sort_key(key: EpisodeKey):
    return (key.policy_fp, key.scenario, key.seed, -1.0 if key.seconds is None else key.seconds, key.settings_fp)
