"""`gefu-sim sweep`: scenarios derived along one key, driven end to end, and the physics the
named sweeps rely on."""

from __future__ import annotations

import dataclasses
import json
import sys
from pathlib import Path

import numpy as np
import pytest

from gefu_sim.cli import main
from gefu_sim.data.cache import Cache, build_cache
from gefu_sim.data.protocol import TEST, LabelScaling, ProtocolConfig
from gefu_sim.data.reader import DataError
from gefu_sim.env.derive import derive_scenario
from gefu_sim.sensors.inputs import EventScaling
from gefu_sim.sweep.config import adhoc_sweep, load_sweep, standstill_share_pct, sweep_names

sys.path.insert(0, str(Path(__file__).parent))
from test_data import synthetic_recording  # noqa: E402


def _differences(a, b, prefix: str = "") -> set[str]:
    """Dotted keys where two (nested) dataclass values differ, name and source left out."""
    out = set()
    for f in dataclasses.fields(a):
        if f.name in ("name", "source"):
            continue
        va, vb = getattr(a, f.name), getattr(b, f.name)
        if dataclasses.is_dataclass(va):
            out |= _differences(va, vb, f"{prefix}{f.name}.")
        elif va != vb:
            out.add(prefix + f.name)
    return out


def test_a_sweep_derives_scenarios_that_differ_only_in_its_key():
    cfg = adhoc_sweep("day", "speed.speed_kmh", (50.0, 90.0), ("straight",))
    a, b = cfg.scenarios()
    assert _differences(a, b) == {"speed.speed_kmh"} and (a.speed.speed_kmh, b.speed.speed_kmh) == (50.0, 90.0)
    assert a.name != b.name  # the store and the tables tell them apart by name
    base = derive_scenario("day", {})
    assert _differences(base, a) == {"speed.speed_kmh"}


def test_named_sweeps_load_and_couple_or_fix_only_what_they_say():
    assert {"illuminance", "sun_elevation", "speed", "standstill", "dvs_noise"} <= set(sweep_names())
    ill = load_sweep("illuminance")
    assert len(ill.values) >= 8 and ill.log_x and ill.values[0] == 1.0 and ill.values[-1] == 2e-5
    bright, dark = ill.scenario(ill.values[0]), ill.scenario(ill.values[-1])
    assert _differences(bright, dark) == {"lighting.ambient", "lighting.sky"}
    assert dark.lighting.sky / dark.lighting.ambient == pytest.approx(bright.lighting.sky / bright.lighting.ambient)
    assert dark.lighting.headlights and dark.lighting.street_light_spacing_m == 0.0
    stand = load_sweep("standstill")
    shares = [standstill_share_pct(sc, stand.closed_loop.seconds) for sc in stand.scenarios()]
    assert shares[0] == 0.0 and shares[-1] == pytest.approx(60.0, abs=0.5) and shares == sorted(shares)
    sun = load_sweep("sun_elevation")
    assert sun.values[0] == 20.0 and sun.values[-1] == 0.0
    speed = load_sweep("speed")
    assert speed.values[0] == 30.0 and speed.values[-1] == 150.0
    assert all(sc.aps.exposure_mode == "fixed" for sc in speed.scenarios())
    noise = load_sweep("dvs_noise")
    assert noise.values[0] == pytest.approx(0.1) and noise.values[-1] == pytest.approx(10.0)


def test_the_speed_sweep_drives_one_road_at_every_speed():
    """Only the speed changes: the curves, straights and transitions are laid out for one design
    speed (a road following the speed had 14× tighter curves at 30 km/h than at 150)."""
    from gefu_sim.env.country_road import road_elements
    from gefu_sim.env.driving import country_road_config

    def road(sc):
        c = country_road_config(sc)
        return road_elements(sc.road.seed, 2000.0, c["design_speed_mps"], c["min_radius_m"])

    speed = load_sweep("speed")
    roads = [road(sc) for sc in speed.scenarios()]
    assert all(r == roads[0] for r in roads[1:])
    assert {country_road_config(sc)["ego_speed"] for sc in speed.scenarios()} == {v / 3.6 for v in speed.values}
    free = adhoc_sweep("fast", "speed.speed_kmh", (30.0, 150.0), ("aps",))  # without the fixed design speed
    slow, fast = (road(sc) for sc in free.scenarios())
    assert max(abs(e.curvature_per_m) for e in slow) > 10 * max(abs(e.curvature_per_m) for e in fast)


