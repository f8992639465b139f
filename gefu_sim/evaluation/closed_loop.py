"""The closed-loop runner (`gefu-sim evaluate`): a policy steers the car in every scenario.

The work is the list of (scenario, seed) episodes; `--shard I/N` keeps a deterministic slice
of it. Episodes already in the per-episode store (same policy fingerprint and settings) are
skipped, the rest are driven by `rollout` on an env pool that serves the whole run (or on Ray
actors, `backend="ray"`), and every finished episode is appended to the store at once. The
tables, the JSON summary and `compare` are then computed from the store: an interrupted run
loses only the episodes that were still running, and shards merge by concatenating stores.
"""

from __future__ import annotations

import json
import sys
from collections.abc import Collection
from pathlib import Path

import numpy as np
from threadpoolctl import threadpool_limits
from tqdm import tqdm

from gefu_sim.atomic import atomic_write_text
from gefu_sim.config import ConfigError
from gefu_sim.conventions import DEFAULT_ENVS, EVALUATION_SEED
from gefu_sim.env.scenario import load_scenario
from gefu_sim.evaluation.closed_loop_metrics import aggregate
from gefu_sim.evaluation.pool import EnvPool, inference_threads
from gefu_sim.evaluation.rollout import INTERVENTION_OFFSET_M, env_control, episode_steps, rollout_jobs
from gefu_sim.evaluation.store import EpisodeKey, EpisodeStore, settings_fingerprint, store_path
from gefu_sim.media import write_video
from gefu_sim.policies.base import Policy

# The conditions and tracks a study drives are named in its definition (studies/*.toml,
# gefu_sim/study.py); these are the quick study's conditions and the full study's tracks, for
# callers without one (benchmarks, tests); tests/test_study.py checks that they agree. The tracks
# are highway-env's own: tighter curves (radii down to 15 m) and no training data from them, so
# they test transfer.
DEFAULT_SCENARIOS = ("day", "dusk", "night", "tunnel", "glare", "fog", "stop_and_go", "fast")
TRACK_SCENARIOS = ("racetrack", "lane_keeping")
KEY_FIELDS = ("policy", "policy_fp", "scenario", "seed", "seconds", "settings_fp", "episode", "training_seed")


def episode_settings(scenarios) -> dict[str, str]:
    """{scenario name: the settings fingerprint its episodes are stored under} (the scenario's
    content, the intervention rule, the rollout's and simulator's versions), for scenarios given
    by name, file or Scenario: what a stored result must match to be today's experiment."""
    out = {}
    for given in scenarios:
        sc = load_scenario(given)
        out[sc.name] = settings_fingerprint(sc, INTERVENTION_OFFSET_M)
    return out


def work_list(scenarios, episodes: int, seed: int, shard: tuple[int, int] = (1, 1)) -> list[tuple[str, int]]:
    """The (scenario, seed) episodes of a run, scenario-major; shard (I, N) keeps every N-th
    from the I-th, so N shards partition the list whatever N is."""
    items = [(name, seed + e) for name in scenarios for e in range(episodes)]
    i, n = shard
    return [item for k, item in enumerate(items) if k % n == i - 1]


