"""Recording from the simulator: the expert (with DART noise) drives a scenario while the
APS frames, events and vehicle signals go into a DDD17-format raw recording.

Signals are written at the policy rate (20 Hz); `steering_wheel_angle` is the expert's
label for the visited state (its correction, not the noisy executed command, which goes to
/gefu/executed_steering_wheel_angle); /gefu/road_steering_wheel_angle holds the label's road
part (the curvature feed-forward alone). Signals the simulator has no model for (fuel, gear,
wipers, GPS…) are written as zeros so that ddd20-utils' export.py finds every column.
Recording lengths are rounded up to whole 128-sample signal chunks (6.4 s at 20 Hz), the
unit the DDD17 recorder writes.

Randomness: every random source of a recording draws from its own stream of a seed
sequence rooted at (seed, crc32(scenario name)), so two scenarios recorded with one seed get
independent noise, and one (scenario, seed) reproduces bit for bit.

Timing realism: a real recording never has perfectly periodic, tie-free timing, and
ddd20-utils' tools break on the artefacts of a perfect one. So the *recorded* speed carries
sensor noise and CAN quantisation (the simulated car's speed is untouched), APS frames end
their exposure a little before their policy step ends, and the USB (dvs) and CAN (signal)
paths give host stamps their own latency and jitter.
"""

from __future__ import annotations

import dataclasses
import math
import zlib
from pathlib import Path

import numpy as np
from tqdm import tqdm

from gefu_sim.config import ConfigError
from gefu_sim.conventions import DART_NOISE_STD
from gefu_sim.data.ddd17_format import CHUNK_ROWS, SIGNALS
from gefu_sim.data.writer import RawWriter
from gefu_sim.env.expert import NoiseInjector
from gefu_sim.env.registration import make_env
from gefu_sim.env.scenario import load_scenario
from gefu_sim.env.version import SIMULATOR_VERSION

DEVICE_ORIGIN_US = 5_000_000
HOST_EPOCH_US = 1_700_000_000_000_000  # a fixed host clock origin: recordings are reproducible

# One independent random stream per source; new sources go at the end so that the existing
# streams (and so existing recordings) stay as they are.
STREAMS = ("steering_noise", "speed_noise", "frame_jitter", "dvs_host_jitter", "can_host_jitter")

# vehicle_speed as a CAN bus reports it. OpenXC's range 0…655 km/h is a 16-bit value with a
# 0.01 km/h step; on top of the true speed, a slow wander (wheel slip, tyre radius, cruise
# control hunting) and a little sample-to-sample noise, both fading out towards a standstill,
# where a wheel-speed sensor reads exactly zero.
SPEED_STEPS_PER_KMH = 100  # resolution 0.01 km/h
SPEED_WANDER_STD_KMH = 0.2
SPEED_WANDER_TIME_CONSTANT_S = 3.0
SPEED_NOISE_STD_KMH = 0.05
SPEED_NOISE_FULL_KMH = 10.0  # below this speed the noise shrinks linearly to zero

# A DAVIS frame's end-of-exposure stamp moves with exposure and readout. It falls this long
# before the end of the policy step that rendered it: earlier, not later, so that the frame
# stays in its own step's window (a window owns the frames that end inside it).
FRAME_LEAD_US = (20, 400)  # uniform, µs

# Host arrival − device stamp of the last item. USB: libcaer commits a packet container, then
# the host reads it (1–3 ms). CAN: an OpenXC message is forwarded as it comes (0.2–0.9 ms).
# The CAN path must stay faster than the fastest USB packet: the reader maps signals onto the
# device clock with the minimum USB latency, and a slower CAN sample would be looked up one
# step late (window k would get step k−1's label).
USB_LATENCY_US = (1000, 3000)  # uniform, µs
CAN_LATENCY_US = (200, 900)  # uniform, µs, drawn per signal and sample (one CAN message each)


def recording_seeds(seed: int, scenario_name: str) -> dict[str, np.random.SeedSequence]:
    """One independent SeedSequence per random source of a recording (keys: STREAMS), rooted
    at (seed, crc32(scenario_name)): the seed alone would give every scenario the same noise."""
    root = np.random.SeedSequence([seed, zlib.crc32(scenario_name.encode())])
    return dict(zip(STREAMS, root.spawn(len(STREAMS))))


def steering_noise(noise_std: float, seeds: dict[str, np.random.SeedSequence]) -> NoiseInjector:
    """The DART steering perturbation of a recording, from its own stream (std: normalised action)."""
    return NoiseInjector(noise_std, seed=int(seeds["steering_noise"].generate_state(1, np.uint64)[0]))


def speed_deviation_kmh(n: int, dt_s: float, rng: np.random.Generator) -> np.ndarray:
    """(n,) km/h: a stationary Ornstein–Uhlenbeck wander plus white sensor noise, sampled
    every dt_s; added to the true speed by recorded_speed_kmh."""
    a = math.exp(-dt_s / SPEED_WANDER_TIME_CONSTANT_S)
    kicks = rng.standard_normal(n) * SPEED_WANDER_STD_KMH * math.sqrt(1 - a * a)
    wander = np.empty(n)
    state = rng.standard_normal() * SPEED_WANDER_STD_KMH  # start in the stationary distribution
    for i in range(n):
        state = a * state + kicks[i]
        wander[i] = state
    return wander + rng.standard_normal(n) * SPEED_NOISE_STD_KMH


