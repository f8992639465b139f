"""Closed loop: metrics on hand-made trajectories, expert and straight policies, the
evaluate command end to end on a tiny checkpoint, SB3 baseline, bad input."""

import csv
import json
import math
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from gefu_sim.evaluation.closed_loop import evaluate_closed_loop
from gefu_sim.evaluation.closed_loop_metrics import aggregate, episode_metrics
from gefu_sim.evaluation.verdicts import pair_rows, paired_differences
from gefu_sim.models.profiles import get_profile
from gefu_sim.models.train import train_policy
from gefu_sim.policies.base import EnvControl, ExpertPolicy, GefuPolicy, Policy, StraightPolicy
from gefu_sim.policies.specs import PolicySpec

sys.path.insert(0, str(Path(__file__).parent))
from cli_inprocess import run_main as run_cli  # noqa: E402
from test_models import TINY  # noqa: E402


def test_metrics_on_a_hand_made_trajectory():
    dt = 0.5
    traj = {
        "offset_m": np.array([0.0, 0.5, 1.0, -0.5]),
        "lane_width_m": np.full(4, 3.5),  # the car (2 m wide) has 0.75 m each side
        "distance_m": np.array([10.0, 20.0, 30.0, 40.0]),
        "start_distance_m": 0.0,  # the first step's 10 m count
        "intervention": np.array([False, False, True, False]),
        "departure": np.array(["", "", "offset", ""]),
        "wheel_deg": np.array([0.0, 10.0, -10.0, 0.0]),
        "expert_wheel_deg": np.array([0.0, 5.0, 10.0, 0.5]),
    }
    m = episode_metrics(traj, dt)
    assert m["mean_abs_offset_m"] == pytest.approx(0.5)
    assert m["rms_offset_m"] == pytest.approx(np.sqrt((0 + 0.25 + 1 + 0.25) / 4))
    assert m["sdlp_m"] == pytest.approx(np.std([0, 0.5, 1.0, -0.5]))
    assert m["in_lane_pct"] == pytest.approx(75.0)
    assert m["lane_departures_per_km"] == pytest.approx(1 / 0.04) and m["distance_m"] == 40.0
    assert m["autonomy_pct"] == pytest.approx(100 * (1 - 6 * 1 / 2.0))
    assert m["steering_smoothness_deg_per_s"] == pytest.approx((10 + 20 + 10) / 3 / dt)
    assert m["expert_rmse_deg"] == pytest.approx(np.sqrt((0 + 25 + 400 + 0.25) / 4))
    assert m["expert_direction_acc"] == pytest.approx(0.5)  # |expert| > 1°: steps 1 (agree) and 2 (disagree)
    assert m["survival_s"] == 2.0 and m["completion_pct"] == 100.0 and m["offroad"] == 0.0
    traj["departure"] = np.array(["", "offroad", "", ""])
    m = episode_metrics(traj, dt)
    # detected at the end of step 1: survived to 1.0 s, 20 of the 40 m
    assert m["offroad"] == 1.0 and m["survival_s"] == 1.0 and m["completion_pct"] == pytest.approx(50.0)
    agg = aggregate([{"x": 1.0}, {"x": 3.0}])
    assert agg["x"]["mean"] == 2.0 and agg["x"]["lo"] == pytest.approx(2 - 12.7062047 * np.sqrt(2) / np.sqrt(2))
    # A car that never moved (held at a standstill): per-distance scores are undefined, not 0 or 10⁹ per km
    traj["distance_m"], traj["start_distance_m"], traj["departure"] = np.zeros(4), 0.0, np.array(["", "", "offset", ""])
    m = episode_metrics(traj, dt)
    assert math.isnan(m["lane_departures_per_km"]) and math.isnan(m["completion_pct"]) and m["distance_m"] == 0.0
    assert aggregate([m, {**m, "completion_pct": 100.0}])["completion_pct"]["mean"] == 100.0  # NaN left out
    with pytest.raises(ValueError, match="no steps"):
        episode_metrics({k: v if k == "start_distance_m" else v[:0] for k, v in traj.items()}, dt)


def test_env_control_converts_wheel_angles_with_the_sign_convention():
    c = EnvControl(steering_ratio=16.0, max_steer_rad=0.2)
    left = c.action_from_wheel_deg(np.array([45.0]))
    assert left[0, 0] < 0  # left (ISO +) is highway-env's negative steering
    assert c.wheel_deg_from_action(left)[0] == pytest.approx(45.0)


