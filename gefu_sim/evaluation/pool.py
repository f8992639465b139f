"""An env pool that lives for a whole `evaluate` / `reproduce` run.

N driving envs in one process per usable core (N = 1: in this process), each reset into its own
scenario and seed, stepped as a batch of the first m ≤ N of them, so a round of m episodes needs
no padding envs. One process pool serves every (policy, scenario) pair of a run, instead of a
fresh AsyncVectorEnv each (whose start-up, 1–2 s per process, was paid ~100 times per study).

`topdown_image(i)` renders env i's top-down view, only when a video is being made of it.
"""

from __future__ import annotations

import multiprocessing as mp
import traceback
from collections.abc import Sequence

import numpy as np

from gefu_sim.env.driving import GefuDrivingEnv
from gefu_sim.env.scenario import Scenario
from gefu_sim.machine import usable_cores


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
    """Worker loop: the envs of one process (by slot), commands over a pipe; errors travel back
    as text. reset and step carry a list of (slot, argument) and answer a list of replies: the
    worker steps its envs one after the other, and the pool's workers run side by side."""
    single_threaded()
    envs: dict[int, GefuDrivingEnv] = {}
    try:
        while True:
            cmd, arg = conn.recv()
            try:
                if cmd == "reset":
                    reply = []
                    for slot, (scenario, seed, seconds, events) in arg:
                        if slot not in envs:
                            envs[slot] = GefuDrivingEnv(scenario=scenario, episode_s=seconds, **env_kwargs)
                        reply.append(envs[slot].reset(seed=seed, options={"scenario": scenario, "episode_s": seconds,
                                                                          "return_events": events}))
                elif cmd == "step":
                    reply = []
                    for slot, action in arg:
                        obs, _, _, _, info = envs[slot].step(action)
                        reply.append((obs, info))
                elif cmd == "topdown":
                    reply = envs[arg].topdown_image()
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
        for env in envs.values():
            env.close()
        conn.close()


