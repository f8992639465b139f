"""The dashcam draws the same images as the renderer it replaced, and draws them deterministically.

Reference renders: tests/data/dashcam_reference.npz, written by `make_references()` below
(`.venv/bin/python tests/test_render_equivalence.py`) from the renderer as it was before the
homography-warp rewrite (issue 12; that renderer is kept frozen in
gefu_sim/bench/reference_dashcam.py, and `make_references(frozen=True)` regenerates the file
from it should the scenes change). For every condition in envs/*.toml the expert drives from
`reset(seed=100)` (sensors off: the expert steers from the state, so the poses do not depend
on the images) and the pose of the ego and of the other vehicles is kept after 0.5, 2 and 4 s,
plus frames at the first tunnel's portal, inside it and at its exit (`tunnel`), a car close
ahead (`fast`), two cars ahead against the low sun (`glare`) and among the street lamps
(`night`). A fresh env with the same seed then renders those poses in order. The file keeps the
poses and the images as uint16 codes of log2 irradiance (1/1024 per code, 0.07 % of the value:
far below the bounds tested), plus a fingerprint of each scene so that a change of the scene
generation (gefu_sim/env) is reported as such rather than as a rendering difference.

Tunnel walls, ceilings and portals are left out of the comparison: since the realism issue
(14) they are textured and shaded per pixel (gefu_sim/render/tunnel_surface.py) where the
references have one flat value per panel; tests/test_tunnel_surfaces.py tests them.

Bounds, per frame, with the worst frame measured when the rewrite landed in brackets:
- mean |log2 E_new − log2 E_ref| < 0.005 (0.35 %) [0.0004] and mean |E_new − E_ref| / mean
  E_ref < 0.005 [0.0002] (the low sun's disc, 400× brighter than the rest, is left out of the
  linear measure); no more than 0.1 % of the pixels off by more than 10 % (|Δlog2| > 0.14)
  [0.02 %]. What may differ: bilinear sampling positions rounded to 1/32 texel along another
  path (cv2.warpPerspective instead of per-pixel maps), the mip pyramid now world-aligned (it
  took the phase of the map's last redraw, which moved the far, coarsely filtered texture a
  little at every redraw), and the storage's own 1/1024 log2 step.
- where a world light map lights the ground (street lamps: `night`; tunnel lighting:
  `tunnel`): mean |Δlog2| < 0.04 [night 0.029, tunnel 0.004], mean relative < 0.03 [0.019],
  0.5 % of the pixels off by more than 10 % [0.3 %]. The old light map was sampled 0.2 m (in x
  and in y) away from where its values were computed: lamp pools sat 0.28 m off their lamps,
  which changes the light by up to 4 % where a pool is steepest; the new map is world-aligned
  on its 0.5 m grid and sampled where it was computed. Its tunnel edge is still 0.5 m
  texels, in another phase; light on boxes is evaluated at their centres, not read from the
  nearest texel.
- lane markings in the same place: the masks of bright narrow runs (row by row, as in
  tests/test_env.py) have IoU ≥ 0.9 with the reference's [0.92 in `tunnel`, where the light
  edge at the wall's foot makes narrow bright jags of its own; ≥ 0.96 elsewhere].
"""

from __future__ import annotations

import math
import time
from pathlib import Path

import numpy as np
import pytest

import gefu_sim  # noqa: F401  (registers the ids, selects the offscreen SDL driver)
from gefu_sim.env.registration import make_env
from gefu_sim.env.scenario import load_scenario
from gefu_sim.render.camera import PinholeCamera
from gefu_sim.render.scenery import VehicleSnapshot
from gefu_sim.render.world import in_tunnel

DATA = Path(__file__).parent / "data" / "dashcam_reference.npz"
SEED = 100
CONDITIONS = ("day", "dusk", "night", "tunnel", "glare", "fog", "stop_and_go", "fast", "racetrack", "lane_keeping")
EXTRA_TIMES_S = {"tunnel": (10.0, 15.0, 23.5), "fast": (9.5,), "glare": (14.0,), "night": (12.0,)}
LOG_STEP = 1.0 / 1024  # log2 irradiance per uint16 code
LOG_MIN = -32.0
MAX_VEHICLES = 8


def times_s(condition: str) -> tuple[float, ...]:
    return tuple(sorted((0.5, 2.0, 4.0) + EXTRA_TIMES_S.get(condition, ())))


