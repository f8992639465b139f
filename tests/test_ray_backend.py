"""The Ray backend on a local Ray of 2 CPUs: the same rows as the local runner, and an actor
killed mid-run has its episode retried, so the store holds each episode once."""

import json

import pytest

ray = pytest.importorskip("ray")

from gefu_sim.env.scenario import load_scenario  # noqa: E402
from gefu_sim.evaluation.closed_loop import evaluate_closed_loop, work_list  # noqa: E402
from gefu_sim.evaluation.ray_backend import RayRunner  # noqa: E402
from gefu_sim.policies.base import StraightPolicy  # noqa: E402

SCENARIOS = ["racetrack", "lane_keeping"]
RUN = dict(episodes=3, seed=100, seconds=1.5, videos=False, progress=False)

pytestmark = pytest.mark.slow


@pytest.fixture(scope="module", autouse=True)
def local_ray(tmp_path_factory):
    # Ray's session folder in the test's temp dir, not /tmp/ray, where every run left one
    ray.init(num_cpus=2, include_dashboard=False, log_to_driver=False, _temp_dir=str(tmp_path_factory.mktemp("ray")))
    yield
    ray.shutdown()


def canonical(rows) -> str:
    """Rows in a canonical text (NaN-safe: NaN != NaN in a dict comparison)."""
    return json.dumps(sorted(rows, key=lambda r: (r["scenario"], r["seed"])), sort_keys=True)


def rows_of(result):
    return canonical(result["per_episode"])


def test_ray_gives_the_local_runners_rows(tmp_path):
    local = evaluate_closed_loop(StraightPolicy(), SCENARIOS, n_envs=1, out_dir=tmp_path / "local", **RUN)
    on_ray = evaluate_closed_loop(StraightPolicy(), SCENARIOS, n_envs=2, out_dir=tmp_path / "ray", backend="ray", **RUN)
    assert on_ray["episodes_run"] == 6 and rows_of(on_ray) == rows_of(local)


def test_a_killed_actor_has_its_episode_retried_and_counted_once(tmp_path):
    scs = {name: load_scenario(name) for name in SCENARIOS}
    todo = work_list(SCENARIOS, 3, 100)
    runner = RayRunner(StraightPolicy(), 2)
    rows = []
    try:
        for row in runner.run(scs, todo, 1.5):
            rows.append(row)
            if len(rows) == 1:
                ray.kill(runner.actors[1])  # the other actor dies with its episode in flight
    finally:
        runner.close()
    assert runner.retried >= 1
    assert sorted((r["scenario"], r["seed"]) for r in rows) == sorted(todo)  # each once, none lost
    local = evaluate_closed_loop(StraightPolicy(), SCENARIOS, n_envs=1, out_dir=None, **RUN)
    expected = [{k: v for k, v in r.items() if k != "episode"} for r in local["per_episode"]]
    assert canonical(rows) == canonical(expected)  # the retried episode gave the same row
