"""Run the DVS emulator over any video or folder of images (`gefu-sim events`)."""

from __future__ import annotations

from collections.abc import Iterator
from pathlib import Path

import cv2
import numpy as np
from tqdm import tqdm

from gefu_sim.media import colour_events, gray_to_rgb, hstack_panels, label, write_video
from gefu_sim.sensors.dvs import DVSEmulator
from gefu_sim.sensors.dvs_config import DVSConfig
from gefu_sim.sensors.event_frames import event_histogram

IMAGE_SUFFIXES = {".png", ".jpg", ".jpeg", ".bmp", ".tif", ".tiff"}
# A video's dark end is 8-bit noise, not irradiance: below 20 DN (v2e's knee) the response is
# the tangent line, so ±1 DN of noise in the shadows stays far below one threshold. With the
# simulator's dark level (1e-5, under 1 DN after the gamma decode) a static scene fired 137
# events/px/s at 2 DN and 14 at 10 DN.
VIDEO_DARK_LEVEL = (20 / 255) ** 2.2


def video_config(config: DVSConfig) -> DVSConfig:
    """`config` for display-encoded video frames: its dark level at least VIDEO_DARK_LEVEL."""
    import dataclasses

    return dataclasses.replace(config, dark_level=max(config.dark_level, VIDEO_DARK_LEVEL))


def srgb_to_linear(gray_u8: np.ndarray) -> np.ndarray:
    """8-bit display-encoded values → linear irradiance in [0, 1] (gamma 2.2)."""
    return (gray_u8.astype(np.float32) * np.float32(1 / 255)) ** np.float32(2.2)


def read_gray_frames(source: Path, fps: float | None) -> tuple[Iterator[np.ndarray], float, int]:
    """Frames of a video file or an image folder as uint8 H×W; returns (frames, fps, count)."""
    if source.is_dir():
        files = sorted(p for p in source.iterdir() if p.suffix.lower() in IMAGE_SUFFIXES)
        if not files:
            raise ValueError(f"{source} holds no images ({', '.join(sorted(IMAGE_SUFFIXES))}); "
                             "pass a video or a folder of frames")

        def gen():
            for f in files:
                img = cv2.imread(str(f), cv2.IMREAD_GRAYSCALE)
                if img is None:
                    raise ValueError(f"{f} is not a readable image")
                yield img

        return gen(), fps or 30.0, len(files)
    if not source.exists():
        raise ValueError(f"{source} does not exist; pass a video file or a folder of frames")
    cap = cv2.VideoCapture(str(source))
    if not cap.isOpened():
        raise ValueError(f"{source} is not a video OpenCV can read; pass .mp4/.avi or a folder of frames")
    count = int(cap.get(cv2.CAP_PROP_FRAME_COUNT)) or 0
    video_fps = fps or cap.get(cv2.CAP_PROP_FPS) or 30.0

    def gen():
        try:
            while True:
                ok, frame = cap.read()
                if not ok:
                    return
                yield cv2.cvtColor(frame, cv2.COLOR_BGR2GRAY)
        finally:
            cap.release()

    return gen(), video_fps, count


def events_video(source: Path, out: Path, config: DVSConfig, fps: float | None = None, seed: int = 0) -> dict:
    """Emulate events for every frame and write gray | ON/OFF side by side. Returns a summary."""
    frames, fps, count = read_gray_frames(source, fps)
    config = video_config(config)
    dt_us = round(1e6 / fps)
    stats = {"frames": 0, "events": 0, "on": 0}

    def panels():
        emu = None
        for k, gray in enumerate(tqdm(frames, total=count or None, desc="events", unit="frame")):
            linear = srgb_to_linear(gray)
            if emu is None:
                emu = DVSEmulator(gray.shape[1], gray.shape[0], config, seed=seed)
                emu.reset(linear, 0)
                counts = np.zeros((2,) + gray.shape, np.int32)
            else:
                ev = emu.step(linear, k * dt_us)
                counts = event_histogram(ev, gray.shape[1], gray.shape[0])
                stats["events"] += len(ev)
                stats["on"] += int(ev["p"].sum())
            stats["frames"] += 1
            yield hstack_panels(
                [label(gray_to_rgb(gray), "grayscale"), label(colour_events(counts), "events ON blue / OFF red")],
                gray.shape[0],
            )

    write_video(out, panels(), fps)
    return {**stats, "fps": fps, "out": str(out)}