def test_expert_drives_near_perfectly_on_day():
    r = evaluate_closed_loop(ExpertPolicy(), ["day"], episodes=2, seconds=15, n_envs=1, out_dir=None, progress=False)
    day = r["scenarios"]["day"]
    assert day["autonomy_pct"] >= 99 and day["mean_abs_offset_m"] < 0.3 and day["offroad_rate"] == 0


def test_straight_policy_leaves_the_lane_on_curved_roads():
    r = evaluate_closed_loop(StraightPolicy(), ["racetrack"], episodes=1, seconds=15, n_envs=1, out_dir=None,
                             progress=False)
    m = r["scenarios"]["racetrack"]
    # re-centred at 1 m (inside its 5 m lane), so the departures show as interventions
    assert m["interventions"] >= 3 and m["autonomy_pct"] < 50 and m["expert_rmse_deg"] > 20


def test_metrics_rank_the_expert_above_zero_steering_on_every_paired_episode():
    # seeds 101, 102 start the racetrack on its b→c curve: zero steering fails within 3 s
    runs = {p.name: evaluate_closed_loop(p, ["racetrack"], episodes=2, seed=101, seconds=3, n_envs=1, out_dir=None,
                                         progress=False)["per_episode"] for p in (ExpertPolicy(), StraightPolicy())}
    expert, straight = runs["expert"], runs["straight"]
    assert [r["seed"] for r in expert] == [r["seed"] for r in straight] == [101, 102]
    for e, s in zip(expert, straight):
        assert e["interventions"] == 0 and s["interventions"] >= 2, (e["seed"], s["interventions"])
        assert e["autonomy_pct"] == 100 and s["autonomy_pct"] < 0
        assert e["mean_abs_offset_m"] < 0.9 * s["mean_abs_offset_m"], (e["seed"], e["mean_abs_offset_m"],
                                                                        s["mean_abs_offset_m"])
        assert e["expert_rmse_deg"] < 1e-3 and s["expert_rmse_deg"] > 20  # the expert's own, through float32 actions
    pairs = pair_rows(expert, straight, ("scenario", "seed"))
    d = paired_differences(*pairs.values("autonomy_pct"))
    # zero steering needs the same interventions on both roads: a gap that large is still no interval from 2 pairs
    assert d.n == 2 and d.mean > 100 and d.sd == 0 and math.isnan(d.ci_low)


class _SensorAndStatePolicy(Policy):
    """Steers from each env's infos and sensors (half the expert's correction plus a pull to
    the right in proportion to the APS brightness, enough to leave the lane now and then), so
    obs or infos routed to the wrong env, or state left over from an env's previous episode,
    would change the episodes."""

    name = "sensor_and_state"

    def act(self, obs, infos):
        brightness = np.asarray(obs["aps"], np.float64).mean(axis=(1, 2)) / 255
        action = 0.5 * np.asarray(infos["expert_action"], np.float64).reshape(-1) + 0.6 * brightness
        return self._commit(np.clip(action, -1, 1).astype(np.float32).reshape(-1, 1))


def test_parallel_env_processes_give_the_same_episodes_as_one_env_in_process():
    import torch

    from gefu_sim.evaluation import pool as pool_mod

    policy, made = _SensorAndStatePolicy(), []

    class CountingPool(pool_mod.EnvPool):
        def __init__(self, n, **kwargs):
            made.append(n)
            super().__init__(n, **kwargs)

    threads = torch.get_num_threads()  # the runner sets torch's process-wide thread count beside env processes
    try:
        with pytest.MonkeyPatch.context() as mp:
            mp.setattr("gefu_sim.evaluation.closed_loop.EnvPool", CountingPool)
            # one env in this process, reused for every episode and first driving another scenario
            one = evaluate_closed_loop(policy, ["lane_keeping", "racetrack"], episodes=3, seed=101, seconds=1.5,
                                       n_envs=1, out_dir=None, progress=False)["per_episode"]
            # two env processes: rounds of seeds (101, 102) then (103,) alone
            two = evaluate_closed_loop(policy, ["racetrack"], episodes=3, seed=101, seconds=1.5, n_envs=2,
                                       out_dir=None, progress=False)["per_episode"]
    finally:
        torch.set_num_threads(threads)
    assert made == [1, 2]
    one = [r for r in one if r["scenario"] == "racetrack"]
    assert [r["seed"] for r in one] == [r["seed"] for r in two] == [101, 102, 103]
    assert sum(r["interventions"] for r in one) > 0  # the policy leaves the lane: the re-centring runs too
    for a, b in zip(one, two):
        assert a.keys() == b.keys() and all(same_value(a[k], b[k]) for k in a), (a, b)


