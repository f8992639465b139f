"""An env pool that lives for a whole `evaluate` / `reproduce` run.

N driving envs, each in its own process (N = 1: in this process), reset into any scenario and
seed, stepped as a batch of the first m ≤ N of them, so a round of m episodes needs no padding
envs. One process pool serves every (policy, scenario) pair of a run, instead of a fresh
AsyncVectorEnv each (whose start-up, 1–2 s per process, was paid ~100 times per study).

Only env 0 can film: `topdown_image()` is rendered there alone, when a video is being made.
"""

from __future__ import annotations

import multiprocessing as mp
import os
import traceback

import numpy as np

from gefu_sim.env.driving import GefuDrivingEnv
from gefu_sim.env.scenario import Scenario


def stack_infos(infos: list[dict]) -> dict[str, np.ndarray]:
    """Per-env info dicts → one dict of (m, ...) arrays (object arrays for None/str)."""
    out = {}
    for key in infos[0]:
        values = [info[key] for info in infos]
        try:
            out[key] = np.asarray(values)
        except ValueError:  # ragged (e.g. events): keep a list-like object array
            arr = np.empty(len(values), object)
            arr[:] = values
            out[key] = arr
    return out


def stack_obs(obs: list[dict]) -> dict[str, np.ndarray]:
    return {key: np.stack([o[key] for o in obs]) for key in obs[0]}


def single_threaded() -> None:
    """One env per core: OpenCV's thread pool and OpenBLAS's spinning threads would otherwise
    fight the other envs for the cores (measured here: two env processes ran at 36 steps/s each
    with OpenBLAS's 2 threads, ~75 each with 1: 151 steps/s for a pool of 2)."""
    import cv2
    from threadpoolctl import threadpool_limits

    cv2.setNumThreads(1)
    threadpool_limits(1)


def _serve(conn, env_kwargs: dict) -> None:
    """Worker loop: one env, commands over a pipe; errors travel back as text."""
    single_threaded()
    env = None
    try:
        while True:
            cmd, arg = conn.recv()
            try:
                if cmd == "reset":
                    scenario, seed, seconds, events = arg
                    if env is None:
                        env = GefuDrivingEnv(scenario=scenario, episode_s=seconds, **env_kwargs)
                    reply = env.reset(seed=seed, options={"scenario": scenario, "episode_s": seconds,
                                                          "return_events": events})
                elif cmd == "step":
                    obs, _, _, _, info = env.step(arg)
                    reply = (obs, info)
                elif cmd == "topdown":
                    reply = env.topdown_image()
                elif cmd == "close":
                    break
                else:
                    raise ValueError(f"unknown command {cmd!r}")
                conn.send(("ok", reply))
            except Exception:  # reported to the parent, which re-raises it
                conn.send(("error", traceback.format_exc()))
    except (EOFError, KeyboardInterrupt):
        pass
    finally:
        if env is not None:
            env.close()
        conn.close()


class EnvPool:
    """`n` envs; `reset(scenario, seeds, seconds)` takes the first len(seeds) of them."""

    def __init__(self, n: int, intervention_offset_m: float | None = None) -> None:
        if n < 1:
            raise ValueError(f"an env pool needs at least one env, got {n}")
        self.n = n
        self.active = 0
        self._kwargs = {"intervention_offset_m": intervention_offset_m}
        self._local: GefuDrivingEnv | None = None
        self._conns, self._procs = [], []
        if n > 1:
            ctx = mp.get_context("forkserver")  # no fork of a process holding torch threads
            for _ in range(n):
                parent, child = ctx.Pipe()
                proc = ctx.Process(target=_serve, args=(child, self._kwargs), daemon=True)
                proc.start()
                child.close()
                self._conns.append(parent)
                self._procs.append(proc)

    # The pool talks to its workers in two phases (send all, then receive all), so the envs
    # step in parallel.
    def _call(self, cmd: str, args: list) -> list:
        for conn, arg in zip(self._conns, args):
            conn.send((cmd, arg))
        replies = [conn.recv() for conn in self._conns[: len(args)]]
        for status, reply in replies:
            if status != "ok":
                raise RuntimeError(f"env worker failed:\n{reply}")
        return [reply for _, reply in replies]

    def reset(self, scenario: Scenario, seeds: list[int], seconds: float, events: bool = False) -> tuple[dict, dict]:
        """Start len(seeds) episodes of `scenario`; events: put each step's event list in its info
        (for policies that read a temporal representation; the others need only the counts)."""
        if not 1 <= len(seeds) <= self.n:
            raise ValueError(f"{len(seeds)} episodes do not fit a pool of {self.n} envs")
        self.active = len(seeds)
        if self.n == 1:
            if self._local is None:
                self._local = GefuDrivingEnv(scenario=scenario, episode_s=seconds, **self._kwargs)
            pairs = [self._local.reset(seed=seeds[0], options={"scenario": scenario, "episode_s": seconds,
                                                               "return_events": events})]
        else:
            pairs = self._call("reset", [(scenario, seed, seconds, events) for seed in seeds])
        return stack_obs([p[0] for p in pairs]), stack_infos([p[1] for p in pairs])

    def step(self, actions: np.ndarray) -> tuple[dict, dict]:
        """(m, 1) actions for the active envs → their stacked obs and infos."""
        actions = np.asarray(actions, np.float32).reshape(self.active, -1)
        if self.n == 1:
            obs, _, _, _, info = self._local.step(actions[0])
            pairs = [(obs, info)]
        else:
            pairs = self._call("step", list(actions))
        return stack_obs([p[0] for p in pairs]), stack_infos([p[1] for p in pairs])

    def send_step(self, i: int, action: np.ndarray) -> None:
        """Start env i's step (processes only); `recv_step(i)` collects it. The caller can
        compute the next env's action meanwhile: inference overlaps the other envs' physics."""
        self._conns[i].send(("step", np.asarray(action, np.float32).reshape(-1)))

    def recv_step(self, i: int) -> tuple[dict, dict]:
        """Env i's obs and info after `send_step(i)`, with a batch axis of 1."""
        status, reply = self._conns[i].recv()
        if status != "ok":
            raise RuntimeError(f"env worker failed:\n{reply}")
        return stack_obs([reply[0]]), stack_infos([reply[1]])

    def topdown_image(self) -> np.ndarray:
        """Env 0's top-down view (RGB uint8), rendered only when asked (for videos)."""
        if self.n == 1:
            return self._local.topdown_image()
        return self._call("topdown", [None])[0]

    def close(self) -> None:
        for conn in self._conns:
            try:
                conn.send(("close", None))
            except (BrokenPipeError, OSError):
                pass
        for proc in self._procs:
            proc.join(timeout=10)
            if proc.is_alive():
                proc.kill()
        self._conns, self._procs = [], []
        if self._local is not None:
            self._local.close()
            self._local = None

    def __enter__(self) -> EnvPool:
        return self

    def __exit__(self, *exc) -> None:
        self.close()


def inference_threads(n_envs: int) -> int:
    """Torch threads beside n_envs env processes: the cores this process may use (its CPU
    affinity, not os.cpu_count(), which counts cores a container or taskset withholds) minus
    what the envs take, at least one."""
    cores = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else (os.cpu_count() or 1)
    return max(1, cores - n_envs + 1) if n_envs > 1 else cores
