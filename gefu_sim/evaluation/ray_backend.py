"""Ray as the closed loop's distributed engine (`gefu-sim evaluate --backend ray`).

Each Ray actor holds one policy (shipped once through the object store: `ray.put`, then every
actor's constructor takes the reference) and one env, and drives one episode per task with the
same `rollout` as the local runner. The driver keeps one task in flight per actor and streams
each finished episode back to the caller, which appends it to the store at once. An actor that
dies (node lost, OOM, `ray.kill`) is replaced and its unfinished episode is submitted again;
only finished tasks yield rows, so nothing is lost or counted twice.

Without an address, `ray.init()` joins the cluster named by RAY_ADDRESS if set (Ray's own
rule), else starts a local Ray with this machine's cores. Ray is an optional extra:
`pip install gefu-sim[ray]`.
"""

from __future__ import annotations

from collections.abc import Iterator

from gefu_sim.errors import UserError
from gefu_sim.evaluation.rollout import INTERVENTION_OFFSET_M, episode_steps, rollout


def _ray():
    try:
        import ray
    except ImportError:
        raise UserError("--backend ray needs Ray: pip install 'gefu-sim[ray]' (or pip install ray)") from None
    return ray


class _Worker:
    """One policy and one env in a Ray actor process."""

    def __init__(self, policy) -> None:
        import sys

        from gefu_sim.evaluation.pool import EnvPool

        if "torch" in sys.modules:  # one core per actor: Ray schedules actors by num_cpus=1
            import torch

            torch.set_num_threads(1)
        self.policy = policy
        self.pool = EnvPool(1, intervention_offset_m=INTERVENTION_OFFSET_M)

    def run(self, scenario, seed: int, seconds) -> dict:
        (row,) = rollout(self.policy, scenario, [seed], seconds, self.pool)
        return row


class RayRunner:
    """`n_workers` actors sharing one policy; `run()` streams rows as episodes finish."""

    def __init__(self, policy, n_workers: int, address: str | None = None) -> None:
        ray = self.ray = _ray()
        if not ray.is_initialized():
            ray.init(address=address, include_dashboard=False, log_to_driver=False)
        self._actor_class = ray.remote(num_cpus=1, max_restarts=0)(_Worker)
        self._policy_ref = ray.put(policy)
        # an actor holds one CPU for its life: more actors than the cluster's CPUs would never be
        # scheduled, and the episodes sent to them would wait forever
        cpus = int(ray.cluster_resources().get("CPU", 1))
        self.actors = [self._new_actor() for _ in range(max(1, min(n_workers, cpus)))]
        self.retried = 0

    def _new_actor(self):
        return self._actor_class.remote(self._policy_ref)

    def run(self, scenarios: dict, todo: list[tuple[str, int]], seconds, on_step=None) -> Iterator[dict]:
        """Rows of the (scenario name, seed) episodes in `todo`, in the order they finish."""
        ray = self.ray
        queue = list(reversed(todo))
        in_flight: dict = {}  # task ref -> (actor index, item)

        def submit(k: int) -> None:
            item = queue.pop()
            name, seed = item
            ref = self.actors[k].run.remote(scenarios[name], seed, seconds)
            in_flight[ref] = (k, item)

        for k in range(len(self.actors)):
            if queue:
                submit(k)
        while in_flight:
            done, _ = ray.wait(list(in_flight), num_returns=1)
            k, item = in_flight.pop(done[0])
            try:
                row = ray.get(done[0])
            except (ray.exceptions.RayActorError, ray.exceptions.WorkerCrashedError):
                self.actors[k] = self._new_actor()  # the actor died: replace it, retry its episode
                self.retried += 1
                queue.append(item)
                submit(k)
                continue
            if on_step is not None:
                on_step(episode_steps(scenarios[item[0]], seconds))
            yield row
            if queue:
                submit(k)

    def close(self) -> None:
        for actor in self.actors:
            self.ray.kill(actor)
        self.actors = []


def run_on_ray(policy, scenarios: dict, todo: list[tuple[str, int]], seconds, n_workers: int,
               address: str | None = None, on_step=None) -> Iterator[dict]:
    runner = RayRunner(policy, min(n_workers, len(todo)), address)
    try:
        yield from runner.run(scenarios, todo, seconds, on_step)
    finally:
        runner.close()