class _ExpertDrivenModelInputs(GefuPolicy):
    """GefuPolicy's own input path (window_counts → GefuModel.inputs, with the cache's event
    scaling) recorded at every step, while the expert steers: it then drives the recording's
    trajectory and sees the same frames."""

    def __init__(self, spec, event_scaling, window_ms: float) -> None:
        from gefu_sim.policies.gefu_model import GefuModel

        self.name, self.checkpoint, self.seen = "expert_driven_inputs", Path("none"), []
        model = GefuModel.__new__(GefuModel)  # no network: only the preprocessing is under test
        model.spec, model.event_scaling, model.window_ms, model.meta = spec, event_scaling, window_ms, {}
        model.frames, model.last_gate = 1, None
        model.predict_deg = lambda x: self.seen.append(x.copy()) or np.zeros(len(x))
        self.model = model
        self.needs_events = spec.event_source != "counts"

    def act(self, obs, infos):
        self._expert = np.asarray(infos["expert_action"], np.float32).reshape(-1, 1)
        return super().act(obs, infos)

    def _commit(self, actions):
        return super()._commit(self._expert)


@pytest.fixture(scope="module")
def racetrack_cache(tmp_path_factory):
    """A cache of one noise-free expert drive of the racetrack (seed 3, 6.4 s: one signal chunk),
    in the closed loop's window, with both temporal representations. racetrack: a fixed track (the
    country road's length follows the episode length, which the recorder and the closed loop set
    differently). No DART noise: the expert drives both."""
    from gefu_sim.data.cache import build_cache, open_with
    from gefu_sim.data.collect import record_scenario
    from gefu_sim.data.protocol import ProtocolConfig
    from gefu_sim.env.scenario import load_scenario

    d = tmp_path_factory.mktemp("racetrack")
    step_ms = 1000.0 / load_scenario("racetrack").policy_hz
    record_scenario("racetrack", 1.0, d / "rec.hdf5", seed=3, noise_std=0.0, progress=False)
    build_cache([d / "rec.hdf5"], d / "cache.h5", ProtocolConfig(window_ms=step_ms, keep_fraction=1.0), progress=False)
    return open_with(d / "cache.h5", ["voxel", "time_surface"], progress=False), step_ms


@pytest.mark.parametrize("strategy", ["cmb", "cmb_voxel", "dvs_timesurface"])
def test_closed_loop_feeds_a_model_the_inputs_the_cache_holds_for_the_same_frame(racetrack_cache, strategy):
    """Counts (cmb), and the temporal representations, which the policy computes from the step's
    event list and the cache from the recording's event stream (the time surface carrying its
    state from the start of each)."""
    from gefu_sim.data.torch_dataset import CacheDataset
    from gefu_sim.sensors.inputs import InputSpec

    cache, step_ms = racetrack_cache
    spec = InputSpec(strategy)  # both sensors
    dataset = CacheDataset(cache, np.arange(len(cache)), spec)
    policy = _ExpertDrivenModelInputs(spec, cache.event_scaling, step_ms)
    rows = evaluate_closed_loop(policy, ["racetrack"], episodes=1, seed=3, seconds=2.0, n_envs=1, out_dir=None,
                                progress=False)["per_episode"]
    assert rows[0]["interventions"] == 0 and len(policy.seen) == 40
    problems = {f"channel {c}": [] for c in range(spec.channels)}
    for step in range(1, 40):  # step k acts on the obs at k·50 ms: events of the window ending then, APS at then
        t_s = step * step_ms / 1000
        (i,) = np.flatnonzero(np.isclose(cache.t_s, t_s))  # the cache sample whose window ends at t_s
        closed, cached = policy.seen[step][0], dataset[int(i)][0].numpy()
        following = dataset[int(i) + 1][0].numpy()
        for c, channel in enumerate(problems):
            if not np.array_equal(closed[c], cached[c]):
                n_px = int(np.sum(closed[c] != cached[c]))
                problems[channel].append(f"{t_s:.2f} s ({n_px} px" + (", = next sample)" if np.array_equal(
                    closed[c], following[c]) else ")"))
    assert not any(problems.values()), "; ".join(f"{ch} differs at {len(p)} of 39 steps: {', '.join(p[:4])}"
                                                 for ch, p in problems.items() if p)


def same_value(a, b) -> bool:
    return a == b or (isinstance(a, float) and isinstance(b, float) and math.isnan(a) and math.isnan(b))


