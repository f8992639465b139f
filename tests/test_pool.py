"""The closed loop's env pool (issue 12): torch threads from the CPU affinity, one pool reused
across policies and scenarios, the top-down view drawn only for the filmed env, no padding
episodes."""

from __future__ import annotations

import numpy as np

from gefu_sim.env.scenario import load_scenario
from gefu_sim.evaluation import pool as pool_mod
from gefu_sim.evaluation.pool import EnvPool, inference_threads
from gefu_sim.evaluation.rollout import rollout
from gefu_sim.policies.base import ExpertPolicy, StraightPolicy


def test_inference_threads_come_from_the_cpu_affinity_not_the_core_count(monkeypatch):
    monkeypatch.setattr(pool_mod.os, "sched_getaffinity", lambda pid: {0, 1, 2}, raising=False)
    monkeypatch.setattr(pool_mod.os, "cpu_count", lambda: 64)
    assert inference_threads(1) == 3  # one env in this process: all allowed cores
    assert inference_threads(2) == 2  # two env processes beside: what they leave, plus one
    assert inference_threads(8) == 1  # never fewer than one


class _CountingPool(EnvPool):
    """An in-process pool that counts resets, steps per reset, and top-down renders."""

    def __init__(self) -> None:
        super().__init__(1)
        self.resets, self.steps, self.topdowns = [], 0, 0

    def reset(self, scenario, seeds, seconds, events=False):
        self.resets.append((scenario.name, tuple(seeds)))
        return super().reset(scenario, seeds, seconds, events)

    def step(self, actions):
        self.steps += 1
        return super().step(actions)

    def topdown_image(self):
        self.topdowns += 1
        return super().topdown_image()


def test_one_pool_serves_every_policy_and_scenario_and_films_only_when_asked():
    pool = _CountingPool()
    try:
        env = None
        for policy in (ExpertPolicy(), StraightPolicy()):
            for name in ("lane_keeping", "racetrack"):
                sc = load_scenario(name)
                film = [] if (policy.name == "expert" and name == "racetrack") else None
                rows = list(rollout(policy, sc, [7], 0.5, pool, film=film))
                assert len(rows) == 1 and rows[0]["scenario"] == name
                assert env is None or pool._local is env  # the same env object, reset into each scenario
                env = pool._local
                if film is not None:
                    assert len(film) == 10  # 0.5 s at 20 Hz, each step's panel
        assert [r[0] for r in pool.resets] == ["lane_keeping", "racetrack"] * 2
        assert pool.topdowns == 10  # only the filmed (policy, scenario) drew its top-down view
        assert pool.steps == 4 * 10  # no padding: every step belonged to an asked-for episode
    finally:
        pool.close()


def test_the_last_round_steps_only_the_envs_it_needs():
    """3 episodes on a pool of 2 envs: rounds of 2 then 1, and the second round's single env is
    the only one stepped (no padding episode on the idle env)."""
    with EnvPool(2) as pool:
        calls = []
        real_call = pool._call

        def counting(cmd, args):
            calls.append((cmd, len(args)))
            return real_call(cmd, args)

        pool._call = counting
        rows = list(rollout(ExpertPolicy(), load_scenario("lane_keeping"), [1, 2, 3], 0.25, pool))
    assert [r["seed"] for r in rows] == [1, 2, 3]
    resets = [n for cmd, n in calls if cmd == "reset"]
    assert resets == [2, 1]
    assert np.all([n <= 1 for cmd, n in calls[calls.index(("reset", 1)):] if cmd == "step"])
