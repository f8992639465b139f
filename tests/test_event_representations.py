"""Voxel grid and time surface (gefu_sim/sensors/event_representations.py), with tonic as the oracle.

Where our definition and tonic's coincide the two must agree to float tolerance; where they differ
(stated in each test) ours is checked against a slow, literal implementation of the definition.
The tonic tests skip when tonic is not installed; the others always run.
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from gefu_sim.config import ConfigError
from gefu_sim.sensors.event_frames import event_histogram
from gefu_sim.sensors.event_representations import (
    DEFAULT_TAU_US,
    NEVER_US,
    TimeSurface,
    empty_time_surface_state,
    time_surface,
    voxel_grid,
)
from gefu_sim.sensors.events import EVENT_DTYPE, concatenate_sorted, empty_events, make_events

W, H = 13, 7  # small and non-square, so x/y or W/H mix-ups show
WINDOW_US = 50_000


def random_events(rng: np.random.Generator, n: int, t_lo: int, t_hi: int, sort: bool = True) -> np.ndarray:
    """n events with t uniform in [t_lo, t_hi), on a W×H sensor; repeated pixels are likely."""
    t = rng.integers(t_lo, t_hi, n)
    ev = make_events(rng.integers(0, W, n), rng.integers(0, H, n), np.sort(t) if sort else t, rng.random(n) < 0.5)
    return ev


def with_int_polarity(events: np.ndarray) -> np.ndarray:
    """Same events with p as int64 0/1: what tonic's voxel grid needs (see test_tonic_voxel_grid_bool_polarity)."""
    out = np.empty(len(events), dtype=[("x", np.int16), ("y", np.int16), ("t", np.int64), ("p", np.int64)])
    for name in ("x", "y", "t"):
        out[name] = events[name]
    out["p"] = events["p"]
    return out


def reference_voxel_grid(events, width, height, t_start, t_end, bins):
    """The written definition, one event and one bin at a time."""
    grid = np.zeros((bins, height, width))
    for e in events:
        if not t_start <= e["t"] < t_end:
            continue
        t_star = (bins - 1) * (e["t"] - t_start) / (t_end - t_start)
        for b in range(bins):
            grid[b, e["y"], e["x"]] += (1.0 if e["p"] else -1.0) * max(0.0, 1.0 - abs(b - t_star))
    return grid


def reference_time_surface(events, width, height, t_end, tau):
    """The written definition: per pixel and polarity, the latest event with t < t_end."""
    surface = np.zeros((2, height, width))
    for c, polarity in enumerate((True, False)):  # (ON, OFF)
        for y in range(height):
            for x in range(width):
                ts = [e["t"] for e in events if e["x"] == x and e["y"] == y and e["p"] == polarity and e["t"] < t_end]
                if ts:
                    surface[c, y, x] = math.exp(-(t_end - max(ts)) / tau)
    return surface


# --- voxel grid -----------------------------------------------------------------------------------------------


def test_voxel_grid_equals_tonic_under_its_normalisation():
    """tonic: t* = n·(t − t_first)/(t_last − t_first) in [0, n], weights beyond bin n − 1 dropped.

    That is our definition with bins = n + 1 over [t_first, t_last), minus the last plane: the last
    event (t* = n) is out of our half-open window and dropped by tonic, and our plane n holds exactly
    the right-hand weights tonic drops. Any sorted events, not anchored to a window.
    """
    tonic_transforms = pytest.importorskip("tonic.transforms")
    rng = np.random.default_rng(11)
    for n_bins in (1, 3, 5, 10):
        ev = random_events(rng, 400, 123_456, 123_456 + 37_777)
        t0, t1 = int(ev["t"][0]), int(ev["t"][-1])
        theirs = tonic_transforms.ToVoxelGrid(sensor_size=(W, H, 2), n_time_bins=n_bins)(with_int_polarity(ev))
        assert theirs.shape == (n_bins, 1, H, W)
        ours = voxel_grid(ev, W, H, t0, t1, bins=n_bins + 1)[:n_bins]
        np.testing.assert_allclose(ours, theirs[:, 0], rtol=1e-6, atol=1e-5)