def check_reports(printed: dict, out_dir: Path, name: str, scenarios, episodes: int, seconds: float, seed: int) -> None:
    """The values `gefu-sim evaluate` wrote: one CSV row per (scenario, seed) in order, each
    episode as long as asked, scores in range, the JSON's and the printed means equal to the
    means of the CSV's rows (which keep 6 significant digits), an H.264 video per scenario."""
    import av

    from gefu_sim.evaluation.closed_loop_metrics import INTERVENTION_PENALTY_S
    from gefu_sim.evaluation.rollout import VIDEO_SECONDS
    from gefu_sim.media import video_codec

    with (out_dir / f"{name}.csv").open() as f:
        rows = list(csv.DictReader(f))
    report = json.loads((out_dir / f"{name}.json").read_text())
    assert [(r["scenario"], int(r["seed"])) for r in rows] == [(s, seed + i) for s in scenarios for i in range(episodes)]
    assert len(report["per_episode"]) == len(rows) == len(scenarios) * episodes
    for r in rows:
        v = {k: float(x) for k, x in r.items() if k != "scenario"}
        assert v["elapsed_s"] == seconds
        assert v["autonomy_pct"] <= 100 and v["interventions"] >= 0
        assert v["autonomy_pct"] == pytest.approx(100 * (1 - INTERVENTION_PENALTY_S * v["interventions"] / seconds), abs=1e-3)
        assert 0 <= v["in_lane_pct"] <= 100 and 0 <= v["completion_pct"] <= 100 and v["offroad"] in (0.0, 1.0)
        assert 0 <= v["survival_s"] <= seconds and v["mean_abs_offset_m"] <= v["rms_offset_m"] + 1e-6
    for s in scenarios:
        mine = [r for r in rows if r["scenario"] == s]
        means = report["scenarios"][s]
        assert set(means) == set(printed["scenarios"][s])
        for key, mean in means.items():
            assert same_value(mean, printed["scenarios"][s][key]), (s, key)
            column = np.array([float(r[key if key in r else key.replace("_rate", "")]) for r in mine])
            expected = float(np.mean(column[np.isfinite(column)])) if np.isfinite(column).any() else math.nan
            assert mean == pytest.approx(expected, rel=1e-5, abs=1e-9, nan_ok=True), (s, key)
        video = out_dir / "videos" / f"{name}_{s}.mp4"
        assert video_codec(video) == "h264"
        with av.open(str(video)) as container:  # the first episode, one frame per 50 ms policy step
            assert sum(1 for _ in container.decode(video=0)) == round(min(seconds, VIDEO_SECONDS) * 20)


@pytest.mark.slow
def test_evaluate_end_to_end_on_a_tiny_checkpoint(tiny_cache, tmp_path):
    ckpt = tmp_path / "tiny.safetensors"
    train_policy(PolicySpec(name="tiny", type="gefu", description="t", strategy="cmb"), tiny_cache,
                 get_profile("quick", **TINY), ckpt, progress=False)
    spec = tmp_path / "tiny.toml"
    spec.write_text(f'type = "gefu"\ndescription = "tiny"\nstrategy = "cmb"\ncheckpoint = "{ckpt}"\n'
                    f'data = "{tiny_cache}"\n')  # its own data: the freshness check compares fingerprints
    r = run_cli("evaluate", "--policy", str(spec), "--scenarios", "day,night", "--episodes", "2", "--seconds", "1.5",
                "--envs", "2", "--out-dir", str(tmp_path / "cl"), "--json")
    assert r.returncode == 0, r.stderr[-3000:]
    out = json.loads(r.stdout.strip().splitlines()[-1])
    for name in ("day", "night"):
        for key in ("autonomy_pct", "mean_abs_offset_m", "in_lane_pct", "offroad_rate", "completion_pct"):
            assert key in out["scenarios"][name]
    for suffix in ("csv", "json", "md"):
        assert (tmp_path / "cl" / f"tiny.{suffix}").exists()
    assert (tmp_path / "cl" / "videos" / "tiny_day.mp4").stat().st_size > 1000
    check_reports(out, tmp_path / "cl", "tiny", ("day", "night"), episodes=2, seconds=1.5, seed=100)
    r = run_cli("compare", "--policies", str(spec), "--out-dir", str(tmp_path / "cl"))
    assert r.returncode == 0 and (tmp_path / "cl" / "compare.png").exists()
    # a spec whose strategy does not match its checkpoint
    wrong = tmp_path / "wrong.toml"
    wrong.write_text(f'type = "gefu"\ndescription = "x"\nstrategy = "dvs"\ncheckpoint = "{ckpt}"\n'
                     f'data = "{tiny_cache}"\n')
    r = run_cli("evaluate", "--policy", str(wrong), "--scenarios", "day", "--episodes", "1", "--seconds", "1")
    assert r.returncode == 2 and "strategy is 'cmb' but 'dvs'" in r.stderr and "Traceback" not in r.stderr


