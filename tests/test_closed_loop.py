"""Closed loop: metrics on hand-made trajectories, expert and straight policies, the
evaluate command end to end on a tiny checkpoint, SB3 baseline, bad input."""

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from gefu_sim.evaluation.closed_loop import evaluate_closed_loop
from gefu_sim.evaluation.closed_loop_metrics import aggregate, episode_metrics, paired_difference
from gefu_sim.models.profiles import get_profile
from gefu_sim.models.train import train_policy
from gefu_sim.policies.base import EnvControl, ExpertPolicy, StraightPolicy
from gefu_sim.policies.specs import PolicySpec

sys.path.insert(0, str(Path(__file__).parent))
from test_models import TINY, tiny_cache  # noqa: E402,F401  (fixture)


def run_cli(*args, timeout=600):
    return subprocess.run([sys.executable, "-m", "gefu_sim.cli", *args], capture_output=True, text=True, timeout=timeout)


def test_metrics_on_a_hand_made_trajectory():
    dt = 0.5
    traj = {
        "offset_m": np.array([0.0, 0.5, 1.0, -0.5]),
        "lane_width_m": np.full(4, 3.5),  # the car (2 m wide) has 0.75 m each side
        "distance_m": np.array([0.0, 10.0, 20.0, 30.0]),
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
    assert m["lane_departures_per_km"] == pytest.approx(1 / 0.03)
    assert m["autonomy_pct"] == pytest.approx(100 * (1 - 6 * 1 / 2.0))
    assert m["steering_smoothness_deg_per_s"] == pytest.approx((10 + 20 + 10) / 3 / dt)
    assert m["expert_rmse_deg"] == pytest.approx(np.sqrt((0 + 25 + 400 + 0.25) / 4))
    assert m["expert_direction_acc"] == pytest.approx(0.5)  # |expert| > 1°: steps 1 (agree) and 2 (disagree)
    assert m["survival_s"] == 2.0 and m["completion_pct"] == 100.0 and m["offroad"] == 0.0
    traj["departure"] = np.array(["", "offroad", "", ""])
    m = episode_metrics(traj, dt)
    assert m["offroad"] == 1.0 and m["survival_s"] == 0.5 and m["completion_pct"] == pytest.approx(100 * 10 / 30)
    agg = aggregate([{"x": 1.0}, {"x": 3.0}])
    assert agg["x"]["mean"] == 2.0 and agg["x"]["lo"] == pytest.approx(2 - 12.706 * np.sqrt(2) / np.sqrt(2))


def test_paired_difference_matches_episodes_by_road():
    road = {("day", 100): 0.0, ("day", 101): 5.0, ("night", 100): 10.0}  # shared difficulty
    a = [{"scenario": sc, "seed": sd, "x": v + 1.0} for (sc, sd), v in road.items()]
    b = [{"scenario": sc, "seed": sd, "x": v} for (sc, sd), v in reversed(road.items())]
    b.append({"scenario": "fog", "seed": 100, "x": 99.0})  # no partner in a: left out
    d = paired_difference(a, b, "x")
    assert d["n"] == 3 and d["mean"] == pytest.approx(1.0) and d["hi"] - d["lo"] == pytest.approx(0.0)
    unpaired = aggregate([{"x": r["x"]} for r in a])["x"]  # the roads' spread swamps the same 1.0 shift
    assert unpaired["hi"] - unpaired["lo"] > 10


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


def test_evaluate_end_to_end_on_a_tiny_checkpoint(tiny_cache, tmp_path):  # noqa: F811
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


def test_sb3_baseline_trains_saves_and_drives(tmp_path):
    script = tmp_path / "sb3.py"
    script.write_text(f"""
from pathlib import Path
from gefu_sim.policies.sb3_train import train_baseline
from gefu_sim.policies.base import SB3Policy
from gefu_sim.evaluation.closed_loop import evaluate_closed_loop
if __name__ == "__main__":
    s = train_baseline("state", Path({str(tmp_path / 'ppo.safetensors')!r}), max_timesteps=512, chunk=512, n_envs=2,
                       curve_dir=Path({str(tmp_path)!r}), progress=False)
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
