"""Labels a driver would give (study v2, item 1): calibrated DART noise for the training drives,
noise-free test drives on unseen seeds, and the labels' road part measured."""

from __future__ import annotations

import numpy as np
import pytest

import gefu_sim  # noqa: F401  (registers the ids, selects the offscreen SDL driver)
from gefu_sim.config import ConfigError
from gefu_sim.conventions import DART_NOISE_STD, EVALUATION_SEED, RECORDING_SEED
from gefu_sim.data import collect
from gefu_sim.data.cache import Cache, build_cache
from gefu_sim.data.protocol import DROPPED, SLOW, TEST, TRAIN, ProtocolConfig
from gefu_sim.evaluation.labels import label_table, road_part


def test_road_part_splits_the_label_variance():
    rng = np.random.default_rng(0)
    road = 10 * np.sin(np.linspace(0, 20, 4000))
    label = road + rng.normal(0, 5, road.size)
    r = road_part(label, road)
    assert r["road_std_deg"] == pytest.approx(road.std())
    assert r["remainder_std_deg"] == pytest.approx(5, rel=0.05)
    assert r["road_share"] == pytest.approx(1 - 25 / (50 + 25), abs=0.03)  # var(10 sin) = 50
    assert road_part(road, road)["road_share"] == 1.0
    with pytest.raises(ValueError):
        road_part(label, road[:-1])


def test_the_test_split_is_noise_free_drives_on_seeds_no_training_drive_uses():
    from gefu_sim.pipeline import recording_plan

    plan = recording_plan("quick")
    train = [r for r in plan if r.split == "train"]
    test = [r for r in plan if r.split == "test"]
    assert {r.scenario for r in train} == {r.scenario for r in test} and len(plan) == 2 * len(train)
    assert all(r.noise_std == 0.0 for r in test) and all(r.noise_std == DART_NOISE_STD for r in train)
    train_seeds, test_seeds = {r.seed for r in train}, {r.seed for r in test}
    assert not train_seeds & test_seeds and RECORDING_SEED in train_seeds
    assert all(s < EVALUATION_SEED for s in test_seeds)  # and none of the closed loop's episodes
    assert len({r.path for r in plan}) == len(plan)


def test_a_test_recording_refuses_injected_noise(tmp_path):
    with pytest.raises(ConfigError, match="noise-free"):
        collect.record_scenario("lane_keeping", 1.0, tmp_path / "x.hdf5", noise_std=0.05, split="test", progress=False)
    with pytest.raises(ConfigError, match="split"):
        collect.record_scenario("lane_keeping", 1.0, tmp_path / "x.hdf5", split="validation", progress=False)
    assert not list(tmp_path.iterdir())


def test_split_recordings_fill_their_split_and_carry_the_road_part(tmp_path):
    import h5py

    train = tmp_path / collect.recording_name("lane_keeping", 0, "train")
    test = tmp_path / collect.recording_name("lane_keeping", 7, "test")
    collect.record_scenario("lane_keeping", 1.0, train, seed=0, noise_std=0.1, split="train", progress=False)
    collect.record_scenario("lane_keeping", 1.0, test, seed=7, noise_std=0.0, split="test", progress=False)
    with h5py.File(test) as h5:
        executed = h5["gefu/executed_steering_wheel_angle"][:, 1]
        assert h5["gefu"].attrs["split"] == "test" and h5["gefu"].attrs["noise_std"] == 0.0
    rows = label_table([train, test])
    assert [r["condition"] for r in rows] == ["lane_keeping"] and rows[0]["n"] + rows[0]["n_slow"] == 128
    from gefu_sim.evaluation.labels import recording_labels

    _, _, label, road, speed = recording_labels(test)
    # the table covers the samples the open loop scores: at or above the protocol's test speed
    assert rows[0]["n"] == int(np.sum(speed >= ProtocolConfig().test_min_speed_kmh))
    slow = label_table([test], min_speed_kmh=float(np.median(speed)))[0]
    assert slow["n"] < rows[0]["n"] and slow["n"] + slow["n_slow"] == 128
    # no injected noise: each step executes the label recorded at the state before it
    np.testing.assert_allclose(executed[1:], label[:-1], atol=1e-3)
    assert np.ptp(road) > 0  # the sine road asks for steering
    build_cache([train, test], tmp_path / "cache.h5", progress=False)
    cache = Cache(tmp_path / "cache.h5")
    by_rec = {name: set(np.unique(cache.split[cache.recording == i]).tolist()) for i, name in enumerate(cache.sources)}
    assert by_rec[str(train)] <= {TRAIN, DROPPED} and by_rec[str(test)] <= {TEST, SLOW}


def test_the_default_dart_noise_gives_a_human_sdlp_on_day():
    """SDLP 0.2-0.3 m (a sober driver on a rural road) with the default noise; 0.15 gave ~0.45-0.5 m."""
    from gefu_sim.realism.driving import expert_sdlp_m

    m = expert_sdlp_m("day", DART_NOISE_STD, seconds=30.0)
    assert 0.18 <= m["sdlp_m"] <= 0.32, m
    assert m["interventions"] == 0
