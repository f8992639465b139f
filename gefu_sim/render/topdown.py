"""highway-env's own top-down render as linear irradiance, the ego told apart from traffic."""

from __future__ import annotations

import numpy as np
from highway_env.envs.common.graphics import EnvViewer

from gefu_sim.render.camera import CameraConfig

EGO_RGB = (255, 255, 255)  # white; highway-env draws the ego (177) and IDM cars (176) alike in gray
RGB_WEIGHTS = np.array([0.2989, 0.5870, 0.1140], np.float32)


class TopdownRenderer:
    """Offscreen EnvViewer sized to the camera; returns H×W float32 irradiance."""

    def __init__(self, env, camera: CameraConfig, light_level: float) -> None:
        config = dict(env.config)
        config.update(
            screen_width=camera.width,
            screen_height=camera.height,
            scaling=camera.topdown_scaling,
            centering_position=[0.5, 0.5],
            offscreen_rendering=True,
        )
        self.viewer = EnvViewer(env, config=config)
        self.env = env
        self.light_level = light_level

    def render(self) -> np.ndarray:
        self.env.vehicle.color = EGO_RGB
        self.viewer.display()
        rgb = self.viewer.get_image()  # H×W×3 (get_image already moves W×H to H×W)
        gray = rgb.astype(np.float32) @ RGB_WEIGHTS
        return (gray * np.float32(1 / 255)) ** np.float32(2.2) * np.float32(self.light_level)

    def close(self) -> None:
        self.viewer.close()
