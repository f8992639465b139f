"""The closed loop's env pool (issue 12): torch threads from the CPU affinity, one pool reused
across policies and scenarios, the top-down view drawn only for the filmed env, no padding
episodes."""

from __future__ import annotations

import json

import numpy as np
import pytest

from gefu_sim import machine
from gefu_sim.env.scenario import load_scenario
from gefu_sim.evaluation.pool import EnvPool, inference_threads
from gefu_sim.evaluation.rollout import rollout, rollout_jobs
from gefu_sim.machine import usable_cores
from gefu_sim.policies.base import ExpertPolicy, StraightPolicy


def test_inference_threads_and_workers_come_from_the_cpu_affinity_not_the_core_count(monkeypatch):
    monkeypatch.setattr(machine.os, "sched_getaffinity", lambda pid: {0, 1, 2}, raising=False)
    monkeypatch.setattr(machine.os, "cpu_count", lambda: 64)
    assert usable_cores() == 3
    assert inference_threads(1, 0) == 3  # the env in this process waits while the policy acts
    assert inference_threads(16, 3) == 1  # beside 3 busy env processes: never fewer than one
    assert inference_threads(2, 2) == 3  # too few envs for halves: lockstep, the envs wait for the policy


def test_envs_spread_over_the_worker_processes_round_robin():
    """8 envs in 2 processes: env i in process i mod 2, so a round of 2 envs uses both."""
    with EnvPool(8, workers=2) as pool:
        assert len(pool._procs) == 2
        assert [pool._where(i) for i in range(4)] == [(0, 0), (1, 0), (0, 1), (1, 1)]


class _CountingPool(EnvPool):
    """An in-process pool that counts resets, steps per reset, and top-down renders."""

    def __init__(self) -> None:
        super().__init__(1)
        self.resets, self.steps, self.topdowns = [], 0, 0

    def reset(self, scenario, seeds, seconds, events=False):
        self.resets.append((scenario[0].name, tuple(seeds)))
        return super().reset(scenario, seeds, seconds, events)

    def step(self, actions):
        self.steps += 1
        return super().step(actions)

    def topdown_image(self, i=0):
        self.topdowns += 1
        return super().topdown_image(i)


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


def test_a_round_mixes_scenarios_the_policy_sees_alike_and_films_only_the_filmed_episodes():
    """day and night share the car and the camera: a round of 4 envs in 2 processes drives
    (day, 1), (night, 2), (day, 3), (night, 4) as two halves that take turns, then (day, 5)
    alone; each row equals the same episode driven alone in this process, and only the two
    filmed episodes draw top-down views."""
    day, night = load_scenario("day"), load_scenario("night")
    jobs = [(day, 1), (night, 2), (day, 3), (night, 4), (day, 5)]
    with EnvPool(1) as alone:
        expected = [row for sc, seed in jobs for row in rollout_jobs(ExpertPolicy(), [(sc, seed)], 0.25, alone)]
    with EnvPool(4, workers=2) as pool:
        calls, topdowns = [], []
        real_send, real_topdown = pool._send, pool.topdown_image
        pool._send = lambda cmd, envs, args: calls.append((cmd, tuple(envs))) or real_send(cmd, envs, args)
        pool.topdown_image = lambda i=0: topdowns.append(i) or real_topdown(i)
        films = {("night", 4): [], ("day", 5): []}
        rows = list(rollout_jobs(ExpertPolicy(), jobs, 0.25, pool, films))
    assert [envs for cmd, envs in calls if cmd == "reset"] == [(0, 1, 2, 3), (0,)]
    steps = [envs for cmd, envs in calls if cmd == "step"]
    assert steps[:3] == [(0, 1), (2, 3), (0, 1)] and steps[-1] == (0,)  # the halves take turns
    assert [(r["scenario"], r["seed"]) for r in rows] == [(sc.name, seed) for sc, seed in jobs]
    assert json.dumps(rows, sort_keys=True) == json.dumps(expected, sort_keys=True)  # NaN-safe, bit for bit
    assert [len(f) for f in films.values()] == [5, 5]  # 0.25 s at 20 Hz
    assert topdowns == [3] * 5 + [0] * 5  # night 4 ran in env 3 (the second half), day 5 in env 0


