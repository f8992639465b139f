"""Pictures and videos: event-frame colouring and atomic GIF/MP4 writing."""

from __future__ import annotations

import os
import tempfile
from pathlib import Path
from typing import Iterable

import cv2
import numpy as np

VIDEO_SUFFIXES = (".mp4", ".gif")


def colour_events(counts: np.ndarray, saturate_at: int = 3) -> np.ndarray:
    """(2, H, W) ON/OFF counts → H×W×3 uint8 RGB: ON blue, OFF red (as Maqueda et al.'s PNGs), black when silent."""
    on = np.minimum(counts[0].astype(np.float32) / saturate_at, 1.0)
    off = np.minimum(counts[1].astype(np.float32) / saturate_at, 1.0)
    rgb = np.zeros(counts.shape[1:] + (3,), np.float32)
    rgb[..., 0] = off
    rgb[..., 2] = on
    rgb[..., 1] = 0.25 * np.minimum(on, off)
    return (rgb * 255).astype(np.uint8)


def gray_to_rgb(gray: np.ndarray) -> np.ndarray:
    return np.repeat(gray[..., None], 3, axis=2)


def label(image: np.ndarray, text: str) -> np.ndarray:
    """Draw a small caption in the top-left corner (in place; returns the image)."""
    cv2.putText(image, text, (4, 14), cv2.FONT_HERSHEY_SIMPLEX, 0.4, (0, 0, 0), 3, cv2.LINE_AA)
    cv2.putText(image, text, (4, 14), cv2.FONT_HERSHEY_SIMPLEX, 0.4, (255, 255, 255), 1, cv2.LINE_AA)
    return image


def hstack_panels(panels: list[np.ndarray], height: int) -> np.ndarray:
    """Resize RGB panels to a common height and place them side by side."""
    out = []
    for p in panels:
        h, w = p.shape[:2]
        out.append(p if h == height else cv2.resize(p, (max(1, round(w * height / h)), height), interpolation=cv2.INTER_AREA))
    return np.concatenate(out, axis=1)


def check_video_path(path: str | Path) -> Path:
    path = Path(path)
    if path.suffix.lower() not in VIDEO_SUFFIXES:
        raise ValueError(f"output {path} must end in {' or '.join(VIDEO_SUFFIXES)}")
    return path


def write_video(path: str | Path, frames: Iterable[np.ndarray], fps: float) -> int:
    """Write RGB uint8 frames to .mp4 (OpenCV, mp4v) or .gif (Pillow), atomically.

    The file appears under its name only once complete. Returns the number of frames.
    """
    path = check_video_path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(suffix=path.suffix, dir=path.parent, prefix=f".{path.stem}.")
    os.close(fd)
    umask = os.umask(0)
    os.umask(umask)
    os.chmod(tmp, 0o666 & ~umask)  # mkstemp creates 0600; the result should read like any file
    try:
        n = _write_gif(tmp, frames, fps) if path.suffix.lower() == ".gif" else _write_mp4(tmp, frames, fps)
        os.replace(tmp, path)
        return n
    finally:
        if os.path.exists(tmp):
            os.unlink(tmp)


def _write_mp4(tmp: str, frames: Iterable[np.ndarray], fps: float) -> int:
    writer = None
    n = 0
    try:
        for frame in frames:
            if writer is None:
                h, w = frame.shape[:2]
                writer = cv2.VideoWriter(tmp, cv2.VideoWriter_fourcc(*"mp4v"), fps, (w - w % 2, h - h % 2))
                if not writer.isOpened():
                    raise RuntimeError("OpenCV could not open an mp4 writer")
            writer.write(cv2.cvtColor(frame[: h - h % 2, : w - w % 2], cv2.COLOR_RGB2BGR))
            n += 1
    finally:
        if writer is not None:
            writer.release()
    return n


def _write_gif(tmp: str, frames: Iterable[np.ndarray], fps: float) -> int:
    from PIL import Image  # Pillow comes with matplotlib

    images = [Image.fromarray(f) for f in frames]
    if not images:
        raise ValueError("no frames to write")
    images[0].save(tmp, format="GIF", save_all=True, append_images=images[1:], duration=round(1000 / fps), loop=0)
    return len(images)


def save_png(path: str | Path, rgb: np.ndarray) -> None:
    """Atomic PNG write of an RGB uint8 image."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.stem}.tmp.png")
    if not cv2.imwrite(str(tmp), cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR)):
        raise RuntimeError(f"could not write {path}")
    os.replace(tmp, path)