@pytest.mark.parametrize("args, message", [
    (["--base", "day", "--param", "lighting.ambient", "--values=-1,1"], "ambient = -1.0 is invalid"),
    (["--base", "day", "--param", "lighting.moon", "--values", "1"], "unknown scenario key 'lighting.moon'"),
    (["--base", "day", "--param", "lighting.ambient", "--values", "bright,dark"], "not a comma-separated list"),
    (["--base", "day", "--param", "lighting.headlights", "--values", "1"], "not numeric"),
    (["--base", "day", "--param", "lighting.ambient", "--log-range", "1:0:4"], "log range"),
    (["--base", "moon", "--param", "speed.speed_kmh", "--values", "50"], "unknown scenario 'moon'"),
    (["nosuch"], "unknown sweep 'nosuch'"),
    (["--base", "day", "--param", "speed.speed_kmh", "--values", "50", "--policies", "nope"], "nope"),
    (["--base", "day", "--param", "lighting.ambient", "--values", "0.1234561,0.1234562"], "within 6 significant"),
    (["--base", "day", "--param", "episode_s", "--values", "5,10"], "keys other than episode_s"),
    (["speed", "--out-name", "fast2"], "a named sweep brings its own --base/--param/values and folder name"),
    # sweep files: a log range of the wrong types, an open loop shorter than the measured episode
    (["bad_range.toml"], "log_range must be [from, to, n] with two numbers and an integer n, got ['a', 0.001, 4]"),
    (["short_open.toml"], "open_loop.seconds = 5.0 is invalid: must be 0 or at least the closed loop's 20 s"),
])
def test_bad_sweep_arguments_are_one_line_and_exit_2(tmp_path, monkeypatch, capsys, args, message):
    monkeypatch.chdir(tmp_path)
    head = 'description = "t"\nbase = "stop_and_go"\n'
    (tmp_path / "bad_range.toml").write_text(head + 'param = "lighting.ambient"\nlog_range = ["a", 1e-3, 4]\n')
    (tmp_path / "short_open.toml").write_text(head + 'param = "speed.stop_s"\nvalues = [0.0, 6.0]\n'
                                              'x = "standstill_share_pct"\n[closed_loop]\nseconds = 20.0\n'
                                              '[open_loop]\nseconds = 5.0\n')
    assert main(["sweep", *args]) == 2
    err = capsys.readouterr().err
    assert message in err and err.count("\n") == 1 and "Traceback" not in err
    assert not (tmp_path / "results").exists()  # nothing half-written


def test_a_sweep_runs_end_to_end_and_its_table_holds_the_stores_numbers(tmp_path, monkeypatch):
    from gefu_sim.sweep.run import run_sweep

    monkeypatch.chdir(tmp_path)
    cfg = adhoc_sweep("day", "speed.speed_kmh", (50.0, 110.0), ("straight",), name="speed2")
    cfg = dataclasses.replace(cfg, closed_loop=dataclasses.replace(cfg.closed_loop, episodes=2, seconds=3.0))
    summary = run_sweep(cfg, n_envs=1, progress=False)
    out = tmp_path / "results" / "sweeps" / "speed2"
    for name in ("table.md", "table.csv", "summary.json", "mean_abs_offset_m.png", "autonomy_pct.png"):
        assert (out / name).stat().st_size > 0, name
    assert json.loads((out / "summary.json").read_text())["policies"] == ["expert", "straight"]
    for policy in ("expert", "straight"):
        store = [json.loads(line) for line in (out / "closed_loop" / "store" / f"{policy}.jsonl").read_text().splitlines()]
        for value, sc in zip(cfg.values, cfg.scenarios()):
            mine = [r["mean_abs_offset_m"] for r in store if r["scenario"] == sc.name]
            row = next(r for r in summary["rows"] if r["policy"] == policy and r["value"] == value)
            assert len(mine) == 2 == row["episodes"] and row["mean_abs_offset_m"]["mean"] == pytest.approx(np.mean(mine))
            assert f"| {value:g} | {policy} | 2 | {row['mean_abs_offset_m']['mean']:.3f}" in (out / "table.md").read_text()
    # zero steering is not the expert: it falls below it by more than the margin, or never breaks
    assert set(summary["breaking"]["points"]) == {"straight"}
    from gefu_sim.sweep.results import definition

    assert {k: summary[k] for k in definition(cfg)} == definition(cfg)  # what the report compares a sweep file with
    again = run_sweep(cfg, n_envs=1, progress=False)  # resumes from the store: nothing to drive
    assert again["rows"] == summary["rows"]


def _episodes(cfg, autonomy_by_value: dict[float, list[float]]) -> dict:
    """A closed-loop result whose episode k at each value scores autonomy_by_value[value][k]."""
    return {"per_episode": [{"scenario": sc.name, "seed": 100 + k, "autonomy_pct": a, "mean_abs_offset_m": 0.1}
                            for value, sc in zip(cfg.values, cfg.scenarios())
                            for k, a in enumerate(autonomy_by_value[value])]}