def recorded_speed_kmh(true_kmh: float, deviation_kmh: float) -> float:
    """The vehicle_speed a CAN bus would report for a true speed: the deviation, scaled down
    near a standstill, added, then clipped at zero and quantised to 1 / SPEED_STEPS_PER_KMH."""
    scale = min(1.0, max(0.0, true_kmh) / SPEED_NOISE_FULL_KMH)
    return round(max(0.0, true_kmh + scale * deviation_kmh) * SPEED_STEPS_PER_KMH) / SPEED_STEPS_PER_KMH


IDLE_RPM = 800.0
RPM_PER_KMH = 30.0  # the recorded gear (3rd) of a mid-size car: ~2,100 rpm at 70 km/h


def engine_speed_rpm(speed_kmh: float) -> float:
    """engine_speed for the recorded speed in the recorded gear, never below idle (view.py reads
    it; a constant 0 is what no running car reports)."""
    return max(IDLE_RPM, RPM_PER_KMH * speed_kmh)


def uniform_us(rng: np.random.Generator, low_high_us: tuple[int, int], shape) -> np.ndarray:
    """int64 µs drawn uniformly from [low, high] (both included)."""
    return rng.integers(low_high_us[0], low_high_us[1], size=shape, endpoint=True, dtype=np.int64)


def packet_bounds(t_us: np.ndarray, t_end_us: int, substeps: int, sub_us: int) -> list[tuple[int, int]]:
    """(start, stop) index ranges of a step's events (t_us sorted, device µs), one per
    simulator sub-step ending at t_end_us: the camera streams a packet per sub-step."""
    bounds = np.searchsorted(t_us, np.arange(t_end_us - (substeps - 1) * sub_us, t_end_us + 1, sub_us), side="right")
    return list(zip(np.concatenate([[0], bounds[:-1]]).tolist(), bounds.tolist()))


SPLITS = ("train", "test")