class EnvPool:
    """`n` envs in `workers` processes (default: one per usable core, at most n); env i lives in
    process i mod workers, so a round of fewer envs still spreads over all of them.
    `reset(scenario, seeds, seconds)` takes the first len(seeds) envs.

    Why several envs per process rather than one each: eight env processes on two cores ran at
    117 policy steps/s against 147 for four (expert, day), the scheduler switching them in the
    middle of their steps; a process that steps its envs in turn keeps its core.
    """

    def __init__(self, n: int, intervention_offset_m: float | None = None, workers: int | None = None) -> None:
        if n < 1:
            raise ValueError(f"an env pool needs at least one env, got {n}")
        self.n = n
        self.workers = 0 if n == 1 else min(n, workers or usable_cores())
        self.active = 0
        self._kwargs = {"intervention_offset_m": intervention_offset_m}
        self._local: GefuDrivingEnv | None = None
        self._conns, self._procs = [], []
        self._in_flight: set[int] = set()  # processes sent a command whose reply is unread
        if n > 1:
            ctx = mp.get_context("forkserver")  # no fork of a process holding torch threads
            for _ in range(max(self.workers, 1)):
                parent, child = ctx.Pipe()
                proc = ctx.Process(target=_serve, args=(child, self._kwargs), daemon=True)
                proc.start()
                child.close()
                self._conns.append(parent)
                self._procs.append(proc)

    def _where(self, i: int) -> tuple[int, int]:
        """Env i's (process, slot)."""
        return i % len(self._conns), i // len(self._conns)

    def _call(self, cmd: str, args: list) -> list:
        """Env i of the round gets args[i]; replies in the same order."""
        envs = list(range(len(args)))
        self._send(cmd, envs, args)
        return self._recv(envs)

    # Two phases (send every process its share, then receive), so the processes work in
    # parallel, and the caller can work meanwhile. A process has at most one share in flight.
    def _send(self, cmd: str, envs: list[int], args: list) -> None:
        shares: dict[int, list] = {}
        for i, arg in zip(envs, args):
            proc, slot = self._where(i)
            shares.setdefault(proc, []).append((slot, arg))
        for proc, share in shares.items():
            self._drop_abandoned(proc)
            self._conns[proc].send((cmd, share))
            self._in_flight.add(proc)

    def _drop_abandoned(self, proc: int) -> None:
        """A reply still unread when the next command goes out was abandoned (an exception, e.g.
        in the policy, left a round between send_step and recv_step): read and drop it, so the
        next command is answered with its own reply, never the stale one."""
        if proc in self._in_flight:
            self._in_flight.discard(proc)
            self._conns[proc].recv()

    def _recv(self, envs: list[int]) -> list:
        # every process's answer is read before any error is raised, so no pipe keeps a stale one
        answers = {}
        for proc in dict.fromkeys(self._where(i)[0] for i in envs):
            answers[proc] = self._conns[proc].recv()
            self._in_flight.discard(proc)
        for status, reply in answers.values():
            if status != "ok":
                raise RuntimeError(f"env worker failed:\n{reply}")
        replies = {proc: iter(reply) for proc, (_, reply) in answers.items()}
        return [next(replies[self._where(i)[0]]) for i in envs]

    def reset(self, scenario: Scenario | Sequence[Scenario], seeds: list[int], seconds: float,
              events: bool = False) -> tuple[dict, dict]:
        """Start len(seeds) episodes: env i drives seeds[i] in `scenario` (one for all, or one per
        env); events: put each step's event list in its info (for policies that read a temporal
        representation; the others need only the counts)."""
        if not 1 <= len(seeds) <= self.n:
            raise ValueError(f"{len(seeds)} episodes do not fit a pool of {self.n} envs")
        scenarios = [scenario] * len(seeds) if isinstance(scenario, Scenario) else list(scenario)
        if len(scenarios) != len(seeds):
            raise ValueError(f"{len(scenarios)} scenarios for {len(seeds)} episodes")
        self.active = len(seeds)
        if self.n == 1:
            if self._local is None:
                self._local = GefuDrivingEnv(scenario=scenarios[0], episode_s=seconds, **self._kwargs)
            pairs = [self._local.reset(seed=seeds[0], options={"scenario": scenarios[0], "episode_s": seconds,
                                                               "return_events": events})]
        else:
            pairs = self._call("reset", [(sc, seed, seconds, events) for sc, seed in zip(scenarios, seeds)])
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

    def send_step(self, envs: list[int], actions: np.ndarray) -> None:
        """Start the step of the active envs `envs` (processes only; a process's envs of one call
        step one after the other); `recv_step(envs)` collects it. The caller can compute other
        envs' actions meanwhile."""
        actions = np.asarray(actions, np.float32).reshape(len(envs), -1)
        self._send("step", envs, list(actions))

    def recv_step(self, envs: list[int]) -> tuple[dict, dict]:
        """The stacked obs and infos of `envs` after `send_step(envs)`."""
        pairs = self._recv(envs)
        return stack_obs([p[0] for p in pairs]), stack_infos([p[1] for p in pairs])

    def topdown_image(self, i: int = 0) -> np.ndarray:
        """Env i's top-down view (RGB uint8), rendered only when asked (for videos)."""
        if self.n == 1:
            return self._local.topdown_image()
        proc, slot = self._where(i)
        self._drop_abandoned(proc)
        self._conns[proc].send(("topdown", slot))
        status, reply = self._conns[proc].recv()
        if status != "ok":
            raise RuntimeError(f"env worker failed:\n{reply}")
        return reply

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


def halves_take_turns(n_envs: int, workers: int) -> bool:
    """Whether a round of n_envs envs runs as two halves that take turns (see rollout._round):
    when each half keeps every env process busy. A smaller round steps in lockstep: halves of
    one env each would leave a process idle while the other half simulates (the expert on 2
    envs: 74 against 122 steps/s)."""
    return workers > 0 and n_envs >= 2 * workers


def inference_threads(n_envs: int, workers: int) -> int:
    """Torch threads for the policy beside a pool of n_envs envs in `workers` processes: the
    usable cores the busy env processes leave, at least one, while one half simulates during
    inference; all of them when the envs wait in lockstep. (Two threads beside two busy env
    processes on two cores: cmb 75 against 101 steps/s.)"""
    cores = usable_cores()
    return max(1, cores - workers) if halves_take_turns(n_envs, workers) else cores