def test_breaking_points_and_fusion_wins_come_from_paired_episodes_and_say_when_undecided():
    from gefu_sim.sweep.results import sweep_verdicts

    cfg = adhoc_sweep("day", "lighting.ambient", (1.0, 0.1, 0.01), ("aps", "dvs", "cmb", "dbl"), name="t")
    six = [100.0] * 6
    closed = {
        "expert": _episodes(cfg, dict.fromkeys(cfg.values, six)),
        # APS: alike over 2 episodes at 0.1 (no interval: undecided, however far below), then 6 alike at 0.01
        "aps": _episodes(cfg, {1.0: six, 0.1: [40.0, 40.0], 0.01: [40.0] * 6}),
        # DVS: ~21 points below the expert with a spread whose interval reaches past −10: not shown to
        # break, at every value with an interval
        "dvs": _episodes(cfg, dict.fromkeys(cfg.values, [90.0, 60, 90, 85, 60, 88])),
        "cmb": _episodes(cfg, {1.0: six, 0.1: [100.0, 100.0], 0.01: [100.0, 95, 100, 98, 100, 97]}),
        "straight": _episodes(cfg, dict.fromkeys(cfg.values, [-20.0, -20.0])),
    }
    out = sweep_verdicts(cfg, closed)
    brk = out["breaking"]
    assert brk["points"]["aps"] == {"value": 0.01, "x": cfg.x_of(cfg.scenarios()[2], 0.01)}
    assert brk["undecided"]["aps"] == [0.1]  # a zero-width interval from 2 episodes no longer breaks it
    assert brk["points"]["dvs"] is None and brk["undecided"]["dvs"] == []
    assert brk["points"]["straight"] is None and brk["undecided"]["straight"] == list(cfg.values)
    assert brk["points"]["dbl"] is None  # not driven: nothing decided
    # CMB against APS and DVS: at 0.01 better than both (six pairs with spread), at 0.1 no interval vs APS
    assert out["fusion_better_than_both"]["cmb"]["autonomy_pct"] == [0.01]
    assert out["fusion_undecided"]["cmb"]["autonomy_pct"] == [0.1]  # at 1.0 six alike pairs: an interval, [0, 0]


def test_a_test_only_cache_takes_the_models_scaling(tmp_path):
    synthetic_recording(tmp_path / "r.hdf5", seconds=3.0, condition="v0", split="test")
    with pytest.raises(DataError, match="no training samples"):
        build_cache([tmp_path / "r.hdf5"], tmp_path / "c.h5", ProtocolConfig(), progress=False)
    scaling = (EventScaling(2.0, 3.0), LabelScaling(1.0, 20.0))
    build_cache([tmp_path / "r.hdf5"], tmp_path / "c.h5", ProtocolConfig(), progress=False, scaling=scaling)
    cache = Cache(tmp_path / "c.h5")
    assert (cache.event_scaling, cache.label_scaling) == scaling and np.all(cache.split[cache.split != 3] == TEST)


def test_aps_brightness_follows_the_illuminance_sweep_down_to_the_exposure_ceiling():
    from gefu_sim.realism.sensor_table import measure_condition

    cfg = load_sweep("illuminance")
    rows = [measure_condition(cfg.scenario(v), seconds=0.5, warmup_s=1.5, standstill_s=0) for v in cfg.values]
    dn = np.array([r["aps_mean_dn"] for r in rows])
    exposure = np.array([r["exposure_ms"] for r in rows])
    ceiling = cfg.scenario(cfg.values[0]).aps.max_exposure_us / 1000
    assert np.all(np.diff(exposure) >= -0.05 * exposure[:-1])  # auto-exposure opens up as the light falls
    capped = exposure >= 0.95 * ceiling
    assert capped[-1] and not capped[0]
    first = int(np.argmax(capped))
    assert np.all(np.diff(dn) <= 3.0)  # no brighter image for less light (AE holds DN, noise ±3)
    assert np.all(np.diff(dn[first:]) < 0) and dn[-1] < 0.5 * dn[0]  # at the ceiling, DN falls with the light


def test_the_dvs_falls_to_its_noise_floor_at_a_standstill():
    from gefu_sim.env.registration import make_env

    cfg = load_sweep("standstill")
    sc = cfg.scenario(cfg.values[-1])
    env = make_env(dataclasses.replace(sc, episode_s=11.0))
    try:
        env.reset(seed=cfg.closed_loop.seed)
        u = env.unwrapped
        still, moving = [], []
        for _ in range(int(10.0 * sc.policy_hz)):
            obs, _, _, _, info = env.step(u.expert_action())
            counts = float(obs["dvs"].sum()) / obs["dvs"][0].size * sc.policy_hz  # events per pixel per s
            if info["speed_kmh"] == 0.0 and info["t_s"] > 8.5:  # stopped for ≥ 1 s (the stop begins at 7.6 s)
                still.append(counts)
            elif info["speed_kmh"] > 30:
                moving.append(counts)
    finally:
        env.close()
    floor = sc.dvs.shot_noise_rate_hz + sc.dvs.leak_rate_hz  # the sensor's own noise, ev/px/s in the dark
    assert len(still) >= 20 and np.mean(still) <= floor
    assert np.mean(moving) > 10 * np.mean(still)