def record_scenario(scenario, seconds: float, out: Path, seed: int = 0, noise_std: float = DART_NOISE_STD,
                    progress: bool = True, split: str | None = None) -> dict:
    """Drive `scenario` for about `seconds` (rounded up to whole signal chunks) and write a
    raw recording to `out`. Returns a summary.

    split: "train" or "test" makes every window of the recording that split in a cache (a
    test drive must be noise-free: its labels are the expert's clean steering); None keeps the
    DDD17 protocol's split inside the recording (40 s of every 60 s to training)."""
    if split not in (None, *SPLITS):
        raise ConfigError(f"split must be one of {', '.join(SPLITS)} or none, got {split!r}")
    if split == "test" and noise_std != 0:
        raise ConfigError(f"a test recording is a noise-free drive; got noise {noise_std} (use --noise 0)")
    sc = load_scenario(scenario)
    steps = int(math.ceil(seconds * sc.policy_hz / CHUNK_ROWS)) * CHUNK_ROWS
    sc = dataclasses.replace(sc, episode_s=steps / sc.policy_hz + 1.0)
    env = make_env(sc, return_events=True)
    u = env.unwrapped
    seeds = recording_seeds(seed, sc.name)
    noise = steering_noise(noise_std, seeds)
    dt = 1.0 / sc.policy_hz
    sub_us = round(1e6 / sc.sim_hz)
    assert FRAME_LEAD_US[1] < sub_us, "a frame must stay inside its step's last sub-step"
    speed_dev = speed_deviation_kmh(steps, dt, np.random.default_rng(seeds["speed_noise"]))
    frame_lead = uniform_us(np.random.default_rng(seeds["frame_jitter"]), FRAME_LEAD_US, steps)
    # per step: one latency per sub-step packet, then one for the frame
    usb_latency = uniform_us(np.random.default_rng(seeds["dvs_host_jitter"]), USB_LATENCY_US, (steps + 1, sc.substeps + 1))
    can_latency = uniform_us(np.random.default_rng(seeds["can_host_jitter"]), CAN_LATENCY_US, (steps, len(SIGNALS)))
    extra = {"condition": sc.condition, "scenario": sc.name, "seed": seed, "task": sc.task,
             "noise_std": noise_std, "source": "gefu-sim collect", "simulator_version": SIMULATOR_VERSION}
    if split is not None:
        extra["split"] = split
    writer = RawWriter(out, host_origin_us=HOST_EPOCH_US + seed * 10**9, device_origin_us=DEVICE_ORIGIN_US,
                       extra=extra)
    executed, steering, road = [], [], []
    try:
        obs, info = env.reset(seed=seed)
        # The first frame stays at the device origin: readers start their windows at the first
        # packet, so it anchors the window grid on the policy steps.
        writer.add_frame(obs["aps"], 0, int(info["exposure_us"]), DEVICE_ORIGIN_US, latency_us=int(usb_latency[0, -1]))
        prev_speed, prev_heading = info["speed_kmh"] / 3.6, u.inner.vehicle.heading
        for k in tqdm(range(steps), desc=f"collect {sc.name}", unit="step", disable=not progress):
            label = u.expert_action()
            action = noise(label, dt)
            obs, _, terminated, truncated, info = env.step(action)
            t_end = u.t_us
            t_frame = t_end - int(frame_lead[k])
            ev = info["events"]
            lat = usb_latency[k + 1]
            frame_due = True
            for i, (a, b) in enumerate(packet_bounds(ev["t"], t_end, sc.substeps, sub_us)):
                # rows go out in device-time order (by their last stamp): the frame goes before
                # the first packet that ends after it
                if frame_due and b > a and ev["t"][b - 1] > t_frame:
                    writer.add_frame(obs["aps"], t_frame, int(info["exposure_us"]), DEVICE_ORIGIN_US, latency_us=int(lat[-1]))
                    frame_due = False
                writer.add_events(ev[a:b], DEVICE_ORIGIN_US, latency_us=int(lat[i]))
            if frame_due:
                writer.add_frame(obs["aps"], t_frame, int(info["exposure_us"]), DEVICE_ORIGIN_US, latency_us=int(lat[-1]))
            v = u.inner.vehicle
            speed = info["speed_kmh"] / 3.6
            yaw_rate = (v.heading - prev_heading) / dt
            can_speed_kmh = recorded_speed_kmh(info["speed_kmh"], float(speed_dev[k]))
            values = {
                "steering_wheel_angle": info["expert_steering_wheel_deg"],
                "vehicle_speed": can_speed_kmh,
                "engine_speed": engine_speed_rpm(can_speed_kmh),
                "lateral_acceleration": -speed * yaw_rate,  # ISO: + = left
                "longitudinal_acceleration": (speed - prev_speed) / dt,
                "accelerator_pedal_position": 100.0 * max(0.0, (speed - prev_speed) / dt) / 3.0,
                "brake_pedal_status": float(speed < prev_speed - 1e-6),
                "headlamp_status": float(sc.lighting.headlights),
                "ignition_status": 2.0,
                "odometer": info["distance_m"] / 1000.0,
                "fine_odometer_since_restart": info["distance_m"] / 1000.0,
                "transmission_gear_position": 3.0,
                "gear_lever_position": 3.0,
            }
            for j, name in enumerate(SIGNALS):
                writer.add_signal(name, DEVICE_ORIGIN_US + t_end, values.get(name, 0.0), latency_us=int(can_latency[k, j]))
            executed.append(info["steering_wheel_deg"])
            steering.append(info["expert_steering_wheel_deg"])
            road.append(info["road_steering_wheel_deg"])
            prev_speed, prev_heading = speed, v.heading
            if terminated:  # an intervention: back to the lane centre, the recording goes on
                u.recenter()
        t = DEVICE_ORIGIN_US + (np.arange(1, steps + 1) * 1e6 / sc.policy_hz).astype(np.int64)
        writer.add_extra_dataset("executed_steering_wheel_angle", np.stack([t, executed], 1))
        writer.add_extra_dataset("road_steering_wheel_angle", np.stack([t, road], 1))
        summary = writer.close()
    except BaseException:
        writer.abort()
        raise
    finally:
        env.close()
    steering = np.asarray(steering)
    return {**summary, "scenario": sc.name, "seconds": steps / sc.policy_hz, "interventions": u.interventions,
            "steering_deg_min": float(steering.min()), "steering_deg_max": float(steering.max())}


def recorded_simulator_version(path: Path) -> int | None:
    """The SIMULATOR_VERSION a recording was made with (None: not a gefu-sim recording, an
    unreadable file, or one made before versions were recorded)."""
    import h5py

    try:
        with h5py.File(path, "r") as h5:
            value = h5["gefu"].attrs.get("simulator_version") if "gefu" in h5 else None
    except OSError:
        return None
    return None if value is None else int(value)


def recording_name(scenario: str, seed: int, split: str | None = None) -> str:
    """<scenario>_s<seed>.hdf5, or <scenario>_<split>_s<seed>.hdf5 for a whole-split recording."""
    return f"{scenario}_s{seed}.hdf5" if split is None else f"{scenario}_{split}_s{seed}.hdf5"


def collect(scenarios: list[str], minutes: float, out_dir: Path, seed: int = 0, noise_std: float = DART_NOISE_STD,
            progress: bool = True, split: str | None = None) -> list[dict]:
    """One recording per scenario: out_dir/recording_name(scenario, seed, split)."""
    out = []
    for name in scenarios:
        load_scenario(name)  # fail before any work on a bad name
    for name in scenarios:
        path = Path(out_dir) / recording_name(name, seed, split)
        out.append(record_scenario(name, minutes * 60.0, path, seed=seed, noise_std=noise_std, progress=progress, split=split))
    return out
