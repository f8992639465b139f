"""Side-by-side pictures of what the sensors saw: APS | DVS (ON blue, OFF red) | top-down."""

from __future__ import annotations

import numpy as np

from gefu_sim.media import colour_events, gray_to_rgb, hstack_panels, label


def sensor_panels(aps: np.ndarray, dvs: np.ndarray, topdown: np.ndarray, aps_title: str) -> list[np.ndarray]:
    """Three labelled RGB uint8 panels from an APS frame (H×W), its event counts (2×H×W) and a
    top-down view (any size)."""
    return [label(gray_to_rgb(aps), aps_title), label(colour_events(dvs), "DVS ON blue / OFF red"),
            label(np.ascontiguousarray(topdown), "top-down")]


def sensor_panel(aps: np.ndarray, dvs: np.ndarray, topdown: np.ndarray, aps_title: str) -> np.ndarray:
    """The three panels side by side at the APS frame's height."""
    return hstack_panels(sensor_panels(aps, dvs, topdown, aps_title), aps.shape[0])
