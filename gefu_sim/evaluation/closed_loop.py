"""The closed-loop runner (`gefu-sim evaluate`): a policy steers the car in every scenario,
episodes vectorised over AsyncVectorEnv with batched inference, NVIDIA-style interventions;
per-episode and aggregated lane-keeping metrics, tables and a rollout video per scenario."""

from __future__ import annotations

import json
import math
import os
from collections import defaultdict
from functools import partial
from pathlib import Path

import cv2
import gymnasium as gym
import numpy as np
from tqdm import tqdm

from gefu_sim.atomic import atomic_write_text
from gefu_sim.conventions import EVALUATION_SEED
from gefu_sim.env.driving import STEERING_RANGE_RAD
from gefu_sim.env.registration import make_env
from gefu_sim.env.scenario import Scenario, load_scenario
from gefu_sim.evaluation.closed_loop_metrics import aggregate, episode_metrics
from gefu_sim.media import colour_events, gray_to_rgb, hstack_panels, label, write_video
from gefu_sim.policies.base import EnvControl, Policy

DEFAULT_SCENARIOS = ("day", "dusk", "night", "tunnel", "glare", "fog", "stop_and_go", "fast")
# highway-env's own tracks: tighter curves (radii down to 15 m) and no training data from them,
# so they test what the country-road conditions cannot — transfer.
TRACK_SCENARIOS = ("racetrack", "lane_keeping")
INTERVENTION_OFFSET_M = 1.0
VIDEO_SECONDS = 10.0  # rollout videos: the first 10 s of the first episode, at half resolution
VIDEO_SCALE = 0.5
HEADLINE = ("autonomy_pct", "mean_abs_offset_m", "in_lane_pct", "offroad_rate", "completion_pct")


def _steering_gauge(panel: np.ndarray, predicted_deg: float, expert_deg: float) -> np.ndarray:
    """Draw the commanded (green) and the expert's (yellow) steering-wheel angles as needles."""
    h = panel.shape[0]
    centre, radius = (60, h - 12), 45
    cv2.ellipse(panel, centre, (radius, radius), 0, 180, 360, (200, 200, 200), 1, cv2.LINE_AA)
    for deg, colour in ((expert_deg, (255, 220, 0)), (predicted_deg, (0, 255, 0))):
        a = math.radians(np.clip(deg, -180, 180) / 2)  # ±180° of wheel over the half circle; + = left
        tip = (int(centre[0] - radius * math.sin(a)), int(centre[1] - radius * math.cos(a)))
        cv2.line(panel, centre, tip, colour, 2, cv2.LINE_AA)
    cv2.putText(panel, f"policy {predicted_deg:+.0f} deg", (112, h - 28), cv2.FONT_HERSHEY_SIMPLEX, 0.4, (0, 255, 0), 1,
                cv2.LINE_AA)
    cv2.putText(panel, f"expert {expert_deg:+.0f} deg", (112, h - 12), cv2.FONT_HERSHEY_SIMPLEX, 0.4, (255, 220, 0), 1,
                cv2.LINE_AA)
    return panel


def video_panel(aps, dvs, topdown, scenario: str, policy: str, predicted_deg: float, expert_deg: float) -> np.ndarray:
    left = _steering_gauge(label(gray_to_rgb(aps), f"APS {scenario} - {policy}"), predicted_deg, expert_deg)
    return hstack_panels([left, label(colour_events(dvs), "DVS ON blue / OFF red"),
                          label(np.ascontiguousarray(topdown), "top-down")], aps.shape[0])


def env_control(sc: Scenario) -> EnvControl:
    return EnvControl(sc.steering_ratio, STEERING_RANGE_RAD[sc.task], step_ms=1000.0 / sc.policy_hz,
                      sensor_hw=(sc.camera.height, sc.camera.width))


def run_scenario(policy: Policy, scenario: str, episodes: int, seed: int, seconds: float | None, n_envs: int,
                 video: Path | None, bar: tqdm | None = None) -> list[dict]:
    sc = load_scenario(scenario)
    length_s = seconds or sc.episode_s
    n = max(1, min(n_envs, episodes))
    if n > 1:
        # The env processes keep the cores busy; inference with several torch threads beside them
        # oversubscribes the CPU, so the policy gets what the envs leave (at least one thread).
        import torch

        torch.set_num_threads(max(1, (os.cpu_count() or 1) - n + 1))
    fns = [partial(make_env, sc, intervention_offset_m=INTERVENTION_OFFSET_M, episode_s=length_s) for _ in range(n)]
    envs = gym.vector.AsyncVectorEnv(fns) if n > 1 else gym.vector.SyncVectorEnv(fns)
    control = env_control(sc)
    steps = math.ceil(length_s * sc.policy_hz)
    results = []
    try:
        for first in range(0, episodes, n):
            obs, infos = envs.reset(seed=[seed + first + i for i in range(n)])
            policy.reset(control, n)
            traj = [defaultdict(list) for _ in range(n)]
            frames = [] if (video is not None and first == 0) else None
            for _ in range(steps):
                actions = policy.act(obs, infos)
                expert_deg = np.asarray(infos["expert_steering_wheel_deg"], float)  # for the state acted on
                obs, _, _, _, infos = envs.step(actions)
                for i in range(n):
                    t = traj[i]
                    t["offset_m"].append(infos["lateral_offset_m"][i])
                    t["lane_width_m"].append(infos["lane_width_m"][i])
                    t["distance_m"].append(infos["distance_m"][i])
                    t["intervention"].append(bool(infos["intervention"][i]))
                    t["departure"].append(infos["departure"][i] or "")
                    t["wheel_deg"].append(policy.predicted_wheel_deg[i])
                    t["expert_wheel_deg"].append(expert_deg[i])
                if frames is not None and len(frames) < VIDEO_SECONDS * sc.policy_hz:
                    top = envs.call("topdown_image")[0]
                    panel = video_panel(obs["aps"][0], obs["dvs"][0], top, sc.name, policy.name,
                                        float(policy.predicted_wheel_deg[0]), float(expert_deg[0]))
                    frames.append(cv2.resize(panel, None, fx=VIDEO_SCALE, fy=VIDEO_SCALE, interpolation=cv2.INTER_AREA))
                if bar is not None:
                    bar.update(min(n, episodes - first))
            for i in range(min(n, episodes - first)):
                m = episode_metrics({k: np.asarray(v) for k, v in traj[i].items()}, 1.0 / sc.policy_hz)
                results.append({"scenario": sc.name, "episode": first + i, "seed": seed + first + i, **m})
            if frames:
                write_video(video, frames, fps=sc.policy_hz)
    finally:
        envs.close()
    return results


