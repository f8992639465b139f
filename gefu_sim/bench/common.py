"""Timing helpers shared by the benchmarks: medians over repeats, JSON output, tables."""

from __future__ import annotations

import json
import os
import statistics
import time
from collections.abc import Callable
from pathlib import Path

import numpy as np

from gefu_sim.atomic import atomic_write_text
from gefu_sim.machine import machine_facts


def median_seconds(fn: Callable[[], object], repeats: int = 5, warmup: int = 1) -> float:
    """Median wall time of fn() over `repeats` runs after `warmup` runs."""
    for _ in range(warmup):
        fn()
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t0)
    return statistics.median(times)


def machine() -> dict:
    """gefu_sim.machine's facts, plus what a benchmark's reader may ask about: numpy, and the
    cores the OS shows beside the ones this process may use."""
    return {**machine_facts(), "numpy": np.__version__, "cores_visible": os.cpu_count(),
            "affinity": sorted(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else None}


def pin_one_core() -> None:
    """Targets are per core: pin this process to one core where the OS allows it."""
    if hasattr(os, "sched_setaffinity"):
        os.sched_setaffinity(0, {min(os.sched_getaffinity(0))})


def write_results(name: str, rows: list[dict], out_dir: Path, extra: dict | None = None) -> Path:
    return atomic_write_text(out_dir / f"{name}.json",
                             json.dumps({"benchmark": name, "machine": machine(), **(extra or {}), "rows": rows}, indent=2))


def print_table(rows: list[dict], columns: list[str]) -> None:
    widths = [max(len(c), *(len(_fmt(r.get(c))) for r in rows)) for c in columns]
    print("  ".join(c.ljust(w) for c, w in zip(columns, widths)))
    for r in rows:
        print("  ".join(_fmt(r.get(c)).ljust(w) for c, w in zip(columns, widths)))


def _fmt(v) -> str:
    if isinstance(v, float):
        return f"{v:,.3g}" if abs(v) < 1000 else f"{v:,.0f}"
    return "" if v is None else str(v)