def drive_poses(condition: str, seed: int = SEED) -> np.ndarray:
    """(frames, 4 + 6·MAX_VEHICLES) float64 rows: ego x, y, heading, in-tunnel flag, then per
    other vehicle x, y, heading, length, width, albedo (NaN-padded)."""
    env = make_env(condition, sensors=False)
    env.reset(seed=seed)
    u = env.unwrapped
    rows = []
    step_s = 1.0 / u.scenario.policy_hz
    for t in times_s(condition):
        while u.t_us * 1e-6 < t - 1e-9:
            env.step(u.expert_action())
        v = u.inner.vehicle
        row = np.full(4 + 6 * MAX_VEHICLES, np.nan)
        row[:4] = [*v.position, v.heading, float(bool(u.world.tunnels) and in_tunnel(u.world, v.position))]
        others = [o for o in u.inner.road.vehicles if o is not v][:MAX_VEHICLES]
        for i, o in enumerate(others):
            row[4 + 6 * i: 10 + 6 * i] = [*o.position, o.heading, o.LENGTH, o.WIDTH, getattr(o, "albedo", 0.3)]
        rows.append(row)
        assert abs(u.t_us * 1e-6 - t) < step_s / 2
    env.close()
    return np.array(rows)


def scene_fingerprint(env) -> np.ndarray:
    """A few sums over the scene an env built on reset (roadside objects, lamps, tunnels, lanes)."""
    u = env.unwrapped
    w, lanes = u.world, u._renderer.ground.lanes
    return np.array([len(w.objects.centre), w.objects.centre.sum(), w.objects.size.sum(), len(w.lamps), w.lamps.sum(),
                     len(w.tunnels), sum(t.centre.sum() for t in w.tunnels), len(lanes),
                     sum(lane.centre.sum() for lane in lanes)])


def _cars(row: np.ndarray) -> list[VehicleSnapshot]:
    cars = []
    for i in range(MAX_VEHICLES):
        x, y, h, length, width, albedo = row[4 + 6 * i: 10 + 6 * i]
        if not math.isnan(x):
            cars.append(VehicleSnapshot(np.array([x, y]), float(h), float(length), float(width), float(albedo)))
    return cars


def render_poses(condition: str, poses: np.ndarray, frozen: bool = False, seed: int = SEED):
    """Irradiance images (frames, H, W) of the poses, from a fresh env reset with `seed`, the
    scene fingerprint, and masks (frames, H, W) of the pixels showing a tunnel surface (none
    for the frozen renderer). frozen=True renders with the pre-rewrite renderer."""
    env = make_env(condition, sensors=False)
    env.reset(seed=seed)
    renderer = env.unwrapped._renderer
    if frozen:
        from gefu_sim.bench.reference_dashcam import reference_renderer

        renderer = reference_renderer(renderer)
    images, tunnel = [], []
    for row in poses:
        images.append(renderer.render(row[:2], float(row[2]), _cars(row), tunnel_inside=bool(row[3])))
        ids = getattr(renderer, "surface_ids", None)
        tunnel.append(np.zeros(images[-1].shape, bool) if ids is None else ids >= 0)
    fingerprint = scene_fingerprint(env)
    env.close()
    return np.stack(images), fingerprint, np.stack(tunnel)


def encode(images: np.ndarray) -> np.ndarray:
    code = np.rint((np.log2(np.maximum(images, 2.0**LOG_MIN)) - LOG_MIN) / LOG_STEP)
    return np.clip(code, 0, 65535).astype(np.uint16)


def decode(codes: np.ndarray) -> np.ndarray:
    return np.exp2(codes.astype(np.float64) * LOG_STEP + LOG_MIN)


def make_references(path: Path = DATA, frozen: bool = False) -> None:
    out = {}
    for name in CONDITIONS:
        poses = drive_poses(name)
        images, fingerprint, _ = render_poses(name, poses, frozen=frozen)
        out[f"{name}/poses"], out[f"{name}/images"], out[f"{name}/fingerprint"] = poses, encode(images), fingerprint
    path.parent.mkdir(parents=True, exist_ok=True)
    np.savez_compressed(path, **out)


# ---------------------------------------------------------------------------------- checks
MARKING_IOU = 0.9
# (mean |Δlog2|, mean relative, fraction of pixels with |Δlog2| > OUTLIER_LOG2)
BOUNDS = {"default": (0.005, 0.005, 0.001), "light map": (0.04, 0.03, 0.005)}
LIGHT_MAPPED = ("night", "tunnel")
OUTLIER_LOG2 = 0.14


def marking_mask(image: np.ndarray, first_row: int) -> np.ndarray:
    """Narrow bright runs (≤ 15 px) per ground row: the lane markings."""
    mask = np.zeros(image.shape, bool)
    for r in range(first_row, image.shape[0]):
        row = image[r]
        med = np.median(row)
        bright = np.concatenate([[0], (row > med + 0.5 * (row.max() - med)).astype(np.int8), [0]])
        edges = np.flatnonzero(np.diff(bright))
        for a, b in zip(edges[::2], edges[1::2]):
            if b - a <= 15:
                mask[r, a:b] = True
    return mask


