"""Temporal event inputs (issue 17): the voxel grid and time surface as stored codes, added to a
cache from its recordings, decoded into model inputs; the closed-loop side is checked against
the cache in test_closed_loop.py (the same codes for the same frames)."""

from __future__ import annotations

import h5py
import numpy as np
import pytest

from gefu_sim.data.cache import Cache, add_representation, open_with
from gefu_sim.data.reader import DataError
from gefu_sim.sensors.event_representations import (
    DEFAULT_TAU_US,
    RepresentationStream,
    decode_time_surface,
    decode_voxel,
    encode_time_surface,
    encode_voxel,
)
from gefu_sim.sensors.events import make_events
from gefu_sim.sensors.inputs import EventScaling, InputSpec, build_input


def test_codes_round_trip_within_their_step():
    grid = np.linspace(-7.5, 7.5, 241, dtype=np.float32).reshape(1, 1, -1)
    np.testing.assert_allclose(decode_voxel(encode_voxel(grid)), grid, atol=1 / 32 + 1e-6)
    assert decode_voxel(encode_voxel(np.array([-100.0, 100.0]))).tolist() == [-8.0, 127 / 16]  # clipped
    surface = np.linspace(0, 1, 101, dtype=np.float32)
    np.testing.assert_allclose(decode_time_surface(encode_time_surface(surface)), surface, atol=1 / 510 + 1e-6)


def test_stream_windows_are_closed_at_their_end():
    """An event stamped at the window's end belongs to it (the emulator stamps (t_prev, t])."""
    ev = make_events(np.array([1, 2]), np.array([0, 0]), np.array([50_000, 50_001]), np.array([True, False]))
    vox = RepresentationStream("voxel", 4, 1, 50_000)
    first = decode_voxel(vox.window(ev, 50_000))
    assert first[:, 0, 1].sum() == pytest.approx(1.0, abs=1 / 32) and first[:, 0, 2].sum() == 0  # 50 001 is later
    assert first[-1, 0, 1] == pytest.approx(1.0, abs=1 / 32)  # at the end: the last bin
    ts = RepresentationStream("time_surface", 4, 1, 50_000)
    s1 = decode_time_surface(ts.window(ev[:1], 50_000))
    assert s1[0, 0, 1] == pytest.approx(1.0, abs=1 / 255)  # fired at the window end: age 1 µs
    s2 = decode_time_surface(ts.window(ev[1:], 100_000))  # the state carries: ON aged one window
    assert s2[0, 0, 1] == pytest.approx(np.exp(-50_000 / DEFAULT_TAU_US), abs=1 / 255)
    ts.reset()
    assert ts.window(ev[:0], 150_000).max() == 0


def test_temporal_strategies_decode_to_unit_range_inputs():
    rng = np.random.default_rng(0)
    aps = rng.integers(0, 256, (200, 200), dtype=np.uint8)
    voxel = rng.integers(0, 256, (5, 200, 200), dtype=np.uint8)
    ts = rng.integers(0, 256, (2, 200, 200), dtype=np.uint8)
    scaling = EventScaling(on_sup=4.0, off_sup=2.0)
    x = build_input(aps, voxel, scaling, InputSpec("dvs_voxel"))
    assert x.shape == (5, 200, 200) and x.min() >= 0 and x.max() <= 1
    # 0.5 + 0.5 · clip(V / 3, −1, 1), with s = (4 + 2) / 2
    np.testing.assert_allclose(x, 0.5 + 0.5 * np.clip(decode_voxel(voxel) / 3, -1, 1), atol=1e-6)
    x = build_input(aps, voxel, scaling, InputSpec("cmb_voxel", size=64))
    assert x.shape == (6, 64, 64)
    np.testing.assert_allclose(build_input(aps, voxel, scaling, InputSpec("cmb_voxel"))[5], aps / 255, atol=1e-6)
    x = build_input(aps, ts, scaling, InputSpec("dvs_timesurface"))
    np.testing.assert_allclose(x[:2], ts / 255, atol=1e-6)
    assert not x[2].any()
    with pytest.raises(ValueError, match="5 voxel planes"):
        build_input(aps, ts, scaling, InputSpec("dvs_voxel"))


def test_a_cache_gains_representations_that_agree_with_its_counts(tiny_cache):
    cache = open_with(tiny_cache, ["voxel", "time_surface"], progress=False)
    assert cache.representations == ("voxel", "time_surface")
    for i in range(0, len(cache), 7):
        _, counts = cache.sample(i)
        _, voxel = cache.sample(i, "voxel")
        _, ts = cache.sample(i, "time_surface")
        # a voxel grid's mass per pixel is ON − OFF (each bin rounded to 1/16 of an event)
        mass = decode_voxel(voxel).sum(axis=0)
        np.testing.assert_allclose(mass, counts[0].astype(np.float32) - counts[1], atol=5 / 32 + 1e-5)
        # a pixel that fired in this window reads at least e^(−window/τ) on its polarity's surface
        fired = counts > 0
        assert np.all(decode_time_surface(ts)[fired] >= np.exp(-50_000 / DEFAULT_TAU_US) - 1 / 255)
    with h5py.File(tiny_cache, "r") as h5:
        assert "voxel.partial" not in h5 and h5["voxel"].dtype == np.uint8


def test_an_interrupted_representation_is_redone_and_a_missing_one_is_named(tiny_cache, tmp_path):
    import shutil

    path = tmp_path / "copy.h5"
    shutil.copy(tiny_cache, path)
    with h5py.File(path, "a") as h5:
        for name in ("voxel", "time_surface"):
            if name in h5:
                del h5[name]
        h5.create_dataset("voxel.partial", data=np.zeros(3, np.uint8))  # what a killed run leaves
    with pytest.raises(DataError, match="no voxel representation.*--representations voxel"):
        Cache(path).sample(0, "voxel")
    add_representation(path, "voxel", progress=False)
    with h5py.File(path, "r") as h5:
        assert "voxel.partial" not in h5 and h5["voxel"].shape[:2] == (len(Cache(path)), 5)
    with pytest.raises(DataError, match="unknown event representation"):
        add_representation(path, "histogram", progress=False)


def test_a_representation_lines_up_with_a_cache_that_left_windows_out(tmp_path):
    """Windows before the signals start have no label and are not in the cache: the
    representation of each row is still its own window's, not the one k windows earlier."""
    from gefu_sim.data.cache import build_cache
    from gefu_sim.data.protocol import ProtocolConfig
    from test_data import synthetic_recording

    synthetic_recording(tmp_path / "late.hdf5", seconds=3.0, signal_from_s=1.0)
    build_cache([tmp_path / "late.hdf5"], tmp_path / "c.h5", ProtocolConfig(sequence_s=1.0, train_s=0.7, keep_fraction=1.0),
                progress=False)
    cache = Cache(tmp_path / "c.h5")
    assert cache.t_s.min() > 0.9  # the first second is left out
    add_representation(tmp_path / "c.h5", "voxel", progress=False)
    cache = Cache(tmp_path / "c.h5")
    for i in (0, len(cache) // 2, len(cache) - 1):  # each row's voxel grid carries its own window's events
        _, counts = cache.sample(i)
        _, voxel = cache.sample(i, "voxel")
        np.testing.assert_allclose(decode_voxel(voxel).sum(axis=0), counts[0].astype(np.float32) - counts[1],
                                   atol=5 / 32 + 1e-5)

