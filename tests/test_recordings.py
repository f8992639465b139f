"""Sim recordings (`gefu-sim collect`): per-recording seeding, and none of the artefacts of
perfect simulated timing that break ddd20-utils' tools; the documented imports; `dataset info`
on exports."""

import json
import subprocess
import sys

import h5py
import numpy as np
import pytest

from gefu_sim.data import collect
from gefu_sim.data.ddd17_format import FRAME, FRAME_HEAD_WORDS, HEADER, HEADER_SIZE, POLARITY, SIGNALS

STEP_US = 50_000  # one policy step at 20 Hz: the bin export.py uses for these recordings


def _injected(scenario: str, seed: int, n: int = 72_000) -> np.ndarray:
    """(n,) the DART offsets (normalised action) a recording of `scenario` adds to a zero
    label, one per 50 ms step (72 000 steps = 1 h of driving)."""
    noise = collect.steering_noise(0.15, collect.recording_seeds(seed, scenario))
    zero = np.zeros(1, np.float32)
    return np.array([noise(zero, 0.05)[0] for _ in range(n)])


def test_each_scenario_gets_its_own_noise_and_a_seed_repeats_it():
    day, night = _injected("day", 0), _injected("night", 0)
    # an OU process with a 1 s time constant sampled at 20 Hz: ~1,800 independent values
    # per hour, so two independent hours correlate within ±0.07 (3σ)
    assert abs(np.corrcoef(day, night)[0, 1]) < 0.1
    np.testing.assert_array_equal(day, _injected("day", 0))
    assert not np.array_equal(_injected("day", 1, 100), day[:100])
    # the streams of one recording are independent of each other, too
    seeds = collect.recording_seeds(0, "day")
    firsts = {name: tuple(np.random.default_rng(s).integers(0, 2**32, 4)) for name, s in seeds.items()}
    assert set(firsts) == set(collect.STREAMS) and len(set(firsts.values())) == len(firsts)


def test_recorded_speed_is_quantised_varies_and_reads_zero_at_a_standstill():
    dev = collect.speed_deviation_kmh(20 * 600, 0.05, np.random.default_rng(0))  # 10 min
    assert 0.1 < dev.std() < 0.4  # a few 0.1 km/h
    recorded = np.array([collect.recorded_speed_kmh(70.0, d) for d in dev])
    np.testing.assert_array_equal(recorded, np.round(recorded * 100) / 100)  # 0.01 km/h steps
    assert np.ptp(recorded) > 0 and abs(recorded.mean() - 70.0) < 0.2
    assert collect.recorded_speed_kmh(0.0, 0.3) == 0.0 and collect.recorded_speed_kmh(0.0, -0.3) == 0.0
    assert collect.recorded_speed_kmh(5.0, -20.0) == 0.0  # never negative


@pytest.fixture(scope="module")
def recording(tmp_path_factory):
    """The shortest recording the collector makes (one 128-sample chunk, 6.4 s at 20 Hz) of
    lane_keeping, the cheapest scenario, which drives at a constant 30 km/h."""
    path = tmp_path_factory.mktemp("rec") / "lane_keeping_s0.hdf5"
    summary = collect.record_scenario("lane_keeping", 1.0, path, seed=0, progress=False)
    assert summary["seconds"] == pytest.approx(6.4) and summary["interventions"] == 0
    return path


def _dvs_rows(path):
    """(host µs, etype, payload) of every valid dvs row, and {signal: host µs (M,)}."""
    with h5py.File(path) as h5:
        stamps = h5["dvs/timestamp"][:]
        n = int(np.flatnonzero(stamps)[-1]) + 1
        rows = [(int(stamps[i]), HEADER.unpack(head.tobytes())[0], payload)
                for i, (_, head, payload) in enumerate(h5["dvs/data"][:n]) if len(head) == HEADER_SIZE]
        signals = {}
        for name in SIGNALS:
            d = h5[name]["data"][:]
            signals[name] = d[d[:, 0] != 0]
    return rows, signals


