"""Observations of the SB3 baselines, built the same way for training (a gymnasium
wrapper) and for the closed-loop runner (batched arrays)."""

from __future__ import annotations

import cv2
import gymnasium as gym
import numpy as np
from gymnasium import spaces

from gefu_sim.config import ConfigError

STATE_DIM = 6  # lateral offset, heading error, curvature at 0/15/30 m, speed / 30
IMAGE_SIDE = 84  # the Atari/SB3 CnnPolicy convention


def _image(kind: str, aps: np.ndarray, dvs: np.ndarray) -> np.ndarray:
    """(1, 84, 84) uint8: the APS frame, or the DVS ON+OFF counts (×32, saturating)."""
    img = aps if kind == "aps" else np.minimum(dvs.astype(np.uint16).sum(0) * 32, 255).astype(np.uint8)
    return cv2.resize(img, (IMAGE_SIDE, IMAGE_SIDE), interpolation=cv2.INTER_AREA)[None]


def sb3_observation(kind: str, obs: dict, infos: dict) -> np.ndarray:
    if kind == "state":
        return np.asarray(infos["state"], np.float32).reshape(-1, STATE_DIM)
    return np.stack([_image(kind, a, d) for a, d in zip(obs["aps"], obs["dvs"])])


class SB3Observation(gym.Wrapper):
    """Replaces the Dict observation by the baseline's: privileged state or an 84×84 image."""

    def __init__(self, env: gym.Env, kind: str) -> None:
        super().__init__(env)
        if kind not in ("state", "aps", "dvs"):
            raise ConfigError(f"obs must be state, aps or dvs, got {kind!r}")
        self.kind = kind
        self.observation_space = (spaces.Box(-np.inf, np.inf, (STATE_DIM,), np.float32) if kind == "state"
                                  else spaces.Box(0, 255, (1, IMAGE_SIDE, IMAGE_SIDE), np.uint8))

    def _convert(self, obs, info):
        if self.kind == "state":
            return np.asarray(info["state"], np.float32)
        return _image(self.kind, obs["aps"], obs["dvs"])

    def reset(self, **kwargs):
        obs, info = self.env.reset(**kwargs)
        return self._convert(obs, info), info

    def step(self, action):
        obs, reward, terminated, truncated, info = self.env.step(action)
        return self._convert(obs, info), reward, terminated, truncated, info
