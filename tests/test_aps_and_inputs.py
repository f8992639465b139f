"""APS model behaviour; event histograms; normalisation and input strategies."""

import numpy as np
import pytest

from gefu_sim.sensors import (
    APSConfig,
    APSSensor,
    EventScaling,
    EventStatsAccumulator,
    InputSpec,
    build_input,
    event_frames,
    event_histogram,
    make_events,
)

SMALL = dict(width=40, height=30)


def capture_const(level, config, seed=0, n=1):
    sensor = APSSensor(config, seed=seed)
    frames = np.full((n, config.height, config.width), level, np.float32)
    return sensor.capture(frames, np.arange(1, n + 1) * 10_000)


def test_aps_saturates_in_bright_light_and_is_black_in_the_dark():
    cfg = APSConfig(exposure_mode="fixed", exposure_us=5000, **SMALL)
    assert np.all(capture_const(100.0, cfg) == 255)
    assert capture_const(0.0, cfg).mean() < 20  # read noise only
    assert cfg.dynamic_range_db == pytest.approx(60.0)


def test_aps_dark_scenes_are_noisier_relative_to_signal():
    cfg = APSConfig(exposure_mode="fixed", exposure_us=5000, response_gamma=1.0, **SMALL)
    bright = capture_const(0.05, cfg).astype(float)
    dark = capture_const(0.002, cfg).astype(float)
    assert dark.std() / dark.mean() > 2 * bright.std() / bright.mean()


def test_aps_motion_blur_over_sub_frames():
    cfg = APSConfig(exposure_mode="fixed", exposure_us=40_000, **SMALL)
    frames = np.full((4, 30, 40), 0.01, np.float32)
    for i in range(4):  # a bright bar moving 8 px per sub-frame
        frames[i, :, 4 + 8 * i : 8 + 8 * i] = 0.2
    blurred = APSSensor(cfg).capture(frames, [10_000, 20_000, 30_000, 40_000])
    sharp_cfg = APSConfig(exposure_mode="fixed", exposure_us=2_000, **SMALL)
    sharp = APSSensor(sharp_cfg).capture(frames * 20, [10_000, 20_000, 30_000, 40_000])
    lit_cols = lambda img: int(np.sum(img.mean(axis=0) > img.mean() + 10))  # noqa: E731
    assert lit_cols(blurred) >= 14  # the bar smeared over all four positions
    assert lit_cols(sharp) <= 6


def test_aps_auto_exposure_adapts_with_a_lag():
    cfg = APSConfig(exposure_mode="auto", **SMALL)
    sensor = APSSensor(cfg)
    frame = np.full((1, 30, 40), 0.3, np.float32)
    means = [sensor.capture(frame, [50_000 * (k + 1)]).mean() for k in range(40)]
    target_dn = 255 * cfg.auto_target**cfg.response_gamma
    assert abs(means[-1] - target_dn) < 8
    dark = frame * 0.1  # entering a tunnel: the first frames come out too dark
    after = [sensor.capture(dark, [50_000 * (41 + k)]).mean() for k in range(40)]
    assert after[0] < 0.5 * target_dn and abs(after[-1] - target_dn) < 10
    assert APSSensor(cfg, seed=3).capture(frame, [1]).tobytes() == APSSensor(cfg, seed=3).capture(frame, [1]).tobytes()


def test_aps_rejects_bad_config_and_frames():
    with pytest.raises(ValueError, match="exposure_mode"):
        APSConfig(exposure_mode="manual")
    with pytest.raises(ValueError, match="exposure_us"):
        APSConfig(exposure_us=10**7)
    with pytest.raises(ValueError, match="N×"):
        APSSensor(APSConfig(**SMALL)).capture(np.zeros((1, 5, 5), np.float32), [1])


