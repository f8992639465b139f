"""Sensor benchmark: DVS, APS and histogram throughput on 346×260 content, one core.

Each figure sits next to a plain baseline run in the same process: for the DVS a per-frame
log-difference (one event per pixel and frame, no state beyond the last frame), for the
histogram numpy's np.add.at, for the APS a plain average of the sub-frames.
"""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np

from gefu_sim.bench.common import median_seconds, pin_one_core, print_table, write_results
from gefu_sim.sensors import APSConfig, APSSensor, DVSConfig, DVSEmulator, event_histogram, make_events

W, H = 346, 260
N_FRAMES = 200
SUBSTEP_US = 10_000  # 100 Hz, the env's sub-step rate


def driving_content(n: int = N_FRAMES, shift_px: int = 2, seed: int = 0) -> np.ndarray:
    """Low-contrast smooth texture with a few sharp posts, panned 2 px a frame (at 100 Hz,
    200 px/s, the image speed of roadside objects at highway speed): N×H×W irradiance."""
    rng = np.random.default_rng(seed)
    width = W + shift_px * n
    tex = cv2.GaussianBlur(rng.random((H, width)).astype(np.float32), (0, 0), 6)
    tex = (tex - tex.min()) / (tex.max() - tex.min())
    tex = 0.2 + 0.1 * tex
    tex[:, ::90] *= 0.4  # dark posts: sharp edges like roadside objects
    return np.stack([tex[:, k * shift_px : k * shift_px + W] for k in range(n)])


def dense_content(n: int = N_FRAMES, seed: int = 1) -> np.ndarray:
    """High-contrast noise moving 6 px a frame: nearly every pixel fires every frame."""
    rng = np.random.default_rng(seed)
    width = W + 6 * n
    tex = np.exp(rng.uniform(-4.0, 0.0, (H, width))).astype(np.float32)
    return np.stack([tex[:, k * 6 : k * 6 + W] for k in range(n)])


def run_dvs(frames: np.ndarray, preset: str) -> int:
    emu = DVSEmulator(W, H, DVSConfig.preset(preset), seed=0)
    emu.reset(frames[0], 0)
    return sum(len(emu.step(f, (k + 1) * SUBSTEP_US)) for k, f in enumerate(frames[1:]))


def run_log_difference(frames: np.ndarray, threshold: float = 0.2) -> int:
    prev = np.log(frames[0] + 1e-3)
    n = 0
    for k, f in enumerate(frames[1:]):
        cur = np.log(f + 1e-3)
        diff = cur - prev
        ys, xs = np.nonzero(np.abs(diff) >= threshold)
        ev = make_events(xs, ys, np.full(xs.size, (k + 1) * SUBSTEP_US), diff[ys, xs] > 0)
        n += len(ev)
        prev = cur
    return n


def run(out_dir: Path, repeats: int = 5) -> list[dict]:
    pin_one_core()
    rows = []
    contents = {"driving": driving_content(), "dense": dense_content()}
    for content, frames in contents.items():
        n_steps = len(frames) - 1
        base_events = run_log_difference(frames)
        base_s = median_seconds(lambda frames=frames: run_log_difference(frames), repeats)
        for preset in ("ideal", "davis346"):
            n_events = run_dvs(frames, preset)
            s = median_seconds(lambda frames=frames, preset=preset: run_dvs(frames, preset), repeats)
            rows.append(
                {
                    "what": f"dvs/{preset}",
                    "content": content,
                    "frames_per_s": n_steps / s,
                    "events_per_s": n_events / s,
                    "events_per_frame": n_events / n_steps,
                    "baseline": "log-difference",
                    "baseline_frames_per_s": n_steps / base_s,
                    "baseline_events_per_frame": base_events / n_steps,
                    "speed_vs_baseline": base_s / s,
                }
            )

    frames = contents["driving"][:6]
    aps = APSSensor(APSConfig(exposure_mode="auto"), seed=0)
    times = np.arange(1, 6) * SUBSTEP_US

    def capture():
        for _ in range(50):
            aps.capture(frames[1:], times)

    def plain_average():
        for _ in range(50):
            np.rint(255 * np.clip(frames[1:].mean(axis=0), 0, 1) ** (1 / 2.2)).astype(np.uint8)

    s, base_s = median_seconds(capture, repeats), median_seconds(plain_average, repeats)
    rows.append(
        {"what": "aps/5 sub-frames", "content": "driving", "frames_per_s": 50 / s,
         "baseline": "plain average", "baseline_frames_per_s": 50 / base_s, "speed_vs_baseline": base_s / s}
    )

    rng = np.random.default_rng(0)
    n = 5_000_000
    ev = make_events(rng.integers(0, W, n), rng.integers(0, H, n), np.arange(n), rng.random(n) < 0.5)
    s = median_seconds(lambda: event_histogram(ev, W, H), repeats)

    def add_at():
        out = np.zeros((2, H, W), np.int32)
        np.add.at(out, ((~ev["p"]).astype(np.intp), ev["y"], ev["x"]), 1)

    base_s = median_seconds(add_at, max(1, repeats // 2))
    rows.append(
        {"what": "histogram 2×H×W", "content": "random", "events_per_s": n / s,
         "baseline": "np.add.at", "baseline_events_per_s": n / base_s, "speed_vs_baseline": base_s / s}
    )
    targets = {"dvs/davis346 driving frames_per_s": 1000, "dvs dense events_per_s": 10e6, "histogram events_per_s": 50e6}
    write_results("sensors", rows, out_dir, {"targets": targets, "note": "one core, medians over repeats"})
    print_table(rows, ["what", "content", "frames_per_s", "events_per_s", "events_per_frame", "baseline", "speed_vs_baseline"])
    return rows