@pytest.mark.parametrize("args, message", [
    (["evaluate", "--policy", "nosuch"], "unknown policy 'nosuch'"),
    (["evaluate", "--policy", "expert", "--scenarios", "day,moon"], "unknown scenario 'moon'"),
    (["compare", "--policies", "nosuch"], "unknown policy"),
])
def test_bad_policy_input_exits_2(args, message):
    r = run_cli(*args)
    assert r.returncode == 2 and message in r.stderr and len(r.stderr.strip().splitlines()) == 1


def test_missing_checkpoint_with_no_build_prints_the_build_command(tmp_path):
    spec = tmp_path / "m.toml"
    spec.write_text(f'type = "gefu"\ndescription = "m"\nstrategy = "dbl"\ncheckpoint = "{tmp_path}/none.safetensors"\n')
    r = run_cli("evaluate", "--policy", str(spec), "--no-build")
    assert r.returncode == 2 and "is missing; build it with: gefu-sim collect" in r.stderr and "gefu-sim train" in r.stderr


@pytest.mark.slow
def test_sb3_baseline_trains_saves_and_drives(tmp_path):
    script = tmp_path / "sb3.py"
    script.write_text(f"""
from pathlib import Path
from gefu_sim.policies.sb3_train import train_baseline
from gefu_sim.policies.base import SB3Policy
from gefu_sim.evaluation.closed_loop import evaluate_closed_loop
if __name__ == "__main__":
    s = train_baseline("state", Path({str(tmp_path / 'ppo.safetensors')!r}), max_timesteps=512, chunk=512, n_envs=2,
                       curve_dir=Path({str(tmp_path)!r}), progress=False, check_s=2.0)
    r = evaluate_closed_loop(SB3Policy("ppo", Path(s["out"]), "state"), ["day"], episodes=1, seconds=2, n_envs=1,
                             out_dir=None, progress=False)
    print(s["timesteps"], r["scenarios"]["day"]["elapsed_s"])
""")
    r = subprocess.run([sys.executable, str(script)], capture_output=True, text=True, timeout=600)
    assert r.returncode == 0, r.stderr[-3000:]
    steps, elapsed = r.stdout.split()[-2:]
    assert int(steps) >= 512 and float(elapsed) == pytest.approx(2.0)
    assert (tmp_path / "ppo.safetensors").exists() and (tmp_path / "ppo_curve.png").exists()


def test_rank_correlation_matches_scipy():
    from scipy.stats import spearmanr

    from gefu_sim.report import spearman

    rng = np.random.default_rng(0)
    a = rng.integers(0, 5, 40).astype(float)  # with ties
    b = a + rng.normal(0, 2, 40)
    assert spearman(a, b) == pytest.approx(spearmanr(a, b).statistic)


def test_compare_refuses_policies_that_drove_different_episodes(tmp_path):
    """Side by side only what was driven alike: the same seeds, seconds and settings per scenario."""
    from gefu_sim.errors import UserError
    from gefu_sim.evaluation.closed_loop_metrics import HEADLINE
    from gefu_sim.evaluation.compare import METRICS, compare

    assert [key for key, _ in METRICS] == list(HEADLINE)
    cell = {"mean": 1.0, "lo": 0.5, "hi": 1.5, "n": 2}

    def result(seeds, seconds=15.0, settings="s1"):
        metrics = [key for key, _ in METRICS]
        return {"intervals": {"day": dict.fromkeys(metrics, cell)},
                "per_episode": [{"scenario": "day", "seed": k} for k in seeds], "seconds": seconds,
                "settings_fp": {"day": settings}}

    for name, r in {"a": result([100, 101]), "b": result([100, 101]), "c": result([200, 201, 202]),
                    "d": result([100, 101], settings="s2")}.items():
        (tmp_path / f"{name}.json").write_text(json.dumps(r))
    compare(["a", "b"], tmp_path)
    assert (tmp_path / "compare.md").exists()
    with pytest.raises(UserError, match=r"a and c drove different day episodes \(seeds \[100, 101\] against \[200, 201, 202\]\)"):
        compare(["a", "c"], tmp_path)
    with pytest.raises(UserError, match=r"a and d drove different day episodes \(settings s1 against s2\)"):
        compare(["a", "d"], tmp_path)