def evaluate_closed_loop(policy: Policy, scenarios=DEFAULT_SCENARIOS, episodes: int = 2, seed: int = EVALUATION_SEED,
                         seconds: float | None = 15.0, n_envs: int = 2, out_dir: Path | None = Path("results/closed_loop"),
                         videos: bool = True, progress: bool = True, fingerprint: str | None = None) -> dict:
    scenarios = list(scenarios)
    for name in scenarios:  # fail on a bad name, or inputs the policy cannot take, before any work
        policy.check(env_control(load_scenario(name)))
    total = sum(episodes * math.ceil((seconds or load_scenario(s).episode_s) * load_scenario(s).policy_hz) for s in scenarios)
    bar = tqdm(total=total, desc=f"evaluate {policy.name}", unit="step", disable=not progress)
    per_episode, summary = [], {}
    for name in scenarios:
        video = out_dir / "videos" / f"{policy.name}_{name}.mp4" if (videos and out_dir is not None) else None
        rows = run_scenario(policy, name, episodes, seed, seconds, n_envs, video, bar)
        per_episode += rows
        summary[name] = aggregate([{k: v for k, v in r.items() if k not in ("scenario", "episode", "seed")} for r in rows])
    bar.close()
    result = {"policy": policy.name, "fingerprint": fingerprint, "episodes": episodes, "seed": seed, "seconds": seconds,
              "intervention_offset_m": INTERVENTION_OFFSET_M,
              "scenarios": {s: {k: v["mean"] for k, v in m.items()} for s, m in summary.items()},
              "intervals": summary, "per_episode": per_episode}
    if out_dir is not None:
        write_reports(result, out_dir)
    return result


def format_table(result: dict) -> str:
    cols = [("autonomy_pct", "autonomy %"), ("mean_abs_offset_m", "mean abs offset m"), ("rms_offset_m", "RMS off m"),
            ("sdlp_m", "SDLP m"), ("in_lane_pct", "in lane %"), ("lane_departures_per_km", "departures/km"),
            ("offroad_rate", "off-road"), ("crash_rate", "crash"), ("completion_pct", "completion %"),
            ("survival_s", "survival s"), ("steering_smoothness_deg_per_s", "steering rate deg/s"),
            ("expert_rmse_deg", "vs expert RMSE deg"), ("expert_direction_acc", "vs expert dir.")]
    lines = [f"| scenario | {' | '.join(c[1] for c in cols)} |", "|---" * (len(cols) + 1) + "|"]
    for s, m in result["intervals"].items():
        cells = []
        for key, _ in cols:
            v = m[key]
            half = (v["hi"] - v["lo"]) / 2 if np.isfinite(v["lo"]) else float("nan")
            cells.append(f"{v['mean']:.2f}" + (f" ± {half:.2f}" if np.isfinite(half) else ""))
        lines.append(f"| {s} | {' | '.join(cells)} |")
    return "\n".join(lines)


def write_reports(result: dict, out_dir: Path) -> None:
    name = result["policy"]
    rows = result["per_episode"]
    keys = list(rows[0].keys())
    atomic_write_text(out_dir / f"{name}.csv", ",".join(keys) + "\n" + "\n".join(
        ",".join(f"{r[k]:.6g}" if isinstance(r[k], float) else str(r[k]) for k in keys) for r in rows) + "\n")
    atomic_write_text(out_dir / f"{name}.json", json.dumps(result, indent=1, default=float))
    md = (f"# Closed loop: {name}\n\n{result['episodes']} episodes of {result['seconds']} s per scenario, seeds from "
          f"{result['seed']}; interventions at |offset| > {result['intervention_offset_m']} m (re-centred, episode goes "
          f"on); ± = half-width of the 95 % t-interval over episodes.\n\n{format_table(result)}\n")
    atomic_write_text(out_dir / f"{name}.md", md)
