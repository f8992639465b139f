"""Data benchmark: DDD17 → training cache throughput (events/s) and peak memory.

A 10-minute raw recording is written by gefu-sim's writer (500 k events/s in 10 ms packets,
a DDD17-like highway rate; APS frames at 2 Hz to keep the file near 2.5 GB), then turned into
a cache by `build_cache` (streaming). The naive baseline, run in the same benchmark, reads the
whole dvs table into memory first; its memory grows with the recording (about 1.5 GB per
minute at this rate), so it is measured on 1- and 2-minute recordings, the streaming build on
1, 2 and 10. Each runs in its own process pinned to one core; peak memory is that process's
maximum resident set size.
"""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np

from gefu_sim.bench.common import print_table, write_results

MINUTES = 10
EVENTS_PER_PACKET = 5000
FRAME_EVERY_PACKETS = 50  # 2 Hz


def make_recording(path: Path, minutes: float = MINUTES, seed: int = 0) -> dict:
    from gefu_sim.data.ddd17_format import CHUNK_ROWS, SIGNALS
    from gefu_sim.data.writer import RawWriter
    from gefu_sim.sensors.events import make_events

    rng = np.random.default_rng(seed)
    origin = 5_000_000
    w = RawWriter(path, device_origin_us=origin, extra={"condition": "bench"})
    n_packets = int(minutes * 60 * 100)
    img = rng.integers(0, 256, (260, 346), dtype=np.uint8)
    for k in range(n_packets):
        t = np.sort(rng.integers(k * 10_000, (k + 1) * 10_000, EVENTS_PER_PACKET))
        w.add_events(make_events(rng.integers(0, 346, t.size), rng.integers(0, 260, t.size), t, rng.random(t.size) < 0.5),
                     origin)
        if (k + 1) % FRAME_EVERY_PACKETS == 0:
            w.add_frame(img, (k + 1) * 10_000, 2000, origin)
    n_sig = (int(minutes * 60 * 10) // CHUNK_ROWS + 1) * CHUNK_ROWS
    for i in range(n_sig):
        t = origin + int(i * minutes * 60e6 / n_sig)
        for name in SIGNALS:
            w.add_signal(name, t, 0.0)
        w._signals["steering_wheel_angle"][-1] = (w.host_us(t), float(30 * np.sin(i / 50)))
        w._signals["vehicle_speed"][-1] = (w.host_us(t), 50.0)
    return w.close()


_STREAMING = """
import json, os, resource, sys, time
os.sched_setaffinity(0, {min(os.sched_getaffinity(0))})
from gefu_sim.data.cache import build_cache
t0 = time.perf_counter()
s = build_cache([sys.argv[1]], sys.argv[2], progress=False)
dt = time.perf_counter() - t0
print(json.dumps({"seconds": dt, "events": s["events"], "samples": s["samples"],
                  "peak_rss_mib": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024}))
"""

# Naive: the whole dvs table into memory, decode every packet, then bin. What a direct port
# of ddd20-utils' export.py loop without its queues would do.
_NAIVE = """
import json, os, resource, sys, time
import numpy as np, h5py
os.sched_setaffinity(0, {min(os.sched_getaffinity(0))})
from gefu_sim.data.ddd17_format import HEADER, HEADER_SIZE, POLARITY, decode_polarity
from gefu_sim.sensors.event_frames import event_histogram
from gefu_sim.sensors.events import make_events
t0 = time.perf_counter()
with h5py.File(sys.argv[1], "r") as h5:
    rows = h5["dvs/data"][:]
parts = []
for host, head, payload in rows:
    if len(head) != HEADER_SIZE:
        continue
    h = HEADER.unpack(head.tobytes())
    if h[0] == POLARITY:
        x, y, t, p = decode_polarity(payload, h[5])
        parts.append(make_events(x, y, t.astype(np.int64), p))
ev = np.concatenate(parts)
edges = np.searchsorted(ev["t"], np.arange(ev["t"][0], ev["t"][-1], 50_000))
frames = [event_histogram(ev[a:b], 346, 260) for a, b in zip(edges[:-1], edges[1:])]
dt = time.perf_counter() - t0
print(json.dumps({"seconds": dt, "events": int(len(ev)), "samples": len(frames),
                  "peak_rss_mib": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024}))
"""


def _run(code: str, *args: str) -> dict:
    r = subprocess.run([sys.executable, "-c", code, *args], capture_output=True, text=True, check=True)
    return json.loads(r.stdout.strip().splitlines()[-1])


def run(out_dir: Path, repeats: int = 1) -> list[dict]:
    work = Path("data/bench")
    work.mkdir(parents=True, exist_ok=True)
    recordings = {}
    for minutes in (1, 2, MINUTES):
        rec = work / f"bench_{minutes}min_{EVENTS_PER_PACKET}.hdf5"
        if not rec.exists():
            made = make_recording(rec, minutes=minutes)
            print(f"wrote {rec}: {made['events']:,} events")
        recordings[minutes] = rec
    rows = []
    cases = [("streaming build_cache", _STREAMING, m) for m in (1, 2, MINUTES)]
    cases += [("naive: whole file in memory", _NAIVE, m) for m in (1, 2)]
    for name, code, minutes in cases:
        results = [_run(code, str(recordings[minutes]), str(work / "bench_cache.h5")) for _ in range(max(1, repeats))]
        best = sorted(results, key=lambda r: r["seconds"])[len(results) // 2]
        rows.append({"what": name, "minutes": minutes, "events": best["events"], "seconds": best["seconds"],
                     "events_per_s": best["events"] / best["seconds"], "peak_rss_mib": best["peak_rss_mib"]})
    streaming2 = next(r for r in rows if r["what"].startswith("streaming") and r["minutes"] == 2)
    naive2 = next(r for r in rows if r["what"].startswith("naive") and r["minutes"] == 2)
    streaming2["speed_vs_naive"] = naive2["seconds"] / streaming2["seconds"]
    (work / "bench_cache.h5").unlink(missing_ok=True)
    size_mib = recordings[MINUTES].stat().st_size / 2**20
    write_results("data", rows, out_dir, {"recording_mib_10min": size_mib, "event_rate_per_s": EVENTS_PER_PACKET * 100,
                                          "targets": {"events_per_s": 20e6, "peak_rss_mib": 2048},
                                          "note": "one core, separate processes; the streaming build also crops, "
                                                  "splits, balances, computes statistics and writes an lzf cache"})
    print_table(rows, ["what", "minutes", "events", "seconds", "events_per_s", "peak_rss_mib", "speed_vs_naive"])
    return rows
