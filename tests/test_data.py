"""DDD17 format round trip, padding, clocks, rotation, protocol, cache and bad input."""

import json

import h5py
import numpy as np
import pytest
import torch

from cli_inprocess import run_main as _run_cli
from gefu_sim.data.cache import Cache, build_cache, fingerprint
from gefu_sim.data.ddd17_format import BLOCK_ROWS, CHUNK_ROWS, DEVICE_WRAP_US, DVS_SHAPE, EXPORT_SIGNALS, HEADER, SIGNALS
from gefu_sim.data.protocol import (
    DROPPED,
    SLOW,
    TEST,
    TRAIN,
    AugmentConfig,
    LabelScaling,
    ProtocolConfig,
    augment,
    balance,
    split_codes,
)
from gefu_sim.data.reader import DataError, ExportRecording, RawRecording
from gefu_sim.data.torch_dataset import CacheDataset
from gefu_sim.data.writer import RawWriter
from gefu_sim.sensors.events import make_events
from gefu_sim.sensors.inputs import EventStatsAccumulator, InputSpec, crop

H, W = DVS_SHAPE


def synthetic_recording(path, seconds=3.0, device_origin_us=5_000_000, seed=0, condition="test", frame_hz=20,
                        events_per_packet=40, split=None, signal_s=None, signal_from_s=0.0):
    """Events every 10 ms, frames at frame_hz, 128-sample signals; returns what was written.
    split: "train"/"test" marks a recording made for one split (gefu-sim collect --split).
    signal_s: where the signals end (default: the recording's end); signal_from_s: where they start."""
    rng = np.random.default_rng(seed)
    extra = {"condition": condition, **({"split": split} if split else {})}
    w = RawWriter(path, device_origin_us=device_origin_us, extra=extra)
    events, frames = [], []
    n_packets = int(seconds * 100)
    for k in range(n_packets):
        t = np.sort(rng.integers(k * 10_000, (k + 1) * 10_000, events_per_packet))
        ev = make_events(rng.integers(0, W, len(t)), rng.integers(0, H, len(t)), t, rng.random(len(t)) < 0.5)
        w.add_events(ev, device_origin_us)
        events.append(ev)
        if (k + 1) % (100 // frame_hz) == 0:
            img = rng.integers(0, 256, DVS_SHAPE, dtype=np.uint8)
            w.add_frame(img, (k + 1) * 10_000, 3000, device_origin_us)
            frames.append(((k + 1) * 10_000 + device_origin_us, img))
    n_sig = CHUNK_ROWS * max(1, int(seconds * 43) // CHUNK_ROWS)
    t_sig = device_origin_us + np.linspace(signal_from_s * 1e6, (signal_s or seconds) * 1e6, n_sig,
                                           endpoint=False).astype(np.int64)
    steer = 30 * np.sin(np.linspace(0, 6, n_sig))
    for t, s in zip(t_sig, steer):
        for name in SIGNALS:  # all 21, as export.py opens 17 of them
            w.add_signal(name, int(t), 0.0)
        w._signals["steering_wheel_angle"][-1] = (w.host_us(int(t)), float(s))
        w._signals["vehicle_speed"][-1] = (w.host_us(int(t)), 30 + 10 * np.cos(s / 30))
    summary = w.close()
    ev = np.concatenate(events)
    ev["t"] += device_origin_us
    return summary, ev, frames, (w.host_us(int(t_sig[0])), steer)


def read_all(rec):
    evs, frames = [], []
    for kind, item, _ in rec.stream():
        (evs if kind == "events" else frames).append(item)
    return np.concatenate(evs), frames


def test_round_trip_is_bit_exact(tmp_path):
    summary, ev, frames, (_, steer) = synthetic_recording(tmp_path / "r.hdf5")
    rec = RawRecording(tmp_path / "r.hdf5")
    got, got_frames = read_all(rec)
    np.testing.assert_array_equal(got, ev)
    assert len(got_frames) == len(frames)
    for (ta, a), (tb, b) in zip(got_frames, frames):
        assert ta == tb
        np.testing.assert_array_equal(a, b)
    t, v = rec.signals["steering_wheel_angle"]
    np.testing.assert_array_equal(v, steer)
    assert sorted(rec.signals) == sorted(SIGNALS)
    assert rec.condition == "test" and summary["events"] == len(ev)


def test_layout_padding_and_packets_match_the_ddd17_recorder(tmp_path):
    synthetic_recording(tmp_path / "r.hdf5", seconds=1.37)
    with h5py.File(tmp_path / "r.hdf5") as h5:
        data, stamps = h5["dvs/data"], h5["dvs/timestamp"][:]
        assert data.chunks == (CHUNK_ROWS, 3) and data.maxshape == (None, 3)
        assert data.shape[0] % BLOCK_ROWS == 0
        valid = int(np.flatnonzero(stamps)[-1]) + 1
        assert valid % CHUNK_ROWS == 0 and data.shape[0] - valid >= CHUNK_ROWS  # an empty block at the end
        assert all(len(c) == 0 for c in data[valid][:])
        host0 = data[0][0]
        assert int(host0.tobytes()) == stamps[0]  # ASCII decimal host time in column 0
        etype, esource, esize, eoffset, eoverflow, cap, num, val = HEADER.unpack(data[0][1].tobytes())
        assert (etype, esource, esize, eoffset, eoverflow) == (1, 1, 8, 4, 0) and cap == num == val
        kinds = {HEADER.unpack(data[i][1].tobytes())[:3] for i in range(valid)}
        assert (2, 1, 179_956) in kinds and (3, 1, 36) in kinds  # frames, and IMU6 padding packets
        for name in SIGNALS:
            sig = h5[name]["data"]
            n = int(np.flatnonzero(sig[:, 0])[-1]) + 1
            assert n % CHUNK_ROWS == 0 and sig.shape[0] % BLOCK_ROWS == 0 and sig.shape[0] > n


def test_device_clock_wrap_is_unwrapped(tmp_path):
    origin = DEVICE_WRAP_US - 1_000_000  # the 31-bit counter wraps 1 s into the recording
    _, ev, frames, _ = synthetic_recording(tmp_path / "w.hdf5", seconds=2.0, device_origin_us=origin)
    with h5py.File(tmp_path / "w.hdf5") as h5:
        raw_ts = [np.frombuffer(h5["dvs/data"][i][2].tobytes(), "<u4")[1] for i in range(150, 160)]
    assert min(raw_ts) < 1_000_000  # stored wrapped, as the camera does
    got, got_frames = read_all(RawRecording(tmp_path / "w.hdf5"))
    np.testing.assert_array_equal(got["t"], ev["t"])
    assert np.all(np.diff(got["t"]) >= 0) and got["t"][-1] > DEVICE_WRAP_US
    assert [t for t, _ in got_frames] == [t for t, _ in frames]


def test_rotation_180(tmp_path):
    _, ev, frames, _ = synthetic_recording(tmp_path / "r.hdf5", seconds=0.5)
    got, got_frames = read_all(RawRecording(tmp_path / "r.hdf5", rotate180=True))
    np.testing.assert_array_equal(got["x"], W - 1 - ev["x"])
    np.testing.assert_array_equal(got["y"], H - 1 - ev["y"])
    np.testing.assert_array_equal(got_frames[0][1], frames[0][1][::-1, ::-1])


def test_windows_carry_every_event_once(tmp_path):
    _, ev, _, _ = synthetic_recording(tmp_path / "r.hdf5", seconds=1.0)
    wins = list(RawRecording(tmp_path / "r.hdf5").iter_windows(25_000))
    assert sum(len(w.events) for w in wins) == len(ev)
    for w in wins:
        assert np.all((w.events["t"] >= w.t_start_us) & (w.events["t"] < w.t_end_us))


def test_split_and_balancing_proportions():
    cfg = ProtocolConfig()
    t = np.round(np.arange(1, 12001) * 0.05, 3)  # 10 minutes of 50 ms windows, by their ends
    split = split_codes(t, cfg)
    assert np.mean(split == TRAIN) == pytest.approx(40 / 60, abs=1e-3)
    assert np.all(split[(t - 0.05) % 60 >= 40 - 1e-9] == TEST) and not np.any(split == DROPPED)
    rng = np.random.default_rng(0)
    steer = rng.normal(0, 10, t.size)
    speed = np.full(t.size, 50.0)
    balanced = balance(split, steer, speed, cfg, np.random.default_rng(1))
    easy = (split == TRAIN) & (np.abs(steer) < 5)
    assert np.mean(balanced[easy] == DROPPED) == pytest.approx(0.7, abs=0.03)
    assert np.all(balanced[split == TEST] == TEST)  # the test split is untouched
    assert np.all(balanced[(split == TRAIN) & ~easy] == TRAIN)
    np.testing.assert_array_equal(balanced, balance(split, steer, speed, cfg, np.random.default_rng(1)))


def test_a_window_is_split_by_the_time_it_covers_and_a_look_ahead_never_crosses_a_boundary():
    t = np.round(np.arange(1, 2401) * 0.05, 3)  # two minutes, window ends
    at = {round(float(x), 2): int(c) for x, c in zip(t, split_codes(t, ProtocolConfig()))}
    # (39.95, 40.00] is training time, (40.00, 40.05] test time; at 60 s the next training stretch begins
    assert (at[40.0], at[40.05], at[60.0], at[60.05]) == (TRAIN, TEST, TEST, TRAIN)
    ahead = split_codes(t, ProtocolConfig(lookahead_ms=300.0))
    dropped = t[ahead == DROPPED]
    # labels 300 ms past the window's end: 6 windows at each of the 4 boundaries are neither
    assert len(dropped) == 24
    assert np.allclose(dropped[:6], [39.75, 39.8, 39.85, 39.9, 39.95, 40.0])
    label_s = t + 0.3
    start_s = t - 0.05
    train, test = ahead == TRAIN, ahead == TEST
    assert np.all(label_s[train] % 60 <= 40 + 1e-9) and np.all(start_s[test] % 60 >= 40 - 1e-9)


def test_speed_thresholds_follow_maqueda():
    """Training keeps >= 23 km/h, scoring >= 15 km/h; between the two a test sample is scored."""
    cfg = ProtocolConfig(keep_fraction=1.0)
    split = np.array([TRAIN, TRAIN, TRAIN, TEST, TEST, TEST], np.uint8)
    speed = np.array([10.0, 20.0, 30.0, 10.0, 20.0, 30.0])
    out = balance(split, np.full(6, 20.0), speed, cfg, np.random.default_rng(0))
    np.testing.assert_array_equal(out, [DROPPED, DROPPED, TRAIN, SLOW, TEST, TEST])


def test_label_scaling_clips_at_three_sigma():
    y = np.concatenate([np.random.default_rng(0).normal(2.0, 10.0, 10_000), [500.0]])
    s = LabelScaling.fit(y)
    assert s.normalise(500.0) == pytest.approx(1.0)
    assert s.normalise(s.mean_deg) == pytest.approx(0.0)
    assert s.degrees(s.normalise(7.5)) == pytest.approx(7.5)


def test_horizontal_flip_negates_the_label():
    rng = np.random.default_rng(0)
    aps = np.zeros((50, 60), np.uint8)
    aps[:, :10] = 200
    ev = np.zeros((2, 50, 60), np.uint8)
    cfg = AugmentConfig(max_scale=0, max_rotation_deg=0, max_shift_px=0, max_brightness=0, flip_probability=1.0)
    a, e, s = augment(aps, ev, 12.0, rng, cfg)
    assert s == -12.0 and a[:, -10:].mean() > 190 and a[:, :10].mean() < 10


def test_cache_statistics_splits_and_dataset(tmp_path):
    for k in range(2):
        synthetic_recording(tmp_path / f"r{k}.hdf5", seconds=3.0, seed=k, condition=f"c{k}")
    cfg = ProtocolConfig(window_ms=50, sequence_s=1.0, train_s=0.6)
    summary = build_cache([tmp_path], tmp_path / "cache.h5", cfg, progress=False)
    cache = Cache(tmp_path / "cache.h5")
    assert summary["samples"] == len(cache) and cache.conditions == ["c0", "c1"]
    assert summary["train"] + summary["test"] + summary["dropped"] == len(cache)
    # the event scaling equals a direct computation over the kept training samples
    acc = EventStatsAccumulator()
    for i in cache.indices(TRAIN):
        acc.update(cache.sample(i)[1].astype(np.int32))
    assert acc.finish() == cache.event_scaling
    refit = LabelScaling.fit(cache.steering_deg[cache.split == TRAIN].astype(np.float64))  # stored as float32
    assert refit.mean_deg == pytest.approx(cache.label_scaling.mean_deg, abs=1e-5)
    assert refit.std_deg == pytest.approx(cache.label_scaling.std_deg, rel=1e-6)
    # events in the cache are the window's events, cropped
    rec = RawRecording(tmp_path / "r0.hdf5")
    first = next(rec.iter_windows(50_000))
    from gefu_sim.sensors.event_frames import event_histogram
    expected = crop(event_histogram(first.events, W, H), 200, 200)
    np.testing.assert_array_equal(cache.sample(0)[1], expected)
    # training reads samples in random order: one compressed event frame per chunk (a random read
    # of a 32-frame chunk decompressed all 32: 7 ms per sample)
    with h5py.File(tmp_path / "cache.h5") as h5:
        assert h5["events"].chunks == (1, 2, 200, 200) and h5["events"].compression == "lzf"
    ds = CacheDataset(cache, cache.indices(TRAIN), InputSpec("cmb", size=64))
    loader = torch.utils.data.DataLoader(ds, batch_size=8, num_workers=2)
    x, y = next(iter(loader))
    assert x.shape == (8, 3, 64, 64) and y.shape == (8, 1) and float(y.abs().max()) <= 1.0


def test_cache_fingerprint_survives_a_move_but_not_an_edit(tmp_path):
    import os
    import shutil

    synthetic_recording(tmp_path / "a" / "r.hdf5", seconds=1.0)
    cfg = ProtocolConfig()
    before = fingerprint([tmp_path / "a" / "r.hdf5"], cfg, 200)
    shutil.move(tmp_path / "a", tmp_path / "b")  # a renamed checkout keeps its cache
    moved = tmp_path / "b" / "r.hdf5"
    assert fingerprint([moved], cfg, 200) == before
    assert fingerprint([moved], cfg, 100) != before
    st = moved.stat()
    os.utime(moved, ns=(st.st_atime_ns, st.st_mtime_ns + 1_000_000_000))  # rewritten since
    assert fingerprint([moved], cfg, 200) != before


def _write_export(path, n=40, pad=24, bin_s=0.05):
    """A ddd20-utils export.py-style file: per-bin root datasets, zero padded."""
    rng = np.random.default_rng(0)
    with h5py.File(path, "w") as h5:
        t = np.zeros(n + pad)
        t[:n] = 100.0 + bin_s * np.arange(n)
        h5["timestamp"] = t
        h5.create_dataset("aps_frame", data=rng.integers(0, 256, (n + pad, H, W), dtype=np.uint8))
        h5.create_dataset("dvs_frame", data=rng.integers(-3, 4, (n + pad, H, W)).astype(np.int16))
        for name in EXPORT_SIGNALS:  # speeds around 50 km/h, the rest zero-mean
            h5[name] = np.where(np.arange(n + pad) < n, rng.normal(50.0 if name == "vehicle_speed" else 0.0, 10, n + pad), 0.0)


def test_export_files_read_and_build(tmp_path):
    _write_export(tmp_path / "e_export.hdf5")
    rec = ExportRecording(tmp_path / "e_export.hdf5")
    assert rec.n == 40
    counts = rec.events_counts(0)
    d = h5py.File(tmp_path / "e_export.hdf5")["dvs_frame"][0]
    np.testing.assert_array_equal(counts[0] - counts[1], d)
    summary = build_cache([tmp_path / "e_export.hdf5"], tmp_path / "c.h5",
                          ProtocolConfig(sequence_s=1.0, train_s=0.5), progress=False)
    assert summary["samples"] == 40
    # 300 ms ahead is 6 bins: the last 6 have no label of their own (they held the last one)
    summary = build_cache([tmp_path / "e_export.hdf5"], tmp_path / "c6.h5",
                          ProtocolConfig(sequence_s=1.0, train_s=0.5, lookahead_ms=300.0), progress=False)
    with h5py.File(tmp_path / "c6.h5") as h5, h5py.File(tmp_path / "e_export.hdf5") as e:
        np.testing.assert_allclose(h5["steering_deg"][:], e["steering_wheel_angle"][6:40], rtol=1e-6)
    assert summary["samples"] == 34


def test_windows_after_the_signals_end_get_no_frozen_label(tmp_path):
    """DDD17 keeps whole 128-sample chunks of each signal, so events and frames go on after the
    last label; those windows are left out, not labelled with the last sample."""
    synthetic_recording(tmp_path / "short.hdf5", seconds=3.0, signal_s=2.0)
    build_cache([tmp_path / "short.hdf5"], tmp_path / "c.h5", ProtocolConfig(sequence_s=1.0, train_s=0.5),
                progress=False)
    with h5py.File(tmp_path / "c.h5") as h5:
        t_s, steering = h5["t_s"][:], h5["steering_deg"][:]
    period_s = 2.0 / 128
    assert t_s.max() <= 2.0 + 1.5 * period_s + 0.05 and len(t_s) < 45  # of 59 windows in 3 s (40 before the end)
    assert len(np.unique(steering[-5:])) == 5  # no held value at the end


def test_a_rotated_cache_turns_exports_too_and_has_its_own_fingerprint(tmp_path):
    """--rotate180 (DDD20's Ford Focus) turned raw recordings only: an export's frames went in
    upside down under a cache that said rotated, with the same fingerprint as an unrotated one."""
    from gefu_sim.data.cache import Cache, fingerprint
    from gefu_sim.sensors.inputs import crop

    _write_export(tmp_path / "e.hdf5")
    cfg = ProtocolConfig(sequence_s=1.0, train_s=0.5)
    for rot in (False, True):
        build_cache([tmp_path / "e.hdf5"], tmp_path / f"c{rot}.h5", cfg, rotate180=rot, progress=False)
    with h5py.File(tmp_path / "e.hdf5") as h5:
        first = h5["aps_frame"][0]
    with h5py.File(tmp_path / "cFalse.h5") as a, h5py.File(tmp_path / "cTrue.h5") as b:
        np.testing.assert_array_equal(a["aps"][0], crop(first, 200, 200))
        np.testing.assert_array_equal(b["aps"][0], crop(first[::-1, ::-1], 200, 200))
    assert Cache(tmp_path / "cTrue.h5").rotate180 and not Cache(tmp_path / "cFalse.h5").rotate180
    assert Cache(tmp_path / "cTrue.h5").fingerprint != Cache(tmp_path / "cFalse.h5").fingerprint
    assert fingerprint([tmp_path / "e.hdf5"], cfg, 200, True) == Cache(tmp_path / "cTrue.h5").fingerprint


def test_an_export_whose_bins_are_not_the_window_is_refused(tmp_path):
    """The protocol reads one window per row (split, look-ahead, sequences, event scaling): 10 ms
    bins under a 50 ms window gave inputs 5x dimmer and one-row K-frame segments, silently."""
    cfg = ProtocolConfig(sequence_s=1.0, train_s=0.5)
    _write_export(tmp_path / "fine.hdf5", bin_s=0.01)
    with pytest.raises(DataError, match=r"fine.hdf5: its bins are 10 ms wide but the cache's window is 50 ms; build "
                                         r"the cache with --window 10ms or re-export with --binsize 0.05"):
        build_cache([tmp_path / "fine.hdf5"], tmp_path / "c.h5", cfg, progress=False)
    assert not (tmp_path / "c.h5").exists()
    _write_export(tmp_path / "counts.hdf5")  # as an event-count export: bins of varying length
    with h5py.File(tmp_path / "counts.hdf5", "a") as h5:
        t = h5["timestamp"][:]
        t[:40] = 100.0 + np.cumsum(np.random.default_rng(1).uniform(0.02, 0.08, 40))
        h5["timestamp"][:] = t
    with pytest.raises(DataError, match="its bins are irregular .* an event-count export, --binsize < 0"):
        build_cache([tmp_path / "counts.hdf5"], tmp_path / "c.h5", cfg, progress=False)
    _write_export(tmp_path / "e50.hdf5")  # the window's bins build
    assert build_cache([tmp_path / "e50.hdf5"], tmp_path / "c.h5", cfg, progress=False)["samples"] == 40


def test_a_cache_is_never_written_over_its_own_source(tmp_path):
    _write_export(tmp_path / "e.hdf5")
    before = (tmp_path / "e.hdf5").read_bytes()
    with pytest.raises(DataError, match="--out is one of the sources"):
        build_cache([tmp_path], tmp_path / "e.hdf5", ProtocolConfig(sequence_s=1.0, train_s=0.5), progress=False)
    assert (tmp_path / "e.hdf5").read_bytes() == before


def test_an_export_without_frame_columns_is_named(tmp_path):
    """`export.py --export_dvs 0` writes a scalar column: one line, not a ValueError from unpacking."""
    _write_export(tmp_path / "nodvs.hdf5")
    with h5py.File(tmp_path / "nodvs.hdf5", "a") as h5:
        del h5["dvs_frame"]
        h5["dvs_frame"] = np.zeros(64, np.int16)
    with pytest.raises(DataError, match=r"nodvs.hdf5: dvs_frame is of shape \(64,\), not one 260×346 or 260×346×2 "
                                         r"frame per bin \(40 bins\); export with --export_aps 1 --export_dvs 1"):
        ExportRecording(tmp_path / "nodvs.hdf5")


@pytest.fixture()
def good_recording(tmp_path):
    synthetic_recording(tmp_path / "good.hdf5", seconds=1.0)
    return tmp_path / "good.hdf5"


def _damage(kind, src, dst):
    data = src.read_bytes()
    if kind == "truncated":
        dst.write_bytes(data[: len(data) // 3])
        return
    dst.write_bytes(data)
    with h5py.File(dst, "a") as h5:
        if kind == "missing_stream":
            del h5["dvs/timestamp"]
        elif kind == "non_monotonic":
            ts = h5["dvs/timestamp"][:]
            ts[5] = ts[4] - 10_000
            h5["dvs/timestamp"][:] = ts
        elif kind == "nan_signal":
            d = h5["vehicle_speed/data"][:]
            d[3, 1] = np.nan
            h5["vehicle_speed/data"][:] = d


def test_events_off_the_sensor_are_refused_not_wrapped(tmp_path):
    """x = 400 on a 346-wide sensor used to land 54 px into the next row of the frame."""
    w = RawWriter(tmp_path / "wide.hdf5", device_origin_us=5_000_000, extra={"condition": "test"})
    w.add_events(make_events(np.array([10, 400]), np.array([5, 5]), np.array([1000, 2000]), np.array([True, False])),
                 5_000_000)
    for k in range(CHUNK_ROWS):
        for name in SIGNALS:
            w.add_signal(name, 5_000_000 + 10_000 * k, 0.0)
    w.close()
    with pytest.raises(DataError, match=r"wide.hdf5: dvs row \d+ holds events outside the 346×260 sensor \(x up to 400"):
        read_all(RawRecording(tmp_path / "wide.hdf5"))


@pytest.mark.parametrize("kind, message", [
    ("truncated", "not a readable HDF5 file"),
    ("missing_stream", "missing stream"),
    ("non_monotonic", "not monotonic"),
    ("nan_signal", "vehicle_speed contains NaN"),
])
def test_corrupt_inputs_fail_with_one_line(tmp_path, good_recording, kind, message):
    bad = tmp_path / f"{kind}.hdf5"
    _damage(kind, good_recording, bad)
    with pytest.raises(DataError, match=message):
        RawRecording(bad)
    r = _run_cli("dataset", "build", str(bad), "--out", str(tmp_path / "c.h5"))
    assert r.returncode == 2 and message in r.stderr and "Traceback" not in r.stderr
    assert len(r.stderr.strip().splitlines()) == 1
    assert not (tmp_path / "c.h5").exists() and not list(tmp_path.glob(".c.h5*"))  # nothing half-written


def test_wrong_path_and_export_where_raw_is_needed(tmp_path):
    r = _run_cli("dataset", "info", str(tmp_path / "nope.hdf5"))
    assert r.returncode == 2 and "no such file" in r.stderr
    _write_export(tmp_path / "e.hdf5", n=4, pad=4)
    with pytest.raises(DataError, match="ddd20-utils export"):
        RawRecording(tmp_path / "e.hdf5")


def test_collect_build_info_end_to_end(tmp_path):
    r = _run_cli("collect", "--scenario", "stop_and_go", "--minutes", "0.1", "--out", str(tmp_path / "sim"))
    assert r.returncode == 0, r.stderr[-2000:]
    rec_path = tmp_path / "sim" / "stop_and_go_s0.hdf5"
    info = json.loads(_run_cli("dataset", "info", str(rec_path), "--json").stdout)
    for key in ("format", "duration_s", "n_events", "n_aps_frames", "signals", "steering_deg_min", "steering_deg_max"):
        assert key in info
    assert info["format"] == "raw" and info["n_aps_frames"] == 129 and info["duration_s"] == pytest.approx(6.4, abs=0.05)
    r = _run_cli("dataset", "build", str(tmp_path / "sim"), "--window", "50ms", "--out", str(tmp_path / "c.h5"), "--json")
    assert r.returncode == 0, r.stderr[-2000:]
    cinfo = json.loads(_run_cli("dataset", "info", str(tmp_path / "c.h5"), "--json").stdout)
    assert cinfo["format"] == "cache" and set(cinfo["splits"]) == {"train", "test", "dropped", "test_slow"}
    assert cinfo["conditions"] == ["stop_and_go"]
    r = _run_cli("dataset", "show", str(rec_path), "--at", "2.0", "--out", str(tmp_path / "s.png"))
    assert r.returncode == 0 and (tmp_path / "s.png").stat().st_size > 10_000