def evaluate_closed_loop(policy: Policy, scenarios=DEFAULT_SCENARIOS, episodes: int = 2, seed: int = EVALUATION_SEED,
                         seconds: float | None = 15.0, n_envs: int = DEFAULT_ENVS,
                         out_dir: Path | None = Path("results/closed_loop"),
                         videos: bool | Collection[str] = True, progress: bool = True, policy_fp: str | None = None,
                         shard: tuple[int, int] = (1, 1), pool: EnvPool | None = None, backend: str = "local",
                         ray_address: str | None = None) -> dict:
    """Drive `episodes` episodes (seeds seed, seed+1, …) per scenario and summarise them.

    videos: film each scenario's first episode (True), none (False), or those of the scenarios
    named. out_dir None keeps everything in memory (no store, no files). policy_fp identifies the
    policy in the store (default: its name, enough for weightless policies). pool: an env pool
    to reuse (default: one made here and closed at the end). Returns the summary dict that
    `<out_dir>/<policy>.json` holds.
    """
    scs = {}  # by the scenario's own name: rows, the store and the tables use it, paths or not
    for given in scenarios:  # a bad name, or inputs the policy cannot take, fail before any work
        sc = load_scenario(given)
        if sc.name in scs:
            raise ConfigError(f"two scenarios are named {sc.name!r} ({given}); rename one (its `name` key)")
        policy.check(env_control(sc))
        scs[sc.name] = sc
    scenarios = list(scs)
    policy_fp = policy_fp or policy.name
    settings = episode_settings(scs.values())

    def key(item) -> EpisodeKey:
        return EpisodeKey(policy_fp, item[0], item[1], seconds, settings[item[0]])

    store = EpisodeStore(store_path(out_dir, policy.name)) if out_dir is not None else None
    rows: dict[EpisodeKey, dict] = store.rows if store is not None else {}  # the store's, or in memory
    todo = [item for item in work_list(scenarios, episodes, seed, shard) if store is None or key(item) not in store]
    total = sum(episode_steps(scs[name], seconds) for name, _ in todo)
    bar = tqdm(total=total, desc=f"evaluate {policy.name}", unit="step", disable=not progress or not todo)

    def keep(row: dict) -> None:
        row = {"policy": policy.name, "policy_fp": policy_fp, "seconds": seconds,
               "settings_fp": settings[row["scenario"]], "episode": row["seed"] - seed, **row}
        if policy.training_seed is not None:  # rows of a model's seeds pair by it (gefu_sim/evaluation/claims.py)
            row["training_seed"] = policy.training_seed
        if store is not None:
            store.append(row)  # also adds it to store.rows
        else:
            rows[EpisodeKey.of(row)] = row

    if todo and backend == "ray":
        from gefu_sim.evaluation.ray_backend import run_on_ray

        for row in run_on_ray(policy, scs, todo, seconds, n_envs, ray_address, on_step=bar.update):
            keep(row)
    elif todo:
        filmed = {name for name in scenarios if videos is True or (videos and name in videos)}
        _run_local(policy, scs, todo, seed, seconds, n_envs, pool, out_dir, filmed, keep, bar)
    bar.close()
    per_episode = [_flat(rows[key(item)]) for item in work_list(scenarios, episodes, seed) if key(item) in rows]
    summary = {}
    for name in scenarios:
        mine = [{k: v for k, v in r.items() if k not in KEY_FIELDS} for r in per_episode if r["scenario"] == name]
        if mine:
            summary[name] = aggregate(mine)
    result = {"policy": policy.name, "policy_fp": policy_fp, "episodes": episodes, "seed": seed, "seconds": seconds,
              "intervention_offset_m": INTERVENTION_OFFSET_M, "settings_fp": settings,
              "episodes_requested": episodes * len(scenarios), "episodes_stored": len(per_episode),
              "episodes_run": len(todo),
              "scenarios": {s: {k: v["mean"] for k, v in m.items()} for s, m in summary.items()},
              "intervals": summary, "per_episode": per_episode}
    if out_dir is not None and per_episode:
        write_reports(result, out_dir)
    return result


def _flat(row: dict) -> dict:
    keys = ("scenario", "episode", "seed", "training_seed")
    return {k: row[k] for k in keys if k in row} | {k: v for k, v in row.items() if k not in KEY_FIELDS}


def _run_local(policy: Policy, scs: dict, todo: list, seed: int, seconds, n_envs: int, pool: EnvPool | None,
               video_dir: Path | None, filmed: set[str], keep, bar) -> None:
    """Drive the remaining episodes on an env pool, every scenario's in one job list: a round
    of the pool's envs mixes scenarios, so the policy acts on batches of half the pool."""
    own = pool is None
    pool = pool or EnvPool(min(n_envs, len(todo)), intervention_offset_m=INTERVENTION_OFFSET_M)
    torch = sys.modules.get("torch")  # loaded by a learned policy; the expert never imports it
    threads = torch.get_num_threads() if torch else None

    def size_threads(m: int) -> None:  # inference beside a round's busy env processes gets the cores they leave
        if torch:
            torch.set_num_threads(inference_threads(m, pool.workers))

    # numpy's BLAS threads spin between calls: beside the env processes they only steal cores.
    blas = threadpool_limits(1, user_api="blas")
    # a filmed scenario's first episode, if it is among the remaining ones
    films = {(name, s): [] for name, s in todo if s == seed and name in filmed} if video_dir is not None else {}
    try:
        for row in rollout_jobs(policy, [(scs[name], s) for name, s in todo], seconds, pool, films, bar.update,
                                size_threads):
            keep(row)
            frames = films.pop((row["scenario"], row["seed"]), None)
            if frames:
                write_video(video_dir / "videos" / f"{policy.name}_{row['scenario']}.mp4", frames,
                            fps=scs[row["scenario"]].policy_hz)
    finally:
        blas.restore_original_limits()
        if torch:
            torch.set_num_threads(threads)  # the caller's setting, back
        if own:
            pool.close()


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
          f"on); ± = half-width of the 95 % t-interval over episodes. Computed from the per-episode store "
          f"(`store/{name}.jsonl`): {result['episodes_stored']} of {result['episodes_requested']} episodes."
          f"\n\n{format_table(result)}\n")
    atomic_write_text(out_dir / f"{name}.md", md)