def compare(new: np.ndarray, ref: np.ndarray, first_row: int, skip: np.ndarray | None = None) -> dict:
    """Differences of one frame (linear irradiance images) against its reference, over the
    pixels not in `skip`."""
    keep = np.ones(new.shape, bool) if skip is None else ~skip
    dlog = np.abs(np.log2(np.maximum(new, 2.0**LOG_MIN)) - np.log2(ref))[keep]
    not_sun = (ref < 50.0 * np.median(ref)) & keep
    rel = np.abs(new - ref)[not_sun].mean() / ref[not_sun].mean()
    # markings are looked for below the far, faded rows (where they are a pixel wide or less)
    m_new, m_ref = marking_mask(new, first_row + 12) & keep, marking_mask(ref, first_row + 12) & keep
    union = (m_new | m_ref).sum()
    return {"mean_log2": float(dlog.mean()), "mean_rel": float(rel), "outliers": float((dlog > OUTLIER_LOG2).mean()),
            "marking_iou": float((m_new & m_ref).sum() / union) if union else 1.0}


@pytest.fixture(scope="module")
def references():
    if not DATA.exists():
        pytest.fail(f"{DATA} is missing; make it with `.venv/bin/python {Path(__file__).name}`")
    with np.load(DATA) as z:
        return {k: z[k] for k in z.files}


@pytest.mark.parametrize("name", CONDITIONS)
def test_renders_match_the_references(name, references):
    poses = references[f"{name}/poses"]
    images, fingerprint, tunnel = render_poses(name, poses)
    if not np.allclose(fingerprint, references[f"{name}/fingerprint"], rtol=1e-9, atol=1e-9):
        pytest.fail(f"the {name} scene for seed {SEED} changed (gefu_sim/env or world generation), not only its rendering; "
                    f"regenerate {DATA.name} from the frozen renderer: make_references(frozen=True)")
    ref = decode(references[f"{name}/images"])
    first_row = int(math.floor(PinholeCamera(load_scenario(name).camera).horizon_row)) + 1
    mean_log2, mean_rel, outliers = BOUNDS["light map" if name in LIGHT_MAPPED else "default"]
    for k, (new, old) in enumerate(zip(images, ref)):
        d = compare(new, old, first_row, skip=tunnel[k])
        where = f"{name} frame {k} (t = {times_s(name)[k]} s): {d}"
        assert d["mean_log2"] < mean_log2 and d["mean_rel"] < mean_rel and d["outliers"] < outliers, where
        assert d["marking_iou"] >= MARKING_IOU, where


@pytest.mark.parametrize("name", ("day", "night", "tunnel"))
def test_the_frozen_renderer_still_draws_the_references(name, references):
    """The benchmark's baseline (gefu_sim/bench/reference_dashcam.py) is the renderer that made them.
    Bit for bit on the machine that wrote the file; on another CPU, numpy's vectorised float math
    (AVX2 against AVX-512) rounds a few light-mapped pixels across one storage code (measured on an
    AMD EPYC: night 2 pixels, tunnel 2, of 0.36 M and 0.54 M, each by 1 code = 1/1024 log2), so at
    most one code on at most 1e-4 of the pixels. A change of the renderer moves far more."""
    images, _, _ = render_poses(name, references[f"{name}/poses"], frozen=True)
    diff = np.abs(encode(images).astype(np.int64) - references[f"{name}/images"].astype(np.int64))
    assert diff.max() <= 1 and (diff > 0).mean() <= 1e-4, f"{name}: max {diff.max()} codes, {(diff > 0).mean():.2e} of pixels"


def test_scrolled_maps_equal_maps_drawn_at_once():
    """The ground map and the light map, scrolled along a drive, hold what drawing them whole
    around the last point gives: the image of a pose does not depend on the way there."""
    env = make_env("night", sensors=False)
    env.reset(seed=SEED)
    r = env.unwrapped._renderer
    rng = np.random.default_rng(0)
    xy = np.array(env.unwrapped.inner.vehicle.position)
    for _ in range(6):  # moves of 15–35 m per axis: one or two strips each
        xy = xy + rng.uniform(15, 35, 2) * rng.choice([-1, 1], 2)
        r.ground.ensure(xy)
        r.light.ensure(xy)
    scrolled = [{k: a.copy() for k, a in raster.levels.items()} for raster in [*r.ground.rasters, r.light]]
    r.ground._draw(r.ground.centre)
    r.light.move(r.light.centre, full=True)
    for levels, raster in zip(scrolled, [*r.ground.rasters, r.light]):
        for k, a in levels.items():
            np.testing.assert_allclose(a, raster.levels[k], rtol=0, atol=1e-7, err_msg=f"level {k}")  # pyrDown's SIMD tails
    env.close()


def test_two_envs_with_one_seed_render_identical_frames():
    frames = []
    for _ in range(2):
        env = make_env("night", sensors=False)
        env.reset(seed=7)
        u = env.unwrapped
        run = []
        for k in range(40):  # 2 s at 60 km/h: the ground map moves at least once
            env.step(u.expert_action())
            if k % 10 == 9:
                run.append(u._render_frame())
        frames.append(np.stack(run))
        env.close()
    assert np.array_equal(frames[0], frames[1])


if __name__ == "__main__":
    t0 = time.perf_counter()
    make_references()
    print(f"wrote {DATA} ({DATA.stat().st_size / 1e6:.2f} MB) in {time.perf_counter() - t0:.1f} s")