def test_a_learned_policys_batched_rows_repeat_bit_for_bit(tmp_path):
    """The same jobs on a pool of the same size give the same rows: the batches (the halves),
    their size and precision (bf16 weights from batch 2 where the CPU has bf16) are the same."""
    from gefu_sim.bench.closed_loop import _gefu_policy

    policy, _ = _gefu_policy("cmb", tmp_path)
    jobs = [(load_scenario("day"), 5), (load_scenario("fog"), 6), (load_scenario("night"), 7), (load_scenario("day"), 8)]
    with EnvPool(4, workers=2) as pool:  # two halves of 2 that take turns
        first = list(rollout_jobs(policy, jobs, 0.5, pool))
        again = list(rollout_jobs(policy, jobs, 0.5, pool))
    assert json.dumps(first, sort_keys=True) == json.dumps(again, sort_keys=True)
    assert first[0]["steering_smoothness_deg_per_s"] > 0  # the model steered: the rows are its own


class _FailingPolicy(StraightPolicy):
    """Zero steering that raises on its `fail_at`-th action, in the middle of a round."""

    def __init__(self, fail_at: int) -> None:
        super().__init__()
        self.calls, self.fail_at = 0, fail_at

    def act(self, obs, info):
        self.calls += 1
        if self.calls == self.fail_at:
            raise RuntimeError("policy failed")
        return super().act(obs, info)


def test_a_round_abandoned_by_an_exception_leaves_no_stale_reply_in_the_pool():
    """The policy raises while the other half's step is in flight: the same pool then drives the
    next policy's episodes exactly as it did before the failure (its replies are not one behind)."""
    sc, seeds = load_scenario("lane_keeping"), [0, 1, 2, 3]

    class Shared(_FailingPolicy):  # the round's per-half copies share one call counter
        def __copy__(self):
            return self

    with EnvPool(4, workers=2) as pool:
        expected = list(rollout(StraightPolicy(), sc, seeds, 0.5, pool))  # as a fresh pool drives them
        with pytest.raises(RuntimeError, match="policy failed"):
            list(rollout(Shared(fail_at=3), sc, seeds, 0.5, pool))
        assert pool._in_flight  # half a's step was sent and never received
        after = list(rollout(StraightPolicy(), sc, seeds, 0.5, pool))
    assert json.dumps(after, sort_keys=True, default=float) == json.dumps(expected, sort_keys=True, default=float)


def test_each_round_gets_the_inference_threads_its_own_size_leaves(monkeypatch):
    """5 episodes on a pool of 4 envs in 2 processes, 3 usable cores: the full round takes turns
    in halves (1 thread beside the 2 busy processes), the last round of 1 steps in lockstep (all
    3 cores while its env waits)."""
    import torch

    from gefu_sim.evaluation.closed_loop import evaluate_closed_loop

    class Counting(StraightPolicy):
        threads: list  # shared by the round's shallow copies

        def act(self, obs, info):
            self.threads.append((len(info["lateral_offset_m"]), torch.get_num_threads()))
            return super().act(obs, info)

    policy = Counting()
    policy.threads = []
    before = torch.get_num_threads()
    with EnvPool(4, workers=2) as pool:
        monkeypatch.setattr(machine.os, "sched_getaffinity", lambda pid: {0, 1, 2}, raising=False)
        evaluate_closed_loop(policy, [load_scenario("lane_keeping")], episodes=5, seconds=0.25, pool=pool,
                             out_dir=None, progress=False)
    assert {threads for batch, threads in policy.threads if batch == 2} == {1}  # the halves of the full round
    assert {threads for batch, threads in policy.threads if batch == 1} == {3}  # the last round, in lockstep
    assert torch.get_num_threads() == before