def test_a_recording_has_none_of_the_artefacts_of_perfect_timing(recording):
    from gefu_sim.data.reader import RawRecording

    rows, signals = _dvs_rows(recording)
    # 1. vehicle_speed is never constant (view.py divides by its range), yet stays near the
    # simulated 30 km/h, in the CAN bus's 0.01 km/h steps
    speed = signals["vehicle_speed"][:, 1]
    assert np.ptp(speed) > 0 and np.all(np.abs(speed - 30.0) < 2.0)
    np.testing.assert_array_equal(speed, np.round(speed * 100) / 100)
    # 2. frame times off the 50 ms grid: every frame after the first (which anchors the grid
    # at the device origin) ends 20-400 µs before its step's end, never on a bin boundary
    heads = np.array([np.frombuffer(p.tobytes(), "<u4", count=FRAME_HEAD_WORDS) for _, e, p in rows if e == FRAME],
                     np.int64)
    t_end = heads[:, 2]
    assert len(t_end) == 129 and np.all(np.diff(t_end) > 0)
    lead_us = (np.arange(1, len(t_end)) * STEP_US) - (t_end[1:] - t_end[0])
    assert lead_us.min() >= collect.FRAME_LEAD_US[0] and lead_us.max() <= collect.FRAME_LEAD_US[1]
    assert np.all((t_end[1:] - t_end[0]) % STEP_US != 0)
    assert len(np.unique(lead_us)) > 50  # jittered, not one constant shift
    # the packet's four stamps agree: start of frame = start of exposure, end = end
    np.testing.assert_array_equal(heads[:, 1], heads[:, 3])
    np.testing.assert_array_equal(heads[:, 2], heads[:, 4])
    assert np.all(heads[:, 2] > heads[:, 1])
    # 3. no dvs row (polarity, frame or padding) shares a host stamp with any signal sample
    dvs_host = {h for h, _, _ in rows}
    signal_host = set(np.concatenate([s[:, 0] for s in signals.values()]).astype(np.int64).tolist())
    assert not dvs_host & signal_host
    assert any(e == POLARITY for _, e, _ in rows)
    # the reader accepts it (per-table monotonic host stamps), and its clock-offset estimate
    # still pairs each 50 ms window with the label of its own step
    rec = RawRecording(recording)
    t, labels = rec.signals["steering_wheel_angle"]
    windows = list(rec.iter_windows(STEP_US))
    ends = np.array([w.t_end_us for w in windows])
    looked_up = rec.signal_at("steering_wheel_angle", ends + np.array([w.host_offset_us for w in windows]))
    assert len(windows) == len(labels) == 128
    np.testing.assert_array_equal(looked_up, labels)
    np.testing.assert_array_equal([w.frames[-1][0] for w in windows], t_end[1:])  # each window ends with its own frame
    rec.close()


def test_the_documented_imports_work_and_cost_nothing_until_used():
    code = ("import sys, gefu_sim.data.ddd17_format\n"
            "assert 'gefu_sim.data.reader' not in sys.modules\n"
            "from gefu_sim.data import DataError, ExportRecording, RawRecording, RawWriter\n"
            "import gefu_sim.data.reader as r, gefu_sim.data.writer as w\n"
            "assert (RawRecording, ExportRecording, DataError, RawWriter) == (r.RawRecording, r.ExportRecording, "
            "r.DataError, w.RawWriter)\n")
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert r.returncode == 0, r.stderr[-2000:]
    import gefu_sim.data

    with pytest.raises(ImportError):
        from gefu_sim.data import NoSuchThing  # noqa: F401
    assert {"RawRecording", "ExportRecording", "RawWriter"} <= set(dir(gefu_sim.data))


def _export(path, dvs_frame):
    """A minimal ddd20-utils export.py file with the given dvs_frame, two bins."""
    with h5py.File(path, "w") as h5:
        h5["timestamp"] = np.array([100.0, 100.05])
        h5.create_dataset("aps_frame", data=np.zeros((2, 260, 346), np.uint8))
        h5.create_dataset("dvs_frame", data=dvs_frame)
        h5["steering_wheel_angle"] = np.array([1.0, 2.0])
        h5["vehicle_speed"] = np.array([50.0, 50.0])


