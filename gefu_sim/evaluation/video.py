"""Rollout video panels: the APS frame with the policy's and the expert's steering-wheel
needles, the DVS event frame and highway-env's top-down view, side by side."""

from __future__ import annotations

import math

import cv2
import numpy as np

from gefu_sim.media import hstack_panels
from gefu_sim.render.panels import sensor_panels


def _steering_gauge(panel: np.ndarray, predicted_deg: float, expert_deg: float) -> np.ndarray:
    """Draw the commanded (green) and the expert's (yellow) steering-wheel angles as needles."""
    h = panel.shape[0]
    centre, radius = (60, h - 12), 45
    cv2.ellipse(panel, centre, (radius, radius), 0, 180, 360, (200, 200, 200), 1, cv2.LINE_AA)
    for deg, colour in ((expert_deg, (255, 220, 0)), (predicted_deg, (0, 255, 0))):
        a = math.radians(np.clip(deg, -180, 180) / 2)  # ±180° of wheel over the half circle; + = left
        tip = (int(centre[0] - radius * math.sin(a)), int(centre[1] - radius * math.cos(a)))
        cv2.line(panel, centre, tip, colour, 2, cv2.LINE_AA)
    cv2.putText(panel, f"policy {predicted_deg:+.0f} deg", (112, h - 28), cv2.FONT_HERSHEY_SIMPLEX, 0.4, (0, 255, 0), 1,
                cv2.LINE_AA)
    cv2.putText(panel, f"expert {expert_deg:+.0f} deg", (112, h - 12), cv2.FONT_HERSHEY_SIMPLEX, 0.4, (255, 220, 0), 1,
                cv2.LINE_AA)
    return panel


def video_panel(aps, dvs, topdown, scenario: str, policy: str, predicted_deg: float, expert_deg: float) -> np.ndarray:
    panels = sensor_panels(aps, dvs, topdown, f"APS {scenario} - {policy}")
    panels[0] = _steering_gauge(panels[0], predicted_deg, expert_deg)
    return hstack_panels(panels, aps.shape[0])