def test_voxel_grid_equals_tonic_on_an_anchored_window():
    """Our window grid = tonic's when the slice's first event is at t_start and its last event at
    t_start + window·n/(n − 1): tonic's n/(t_last − t_first) then equals our (bins − 1)/window, and that
    last event is outside our window and dropped by tonic. No other event may lie past t_end (tonic would
    put part of it into bin n − 1)."""
    tonic_transforms = pytest.importorskip("tonic.transforms")
    rng = np.random.default_rng(12)
    n_bins, t_start = 5, 1_000_000
    anchor_t = t_start + WINDOW_US * n_bins // (n_bins - 1)  # 62 500 µs after t_start, exact
    inside = random_events(rng, 500, t_start + 1, t_start + WINDOW_US)
    first = make_events([3], [2], [t_start], [False])
    anchor = make_events([5], [6], [anchor_t], [True])
    ev = concatenate_sorted([first, inside, anchor])
    theirs = tonic_transforms.ToVoxelGrid(sensor_size=(W, H, 2), n_time_bins=n_bins)(with_int_polarity(ev))
    ours = voxel_grid(ev, W, H, t_start, t_start + WINDOW_US, bins=n_bins)
    np.testing.assert_allclose(ours, theirs[:, 0], rtol=1e-6, atol=1e-5)


def test_tonic_voxel_grid_bool_polarity():
    """Why the tonic tests convert p to int: tonic 1.7 does pols[pols == 0] = -1 on p, which for a bool p
    (our EVENT_DTYPE) writes True, so every event counts +1. If this starts failing, tonic fixed it: update
    the module docstring."""
    tonic_transforms = pytest.importorskip("tonic.transforms")
    rng = np.random.default_rng(13)
    ev = random_events(rng, 300, 0, WINDOW_US)
    theirs = tonic_transforms.ToVoxelGrid(sensor_size=(W, H, 2), n_time_bins=4)(ev)
    all_on = ev.copy()
    all_on["p"] = True
    ours = voxel_grid(all_on, W, H, int(ev["t"][0]), int(ev["t"][-1]), bins=5)[:4]
    np.testing.assert_allclose(ours, theirs[:, 0], rtol=1e-6, atol=1e-5)


def test_voxel_grid_matches_the_definition_on_window_bounds():
    """Window normalisation (differs from tonic's first/last-event one): unsorted events, some outside the
    window and some exactly on its bounds, against the literal definition."""
    rng = np.random.default_rng(14)
    t_start = 200_000
    ev = random_events(rng, 300, t_start - 10_000, t_start + WINDOW_US + 10_000, sort=False)
    edges = make_events([0, 1, 2, 12], [0, 1, 2, 6], [t_start, t_start + WINDOW_US - 1, t_start + WINDOW_US, t_start - 1],
                        [True, False, True, False])
    ev = np.concatenate([ev, edges])
    for bins in (1, 2, 5, 9):
        ours = voxel_grid(ev, W, H, t_start, t_start + WINDOW_US, bins=bins)
        np.testing.assert_allclose(ours, reference_voxel_grid(ev, W, H, t_start, t_start + WINDOW_US, bins), atol=1e-5)


def test_voxel_mass_per_pixel_is_on_minus_off():
    """The two bilinear weights of an event sum to 1, so the bins of a pixel sum to ON − OFF counts."""
    rng = np.random.default_rng(15)
    ev = random_events(rng, 2000, 0, WINDOW_US)
    counts = event_histogram(ev, W, H, 0, WINDOW_US).astype(np.float64)
    for bins in (1, 5, 7):
        grid = voxel_grid(ev, W, H, 0, WINDOW_US, bins=bins)
        np.testing.assert_allclose(grid.sum(axis=0, dtype=np.float64), counts[0] - counts[1], atol=1e-4)