def _tonic_like_frames(ev, w, h, window):
    """Reference: tonic's ToFrame(time_window) with channels by p (0 = OFF, 1 = ON)."""
    t = ev["t"]
    n = max(1, (t[-1] - t[0] - window) // window + 1)
    out = np.zeros((n, 2, h, w), np.int32)
    for e in ev:
        k = (e["t"] - t[0]) // window
        if k < n:
            out[k, int(e["p"]), e["y"], e["x"]] += 1
    return out


def test_event_frames_match_tonic_semantics_and_conserve_counts():
    rng = np.random.default_rng(0)
    n = 5000
    t = np.sort(rng.integers(0, 1_000_000, n))
    ev = make_events(rng.integers(0, 17, n), rng.integers(0, 11, n), t, rng.random(n) < 0.4)
    ours = event_frames(ev, 17, 11, 50_000)
    ref = _tonic_like_frames(ev, 17, 11, 50_000)
    np.testing.assert_array_equal(ours, ref[:, ::-1])  # (ON, OFF) vs tonic's (OFF, ON)
    last_end = t[0] + 50_000 * ours.shape[0]
    assert ours.sum() == np.sum(t < last_end)
    single = event_histogram(ev, 17, 11, 100_000, 150_000)
    assert single.sum() == np.sum((t >= 100_000) & (t < 150_000))
    assert single[0].sum() == np.sum((t >= 100_000) & (t < 150_000) & ev["p"])


def test_event_scaling_statistics_and_round_trip(tmp_path):
    rng = np.random.default_rng(0)
    frames = rng.poisson(1.5, (10, 2, 20, 30)).astype(np.int32)
    acc = EventStatsAccumulator()
    for f in frames:
        acc.update(f)
    s = acc.finish()
    on = frames[:, 0][frames[:, 0] > 0]
    assert s.on_sup == pytest.approx(on.mean() + 3 * on.std())
    s.save(tmp_path / "s.json")
    assert EventScaling.load(tmp_path / "s.json") == s


def test_input_strategies_channel_layouts():
    rng = np.random.default_rng(0)
    aps = rng.integers(0, 256, (260, 346), dtype=np.uint8)
    counts = rng.poisson(2.0, (2, 260, 346)).astype(np.int32)
    scaling = EventScaling(on_sup=4.0, off_sup=5.0)
    gray = aps[30:230, 73:273] / 255.0
    on = np.minimum(counts[0, 30:230, 73:273] / 4.0, 1)
    off = np.minimum(counts[1, 30:230, 73:273] / 5.0, 1)
    x = {s: build_input(aps, counts, scaling, InputSpec(strategy=s)) for s in ("aps", "dvs", "cmb", "dbl", "maqueda")}
    for s, arr in x.items():
        assert arr.dtype == np.float32 and arr.min() >= 0 and arr.max() <= 1, s
    np.testing.assert_allclose(x["aps"], np.stack([gray] * 3), atol=1e-6)
    np.testing.assert_allclose(x["dvs"], np.stack([on, off, 0 * on]), atol=1e-6)
    np.testing.assert_allclose(x["cmb"], np.stack([on, off, gray]), atol=1e-6)
    assert x["dbl"].shape == (6, 200, 200)
    np.testing.assert_allclose(x["dbl"][:3], x["aps"])
    np.testing.assert_allclose(x["dbl"][3:], x["dvs"])
    np.testing.assert_allclose(x["maqueda"][0], 0.5 + 0.5 * (on - off), atol=1e-6)
    small = build_input(aps, counts, scaling, InputSpec(strategy="cmb", size=64))
    assert small.shape == (3, 64, 64)
    top = build_input(aps, counts, scaling, InputSpec(strategy="aps", crop_anchor="top"))
    np.testing.assert_allclose(top[0], aps[:200, 73:273] / 255.0, atol=1e-6)
    with pytest.raises(ValueError, match="unknown input strategy"):
        InputSpec(strategy="rgb")


def test_resize_keeps_six_channel_dbl_inputs_consistent():
    rng = np.random.default_rng(1)
    aps = rng.integers(0, 256, (260, 346), dtype=np.uint8)
    counts = rng.poisson(2.0, (2, 260, 346)).astype(np.int32)
    s = EventScaling(on_sup=4.0, off_sup=5.0)
    dbl = build_input(aps, counts, s, InputSpec(strategy="dbl", size=64))
    assert dbl.shape == (6, 64, 64)
    np.testing.assert_allclose(dbl[:3], build_input(aps, counts, s, InputSpec(strategy="aps", size=64)), atol=1e-6)
    np.testing.assert_allclose(dbl[3:], build_input(aps, counts, s, InputSpec(strategy="dvs", size=64)), atol=1e-6)
