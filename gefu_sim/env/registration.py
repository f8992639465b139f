"""Environment ids registered on `import gefu_sim` (gymnasium.make("gefu_sim/...", scenario=...))."""

from __future__ import annotations

import gymnasium as gym

TASK_IDS = {
    "country_road": "gefu_sim/CountryRoad-v0",
    "racetrack": "gefu_sim/Racetrack-v0",
    "lane_keeping": "gefu_sim/LaneKeeping-v0",
}


def register_envs() -> None:
    for task, env_id in TASK_IDS.items():
        if env_id not in gym.registry:
            gym.register(id=env_id, entry_point="gefu_sim.env.driving:GefuDrivingEnv", kwargs={"task": task},
                         disable_env_checker=True)


def make_env(scenario, **kwargs) -> gym.Env:
    """gym.make for a scenario's own task (scenario: a name in envs/, a path, or a Scenario)."""
    from gefu_sim.env.scenario import load_scenario

    sc = load_scenario(scenario)
    return gym.make(TASK_IDS[sc.task], scenario=sc, **kwargs)
