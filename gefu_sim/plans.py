"""The closed-loop plan a study or a sweep drives: episodes, their length and the first seed."""

from __future__ import annotations

from dataclasses import dataclass

from gefu_sim.config import require
from gefu_sim.conventions import EVALUATION_SEED, MAX_EPISODE_S


@dataclass(frozen=True)
class ClosedLoopPlan:
    episodes: int = 2  # per condition (or sweep value) and training seed
    seconds: float = 15.0
    seed: int = EVALUATION_SEED  # the first episode's seed; the others follow

    def __post_init__(self) -> None:
        require(isinstance(self.episodes, int) and 1 <= self.episodes <= 10_000, "episodes", self.episodes, "in [1, 10000]")
        require(0 < self.seconds <= MAX_EPISODE_S, "seconds", self.seconds, f"in (0, {MAX_EPISODE_S:g}] s")
        require(isinstance(self.seed, int) and self.seed >= 0, "seed", self.seed, "an integer >= 0")