def test_voxel_grid_ignores_events_outside_the_window():
    rng = np.random.default_rng(16)
    t_start, t_end = 500_000, 550_000
    inside = random_events(rng, 300, t_start, t_end)
    outside = np.concatenate([random_events(rng, 100, 0, t_start), random_events(rng, 100, t_end, t_end + 80_000),
                              make_events([4], [4], [t_end], [True])])  # t_end itself: half-open
    both = concatenate_sorted([inside, outside])
    np.testing.assert_array_equal(voxel_grid(both, W, H, t_start, t_end), voxel_grid(inside, W, H, t_start, t_end))
    assert not voxel_grid(outside, W, H, t_start, t_end).any()


def test_voxel_grid_does_not_depend_on_first_and_last_event_times():
    """The point of window normalisation: an event keeps its bins whatever else fired in the window."""
    one = make_events([2], [3], [12_500], [True])  # t* = 1 with 5 bins over [0, 50 ms)
    expected = np.zeros((5, H, W), np.float32)
    expected[1, 3, 2] = 1.0
    np.testing.assert_array_equal(voxel_grid(one, W, H, 0, WINDOW_US), expected)
    later = concatenate_sorted([one, make_events([7], [1], [40_000], [False])])
    np.testing.assert_array_equal(voxel_grid(later, W, H, 0, WINDOW_US)[:, 3, 2], expected[:, 3, 2])


def test_voxel_grid_shapes_dtypes_and_errors():
    rng = np.random.default_rng(17)
    ev = random_events(rng, 50, 0, WINDOW_US)
    grid = voxel_grid(ev, W, H, 0, WINDOW_US, bins=4)
    assert grid.shape == (4, H, W) and grid.dtype == np.float32
    empty = voxel_grid(empty_events(), W, H, 0, WINDOW_US)
    assert empty.shape == (5, H, W) and empty.dtype == np.float32 and not empty.any()
    for bad in ({"t_end_us": 0}, {"t_end_us": -5}, {"bins": 0}):
        kwargs = {"t_start_us": 0, "t_end_us": WINDOW_US, "bins": 5} | bad
        with pytest.raises(ConfigError):
            voxel_grid(ev, W, H, **kwargs)


# --- time surface ---------------------------------------------------------------------------------------------


def test_time_surface_equals_tonic_on_windows_anchored_at_the_first_event():
    """tonic evaluates surface k at t_first + (k + 1)·dt with all events so far in memory, channels (OFF, ON),
    float64, and drops the last incomplete slice. With our windows anchored at the first event, carrying the
    state window to window, the two agree up to the channel flip."""
    tonic_transforms = pytest.importorskip("tonic.transforms")
    rng = np.random.default_rng(21)
    t0, tau = 3_000_017, 30_000.0
    ev = concatenate_sorted([make_events([0], [0], [t0], [True]), random_events(rng, 600, t0 + 1, t0 + 4 * WINDOW_US + 20_000)])
    theirs = tonic_transforms.ToTimesurface(sensor_size=(W, H, 2), dt=WINDOW_US, tau=tau)(ev)
    assert theirs.shape == (4, 2, H, W)  # the incomplete fifth window is dropped
    surface_state = TimeSurface(W, H, tau_us=tau)
    for k in range(len(theirs)):
        start, end = t0 + k * WINDOW_US, t0 + (k + 1) * WINDOW_US
        window = ev[(ev["t"] >= start) & (ev["t"] < end)]
        np.testing.assert_allclose(surface_state.update(window, end), theirs[k, ::-1], rtol=1e-6, atol=1e-7)


