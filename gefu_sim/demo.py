"""The README's main command while the closed loop is not there yet: sensor demos."""

from __future__ import annotations

from pathlib import Path

import numpy as np
from tqdm import tqdm

from gefu_sim.bench.sensors import SUBSTEP_US, driving_content
from gefu_sim.media import colour_events, gray_to_rgb, hstack_panels, label, write_video
from gefu_sim.sensors import APSConfig, APSSensor, DVSConfig, DVSEmulator, event_histogram


def sensor_demo(out_dir: Path, n_frames: int = 120, seed: int = 0) -> list[Path]:
    """Pan a synthetic roadside texture past both sensor models, in daylight and 1000× darker.

    Writes sensor_demo.gif: APS | DVS per light level, one row each; returns the paths.
    """
    frames = driving_content(n_frames, seed=seed)
    rows = {}
    for name, gain in (("day", 1.0), ("night (1000x darker)", 1e-3)):
        dvs = DVSEmulator(frames.shape[2], frames.shape[1], DVSConfig.preset("davis346"), seed=seed)
        aps = APSSensor(APSConfig(exposure_mode="auto"), seed=seed)
        dvs.reset(frames[0] * gain, 0)
        panels = []
        for k in tqdm(range(5, n_frames, 5), desc=f"sensor demo, {name}", unit="step"):
            sub = frames[k - 4 : k + 1] * gain  # 5 sub-frames at 100 Hz = one 50 ms policy step
            times = (np.arange(k - 4, k + 1)) * SUBSTEP_US
            ev = np.concatenate([dvs.step(f, t) for f, t in zip(sub, times) if t > (k - 5) * SUBSTEP_US])
            image = aps.capture(sub, times)
            counts = event_histogram(ev, frames.shape[2], frames.shape[1])
            panels.append(hstack_panels([label(gray_to_rgb(image), f"APS {name}"),
                                         label(colour_events(counts), "DVS 50 ms")], 260))
        rows[name] = panels
    stacked = [np.concatenate(pair, axis=0) for pair in zip(*rows.values())]
    path = out_dir / "sensor_demo.gif"
    write_video(path, stacked, fps=20)
    return [path]
