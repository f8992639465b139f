"""Recording from the simulator: the expert (with DART noise) drives a scenario while the
APS frames, events and vehicle signals go into a DDD17-format raw recording.

Signals are written at the policy rate (20 Hz); `steering_wheel_angle` is the expert's
label for the visited state (its correction, not the noisy executed command, which goes to
/gefu/executed_steering_wheel_angle). Signals the simulator has no model for (fuel, gear,
wipers, GPS…) are written as zeros so that ddd20-utils' export.py finds every column.
Recording lengths are rounded up to whole 128-sample signal chunks (6.4 s at 20 Hz), the
unit the DDD17 recorder writes.
"""

from __future__ import annotations

import dataclasses
import math
from pathlib import Path

import numpy as np
from tqdm import tqdm

from gefu_sim.data.ddd17_format import CHUNK_ROWS, SIGNALS
from gefu_sim.data.writer import RawWriter
from gefu_sim.env.expert import NoiseInjector
from gefu_sim.env.registration import make_env
from gefu_sim.env.scenario import load_scenario

DEVICE_ORIGIN_US = 5_000_000
HOST_EPOCH_US = 1_700_000_000_000_000  # a fixed host clock origin: recordings are reproducible


def record_scenario(scenario, seconds: float, out: Path, seed: int = 0, noise_std: float = 0.15,
                    progress: bool = True) -> dict:
    """Drive `scenario` for about `seconds` (rounded up to whole signal chunks) and write a
    raw recording to `out`. Returns a summary."""
    sc = load_scenario(scenario)
    steps = int(math.ceil(seconds * sc.policy_hz / CHUNK_ROWS)) * CHUNK_ROWS
    sc = dataclasses.replace(sc, episode_s=steps / sc.policy_hz + 1.0)
    env = make_env(sc, return_events=True)
    u = env.unwrapped
    noise = NoiseInjector(noise_std, seed=seed)
    sub_us = round(1e6 / sc.sim_hz)
    extra = {"condition": sc.condition, "scenario": sc.name, "seed": seed, "task": sc.task,
             "noise_std": noise_std, "source": "gefu-sim collect"}
    writer = RawWriter(out, host_origin_us=HOST_EPOCH_US + seed * 10**9, device_origin_us=DEVICE_ORIGIN_US,
                       extra=extra)
    executed, steering = [], []
    try:
        obs, info = env.reset(seed=seed)
        writer.add_frame(obs["aps"], 0, int(info["exposure_us"]), DEVICE_ORIGIN_US)
        prev_speed, prev_heading = info["speed_kmh"] / 3.6, u.inner.vehicle.heading
        dt = 1.0 / sc.policy_hz
        for _ in tqdm(range(steps), desc=f"collect {sc.name}", unit="step", disable=not progress):
            label = u.expert_action()
            action = noise(label, dt)
            obs, _, terminated, truncated, info = env.step(action)
            t_end = u.t_us
            ev = info["events"]
            # one polarity packet per simulator sub-step (10 ms), as the camera streams them
            bounds = np.searchsorted(ev["t"], np.arange(t_end - (sc.substeps - 1) * sub_us, t_end + 1, sub_us),
                                     side="right")
            for a, b in zip(np.concatenate([[0], bounds[:-1]]), bounds):
                writer.add_events(ev[a:b], DEVICE_ORIGIN_US)
            writer.add_frame(obs["aps"], t_end, int(info["exposure_us"]), DEVICE_ORIGIN_US)
            v = u.inner.vehicle
            speed = info["speed_kmh"] / 3.6
            yaw_rate = (v.heading - prev_heading) / dt
            values = {
                "steering_wheel_angle": info["expert_steering_wheel_deg"],
                "vehicle_speed": info["speed_kmh"],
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
            for name in SIGNALS:
                writer.add_signal(name, DEVICE_ORIGIN_US + t_end, values.get(name, 0.0))
            executed.append(info["steering_wheel_deg"])
            steering.append(info["expert_steering_wheel_deg"])
            prev_speed, prev_heading = speed, v.heading
            if terminated:  # an intervention: back to the lane centre, the recording goes on
                u.recenter()
        t = DEVICE_ORIGIN_US + (np.arange(1, steps + 1) * 1e6 / sc.policy_hz).astype(np.int64)
        writer.add_extra_dataset("executed_steering_wheel_angle", np.stack([t, executed], 1))
        summary = writer.close()
    except BaseException:
        writer.abort()
        raise
    finally:
        env.close()
    steering = np.asarray(steering)
    return {**summary, "scenario": sc.name, "seconds": steps / sc.policy_hz, "interventions": u.interventions,
            "steering_deg_min": float(steering.min()), "steering_deg_max": float(steering.max())}


def collect(scenarios: list[str], minutes: float, out_dir: Path, seed: int = 0, noise_std: float = 0.15,
            progress: bool = True) -> list[dict]:
    """One recording per scenario: out_dir/<scenario>_s<seed>.hdf5."""
    out = []
    for name in scenarios:
        load_scenario(name)  # fail before any work on a bad name
    for name in scenarios:
        path = Path(out_dir) / f"{name}_s{seed}.hdf5"
        out.append(record_scenario(name, minutes * 60.0, path, seed=seed, noise_std=noise_std, progress=progress))
    return out