def test_dataset_info_on_an_export_calls_its_event_count_a_lower_bound(tmp_path, capsys):
    from gefu_sim.cli import main
    from gefu_sim.data import inspect

    d = np.zeros((2, 260, 346), np.int16)
    d[0, 10, 10], d[1, 20, 20] = 3, -2  # at least 5 events; ON and OFF at one pixel would cancel
    _export(tmp_path / "e.hdf5", d)
    assert main(["dataset", "info", str(tmp_path / "e.hdf5"), "--json"]) == 0
    info = json.loads(capsys.readouterr().out)
    assert info["n_events_lower_bound"] == 5 and "n_events" not in info and "at least" in info["n_events_note"]
    assert main(["dataset", "info", str(tmp_path / "e.hdf5")]) == 0
    text = capsys.readouterr().out
    assert "n_events_lower_bound: 5" in text and "at least" in text and "  n_events:" not in text
    # Maqueda et al.'s (N, H, W, 2) ON/OFF frames hold the count itself
    both = np.zeros((2, 260, 346, 2), np.int16)
    both[0, 10, 10] = (3, 4)
    _export(tmp_path / "m.hdf5", both)
    info = inspect.info(tmp_path / "m.hdf5")
    assert info["n_events"] == 7 and "n_events_lower_bound" not in info


def test_recordings_of_an_older_simulator_are_not_current(tmp_path):
    """The pipeline re-records a recording whose simulator version is not today's (the cache
    fingerprint hashes files, not the code that made them)."""
    import h5py

    from gefu_sim.env.version import SIMULATOR_VERSION
    from gefu_sim.pipeline import recording_is_current

    for version, current in ((SIMULATOR_VERSION, True), (SIMULATOR_VERSION - 1, False), (None, False)):
        path = tmp_path / f"v{version}.hdf5"
        with h5py.File(path, "w") as h5:
            grp = h5.create_group("gefu")
            if version is not None:
                grp.attrs["simulator_version"] = version
        assert recording_is_current(path) is current
    assert not recording_is_current(tmp_path / "missing.hdf5")


def _dataset_names(h5: h5py.File) -> list[str]:
    names = []
    h5.visititems(lambda name, obj: names.append(name) if isinstance(obj, h5py.Dataset) else None)
    return names


def test_a_profiles_recordings_are_driven_side_by_side_and_equal_sequential_ones(tmp_path, monkeypatch):
    """sim_cache drives the missing recordings in one process per core; each file equals the one
    driven alone in this process (a recording depends on its own seed only)."""
    from gefu_sim import pipeline

    monkeypatch.chdir(tmp_path)
    plan = [pipeline.PlannedRecording("racetrack", "train", seed, 0.05, 0.05, tmp_path / f"rec{seed}.hdf5")
            for seed in (1, 2)]
    monkeypatch.setattr(pipeline, "recording_plan", lambda profile: plan)
    monkeypatch.setattr(pipeline, "sim_cache_is_current", lambda profile: True)  # the recordings are under test
    monkeypatch.setattr("gefu_sim.machine.usable_cores", lambda: 2)  # the side-by-side path, on any machine
    pipeline.sim_cache("quick", progress=False)
    for r in plan:
        alone = tmp_path / f"alone{r.seed}.hdf5"
        collect.record_scenario(r.scenario, r.minutes * 60, alone, seed=r.seed, noise_std=r.noise_std, progress=False,
                                split=r.split)
        with h5py.File(r.path) as a, h5py.File(alone) as b:
            names = _dataset_names(a)
            assert names and names == _dataset_names(b)
            for name in names:
                x, y = a[name][()], b[name][()]
                assert x.dtype == y.dtype and np.shape(x) == np.shape(y), name
                if x.dtype.kind == "O":  # variable-length rows (the DVS packets)
                    assert all(np.array_equal(u, v) for u, v in zip(x.ravel(), y.ravel())), name
                else:
                    assert x.tobytes() == y.tobytes(), name