def test_time_surface_matches_the_definition():
    """Unsorted events, some at and after t_end (ignored), duplicate pixels, against the literal definition."""
    rng = np.random.default_rng(22)
    t_end = 700_000
    ev = random_events(rng, 250, t_end - 3 * WINDOW_US, t_end + 20_000, sort=False)
    ev = np.concatenate([ev, make_events([1, 1], [1, 1], [t_end, t_end - 1], [True, True])])
    for tau in (5_000.0, DEFAULT_TAU_US):
        surface, _ = time_surface(ev, W, H, t_end, tau)
        np.testing.assert_allclose(surface, reference_time_surface(ev, W, H, t_end, tau), rtol=1e-6, atol=1e-7)


def test_carried_state_equals_the_concatenated_stream():
    rng = np.random.default_rng(23)
    ends = [50_000, 100_000, 133_000, 200_000]  # windows need not be equal
    chunks = [random_events(rng, 150, lo, hi) for lo, hi in zip([0, *ends[:-1]], ends, strict=True)]
    last = None
    for chunk, end in zip(chunks, ends, strict=True):
        surface, last = time_surface(chunk, W, H, end, last_t_us=last)
    whole_surface, whole_last = time_surface(concatenate_sorted(chunks), W, H, ends[-1])
    np.testing.assert_array_equal(last, whole_last)
    np.testing.assert_array_equal(surface, whole_surface)


def test_time_surface_values_and_default_tau():
    rng = np.random.default_rng(24)
    ev = random_events(rng, 60, 0, 3 * WINDOW_US)  # few events: most pixels never fire
    surface, last = time_surface(ev, W, H, 3 * WINDOW_US)
    assert surface.min() >= 0.0 and surface.max() <= 1.0
    np.testing.assert_array_equal(surface == 0, last == NEVER_US)  # 0 exactly where never fired
    # τ defaults to one window: a pixel that fired one window before the end reads e^-1.
    one = make_events([4], [2], [0], [False])
    surface, _ = time_surface(one, W, H, WINDOW_US)
    assert surface[1, 2, 4] == pytest.approx(math.exp(-1), rel=1e-6) and surface.sum() == surface[1, 2, 4]


def test_time_surface_is_pure_and_checks_its_inputs():
    rng = np.random.default_rng(25)
    ev = random_events(rng, 100, 0, WINDOW_US)
    state = empty_time_surface_state(W, H)
    before = state.copy()
    surface, new_state = time_surface(ev, W, H, WINDOW_US, last_t_us=state)
    np.testing.assert_array_equal(state, before)  # input state not modified
    assert surface.shape == (2, H, W) and surface.dtype == np.float32
    assert new_state.shape == (2, H, W) and new_state.dtype == np.int64
    with pytest.raises(ConfigError):  # evaluating before the state's events: time went backwards
        time_surface(empty_events(), W, H, int(ev["t"].max()), last_t_us=new_state)
    with pytest.raises(ConfigError):
        time_surface(ev, W, H, WINDOW_US, tau_us=0)
    with pytest.raises(ConfigError):
        time_surface(ev, W, H, WINDOW_US, last_t_us=np.zeros((2, W, H), np.int64))


def test_time_surface_class_update_and_reset():
    rng = np.random.default_rng(26)
    a, b = random_events(rng, 100, 0, WINDOW_US), random_events(rng, 100, WINDOW_US, 2 * WINDOW_US)
    ts = TimeSurface(W, H)
    assert ts.tau_us == DEFAULT_TAU_US
    ts.update(a, WINDOW_US)
    second = ts.update(b, 2 * WINDOW_US)
    np.testing.assert_array_equal(second, time_surface(concatenate_sorted([a, b]), W, H, 2 * WINDOW_US)[0])
    ts.reset()
    np.testing.assert_array_equal(ts.last_t_us, empty_time_surface_state(W, H))
    # After reset, window a's events are forgotten: only b counts.
    np.testing.assert_array_equal(ts.update(b, 2 * WINDOW_US), time_surface(b, W, H, 2 * WINDOW_US)[0])
    assert ts.update(np.empty(0, EVENT_DTYPE), 2 * WINDOW_US).dtype == np.float32
