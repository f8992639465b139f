"""`gefu-sim reproduce`: the whole GEFU study in simulation, each stage cached.

Stages: sim recordings → cache → train APS, DVS, CMB, DBL, Maqueda, PilotNet → SB3 baselines →
open-loop evaluation on the cache's test split → closed-loop evaluation of every policy over
all conditions → comparison → results/README.md. Recordings are cached by file, the cache by
the fingerprint of its sources and protocol, checkpoints by the data fingerprint and profile
in their metadata, evaluations by the fingerprint of the policies and settings, so a rerun
redoes only what changed and an interrupted run resumes where it stopped.
"""

from __future__ import annotations

import csv
import json
import os
import platform
import time
from pathlib import Path

import numpy as np

from gefu_sim.data.cache import Cache
from gefu_sim.data.protocol import SLOW, TEST
from gefu_sim.conventions import EVALUATION_SEED
from gefu_sim.evaluation.closed_loop import DEFAULT_SCENARIOS, evaluate_closed_loop
from gefu_sim.models.checkpoint import git_commit, read_meta
from gefu_sim.models.profiles import get_profile
from gefu_sim.pipeline import REPO_ROOT, closed_loop_fingerprint, policy_fingerprint, sim_cache, sim_cache_is_current
from gefu_sim.policies.base import make_policy
from gefu_sim.policies.specs import load_policy_spec

RESULTS = REPO_ROOT / "results"
GEFU_POLICIES = ("aps", "dvs", "cmb", "dbl", "maqueda", "pilotnet")
OTHER_POLICIES = ("expert", "straight", "sb3_ppo_state", "sb3_ppo_dvs")
EPISODES, SECONDS, SEED = 2, 15.0, EVALUATION_SEED


def _log(msg: str) -> None:
    print(f"[reproduce {time.strftime('%H:%M:%S')}] {msg}", flush=True)


class StageClock:
    """Wall time of every stage that did work, kept in results/timings.json across runs, so
    a rerun that finds most stages current still reports what the whole study cost."""

    def __init__(self, path: Path, profile_name: str) -> None:
        self.path = path
        old = json.loads(path.read_text()) if path.exists() else {}
        self.stages: dict[str, float] = old.get("stages", {}) if old.get("profile") == profile_name else {}
        self.profile_name = profile_name

    def record(self, stage: str, seconds: float) -> None:
        self.stages[stage] = round(seconds, 1)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        tmp = self.path.with_name(f".{self.path.name}.partial")
        tmp.write_text(json.dumps({"profile": self.profile_name, "machine": machine_line(), "stages": self.stages},
                                  indent=1))
        os.replace(tmp, self.path)

    def run(self, stage: str, fn, *args, **kwargs):
        t0 = time.perf_counter()
        out = fn(*args, **kwargs)
        self.record(stage, time.perf_counter() - t0)
        return out

    def total_s(self, prefix: str = "") -> float:
        return sum(v for k, v in self.stages.items() if k.startswith(prefix))


def machine_line() -> str:
    return f"{platform.machine()}, {os.cpu_count()} cores, Python {platform.python_version()}"


def _checkpoint_current(path: Path, cache: Cache, profile) -> bool:
    if not path.exists():
        return False
    meta = read_meta(path)
    return meta.get("data_fingerprint") == cache.fingerprint and meta.get("profile") == profile.to_dict()


def train_stage(profile_name: str, cache_path: Path, clock: StageClock) -> None:
    from gefu_sim.models.train import train_policy
    from gefu_sim.policies.sb3_train import train_baseline

    cache, profile = Cache(cache_path), get_profile(profile_name)
    for name in GEFU_POLICIES:
        spec = load_policy_spec(name)
        path = spec.checkpoint_path(profile_name)
        if _checkpoint_current(path, cache, profile):
            _log(f"train {name}: up to date ({path.name})")
            continue
        _log(f"train {name} ({profile_name})")
        clock.run(f"train {name}", train_policy, spec, cache_path, profile, path)
    for name in ("sb3_ppo_state", "sb3_ppo_dvs"):
        spec = load_policy_spec(name)
        path = spec.checkpoint_path()
        if path.exists():
            _log(f"baseline {name}: up to date")
            continue
        _log(f"baseline {name}")
        clock.run(f"train {name}", train_baseline, spec.obs, path, curve_dir=RESULTS / "closed_loop")


def open_loop_stage(profile_name: str, cache_path: Path, clock: StageClock) -> Path:
    from gefu_sim.evaluation.open_loop import evaluate_offline

    out = RESULTS / "open_loop" / cache_path.stem
    stamp = {n: policy_fingerprint(load_policy_spec(n), profile_name) for n in GEFU_POLICIES}
    stamp_path = out / "stamp.json"
    if stamp_path.exists() and json.loads(stamp_path.read_text()) == stamp:
        _log("open loop: up to date")
        return out
    _log("open loop: " + ", ".join(GEFU_POLICIES))
    clock.run("open loop", evaluate_offline, [load_policy_spec(n) for n in GEFU_POLICIES], cache_path,
              RESULTS / "open_loop", profile=profile_name)
    stamp_path.write_text(json.dumps(stamp))
    return out


def closed_loop_stage(profile_name: str, clock: StageClock) -> dict[str, dict]:
    out_dir = RESULTS / "closed_loop"
    results = {}
    for name in GEFU_POLICIES + OTHER_POLICIES:
        spec = load_policy_spec(name)
        fp = closed_loop_fingerprint(policy_fingerprint(spec, profile_name), DEFAULT_SCENARIOS, EPISODES, SECONDS, SEED)
        path = out_dir / f"{name}.json"
        if path.exists() and json.loads(path.read_text()).get("fingerprint") == fp:
            _log(f"closed loop {name}: up to date")
        else:
            _log(f"closed loop {name}")
            clock.run(f"closed loop {name}", evaluate_closed_loop, make_policy(spec, profile_name), DEFAULT_SCENARIOS,
                      EPISODES, SEED, SECONDS, out_dir=out_dir, fingerprint=fp)
        results[name] = json.loads(path.read_text())
    return results


def spearman(a: np.ndarray, b: np.ndarray) -> float:
    """Spearman rank correlation (average ranks for ties)."""
    def ranks(x):
        order = np.argsort(x, kind="stable")
        r = np.empty(len(x))
        r[order] = np.arange(len(x))
        for v in np.unique(x):
            r[x == v] = r[x == v].mean()
        return r
    ra, rb = ranks(np.asarray(a, float)), ranks(np.asarray(b, float))
    if ra.std() == 0 or rb.std() == 0:
        return float("nan")  # undefined without variation
    return float(np.corrcoef(ra, rb)[0, 1])


def _rho(value: float) -> str:
    return "undefined (one side does not vary)" if not np.isfinite(value) else f"{value:+.2f}"


def _open_loop_rows(out: Path) -> dict[tuple[str, str], dict]:
    with open(out / "metrics.csv") as fh:
        return {(r["policy"], r["condition"]): r for r in csv.DictReader(fh)}


def _cl(results, policy, scenario, key):
    return results[policy]["intervals"][scenario][key]


def _versus(results, a, b, scenario, key="autonomy_pct", higher_better=True) -> str:
    ma, mb = _cl(results, a, scenario, key), _cl(results, b, scenario, key)
    overlap = not (ma["lo"] > mb["hi"] or mb["lo"] > ma["hi"]) if np.isfinite(ma["lo"]) and np.isfinite(mb["lo"]) else True
    better = (ma["mean"] > mb["mean"]) == higher_better
    if ma["mean"] == mb["mean"]:
        verdict = "equal"
    elif overlap:
        verdict = f"{'ahead' if better else 'behind'}, but the 95 % intervals overlap"
    else:
        verdict = "better" if better else "worse"
    return (f"{a.upper()} {ma['mean']:.2f} [{ma['lo']:.2f}, {ma['hi']:.2f}] vs {b.upper()} {mb['mean']:.2f} "
            f"[{mb['lo']:.2f}, {mb['hi']:.2f}]: {verdict}")


def _both(results, a, b, scenario) -> str:
    return (f"autonomy % {_versus(results, a, b, scenario)}; mean abs offset (m) "
            f"{_versus(results, a, b, scenario, 'mean_abs_offset_m', higher_better=False)}")


def _slow_share(cache: Cache, condition: str) -> float:
    """Percent of a condition's test samples left out of the scores as too slow."""
    cond = cache.conditions.index(condition) if condition in cache.conditions else -1
    test = (cache.condition == cond) & np.isin(cache.split, (TEST, SLOW))
    return 100.0 * float(np.mean(cache.split[test] == SLOW)) if test.any() else float("nan")


def write_report(profile_name: str, cache_path: Path, open_dir: Path, results: dict, seconds_taken: float,
                 command: str, clock: StageClock, results_dir: Path = RESULTS) -> Path:
    """results/README.md from the stages' outputs: open_dir holds metrics.csv and table_ii.md,
    results_dir/closed_loop/compare.md the comparison; results maps policy → closed-loop json."""
    ol = _open_loop_rows(open_dir)
    cache = Cache(cache_path)
    lines = [f"# gefu-sim reproduce — {profile_name} profile", "",
             f"Command: `{command}`  ", f"Git commit: `{git_commit()}`  ",
             f"Machine: {machine_line()}  ",
             f"Compute time of the study: {clock.total_s() / 60:.0f} min — data {clock.total_s('data') / 60:.0f}, "
             f"training {clock.total_s('train') / 60:.0f}, open loop {clock.total_s('open loop') / 60:.0f}, closed loop "
             f"{clock.total_s('closed loop') / 60:.0f} (each stage timed when it ran; `timings.json`). This invocation: "
             f"{seconds_taken / 60:.1f} min.", "",
             "Every number below was produced by the code in this repository on gefu-sim's own simulated data "
             f"(cache `{cache_path.name}`, {len(cache)} samples of {cache.protocol.window_ms:g} ms from "
             f"{len(cache.sources)} one-minute recordings, one per condition). The paper's numbers are from real DDD17 "
             "driving and are quoted only for orientation.", ""]
    lines += ["## Open loop (Table II analogue, test split)", "", (open_dir / "table_ii.md").read_text().split("\n", 2)[2],
              "", "Per condition, RMSE in degrees:", "",
              "| policy | " + " | ".join(cache.conditions) + " |", "|---|" + "---|" * len(cache.conditions)]
    for p in GEFU_POLICIES:
        lines.append(f"| {p} | " + " | ".join(f"{float(ol[(p, c)]['rmse_deg']):.1f}" if (p, c) in ol else "" for c in cache.conditions) + " |")
    lines += ["", f"![Fig. 2](open_loop/{open_dir.name}/fig2_sequence.png)",
              f"![Fig. 3](open_loop/{open_dir.name}/fig3_wrong_direction.png)", ""]
    lines += ["## Closed loop", "", (results_dir / "closed_loop" / "compare.md").read_text().split("\n", 3)[3],
              "", "![comparison](closed_loop/compare.png)", ""]
    lines += ["## The paper's questions, answered from these numbers", ""]
    easy = [sc for sc in DEFAULT_SCENARIOS if "straight" in results
            and _cl(results, "straight", sc, "autonomy_pct")["mean"] >= 99]
    if easy:
        lines.append(f"- Caveat first: in {', '.join(easy)} even the straight (zero-steering) policy keeps 100 % autonomy "
                     f"over these {SECONDS:g} s episodes (those roads' first stretch is nearly straight), so there autonomy cannot "
                     "separate the models; the mean offset still can.")
    for sc in ("night", "glare", "tunnel"):
        lines.append(f"- **Fusion vs APS, {sc}**: " + " — ".join(f"{_both(results, f, 'aps', sc)}" for f in ("cmb", "dbl"))
                     + ". Open-loop RMSE (deg): " + ", ".join(
                         f"{p.upper()} {float(ol[(p, sc)]['rmse_deg']):.1f}" for p in ("aps", "cmb", "dbl") if (p, sc) in ol) + ".")
    lines.append("- **Fusion vs DVS, stop_and_go**: " + " — ".join(_both(results, f, "dvs", "stop_and_go")
                                                                    for f in ("cmb", "dbl")) + ". Open-loop RMSE (deg): "
                 + ", ".join(f"{p.upper()} {float(ol[(p, 'stop_and_go')]['rmse_deg']):.1f}" for p in ("dvs", "cmb", "dbl")
                             if (p, "stop_and_go") in ol) + ".")
    r_cmb, r_dbl = float(ol[("cmb", "all")]["rmse_deg"]), float(ol[("dbl", "all")]["rmse_deg"])
    a_cmb = np.mean([_cl(results, "cmb", s, "autonomy_pct")["mean"] for s in DEFAULT_SCENARIOS])
    a_dbl = np.mean([_cl(results, "dbl", s, "autonomy_pct")["mean"] for s in DEFAULT_SCENARIOS])
    lines.append(f"- **CMB ≥ DBL?** Open loop: RMSE {r_cmb:.2f}° (CMB) vs {r_dbl:.2f}° (DBL) — "
                 f"{'holds' if r_cmb <= r_dbl else 'does not hold'} here. Closed loop, autonomy averaged over the "
                 f"conditions: {a_cmb:.1f} % vs {a_dbl:.1f} % — {'holds' if a_cmb >= a_dbl else 'does not hold'}.")
    xs, ys, zs = [], [], []
    for p in GEFU_POLICIES:
        for sc in DEFAULT_SCENARIOS:
            if (p, sc) in ol:
                xs.append(float(ol[(p, sc)]["rmse_deg"]))
                ys.append(_cl(results, p, sc, "mean_abs_offset_m")["mean"])
                zs.append(_cl(results, p, sc, "autonomy_pct")["mean"])
    rho_off, rho_aut = spearman(np.array(xs), np.array(ys)), spearman(np.array(xs), np.array(zs))
    lines.append(f"- **Does open-loop RMSE predict closed-loop driving?** Over {len(xs)} (model, condition) pairs, "
                 f"Spearman ρ between open-loop RMSE and closed-loop mean abs offset is {_rho(rho_off)}, and between "
                 f"open-loop RMSE and autonomy {_rho(rho_aut)} (a perfect predictor would give +1 and −1; Codevilla et al. "
                 "2018 found offline metrics only weakly predictive of driving quality).")
    order_ours = sorted(("aps", "dvs", "cmb", "dbl"), key=lambda p: float(ol[(p, "all")]["rmse_deg"]))
    lines += ["", "## Where we differ from the paper", "",
              f"- Open-loop ranking here (best first, by RMSE): {', '.join(p.upper() for p in order_ours)}; the paper's "
              "on DDD17: CMB, DVS, DBL, APS.",
              f"- Our errors are measured on steering-wheel angles of a simulated expert with DART noise (labels span "
              f"{cache.steering_deg.min():.0f}° to {cache.steering_deg.max():.0f}°), from {len(cache.sources)} minutes "
              "of data trained with the quick profile (ResNet18 at 64×64, 8 epochs at most) — the paper trains ResNet50 "
              "at 200×200 on 12 h of real driving for 100 epochs. Small data and small inputs cap what any model learns, "
              "and the renderer's scenes are simpler than real roads (box scenery, no weather texture).",
              "- The closed loop measures what the paper cannot: errors compound, and a model whose open-loop error is "
              "dominated by the expert's noisy corrections may still drive, or fail, differently.",
              f"- As in Maqueda et al.'s code, training keeps samples at ≥ {cache.protocol.train_min_speed_kmh:g} km/h "
              f"and the scores count test samples at ≥ {cache.protocol.test_min_speed_kmh:g} km/h; here that leaves out "
              f"{_slow_share(cache, 'stop_and_go'):.0f} % of stop_and_go's test samples (the stops) and at most "
              f"{max(_slow_share(cache, c) for c in cache.conditions if c != 'stop_and_go'):.0f} % of any other "
              "condition's. In the closed loop every step counts, stops included.",
              f"- Closed-loop episodes use seeds from {SEED} on: roads, traffic and noise that the recordings "
              "(seed 0) never showed the models.", "",
              "## Index", "",
              f"- Open-loop tables and figures: `results/open_loop/{open_dir.name}/` (metrics.csv, table_ii.md, "
              "predictions_*.csv, fig2_sequence.png, fig3_wrong_direction.png)",
              "- Closed-loop tables: `results/closed_loop/<policy>.{csv,json,md}`, `compare.md`, `compare.png`; "
              "SB3 training curves `sb3_ppo_*_curve.{csv,png}`",
              "- Rollout videos: `results/closed_loop/videos/<policy>_<scenario>.mp4`",
              "- Benchmarks: `results/bench/*.json`", ""]
    path = results_dir / "README.md"
    tmp = path.with_name(".README.md.partial")
    tmp.write_text("\n".join(lines))
    os.replace(tmp, path)
    return path


def reproduce(profile_name: str = "quick", command: str = "gefu-sim reproduce --profile quick") -> Path:
    from gefu_sim.evaluation.compare import compare

    t0 = time.perf_counter()
    clock = StageClock(RESULTS / "timings.json", profile_name)
    if sim_cache_is_current(profile_name):
        _log(f"data ({profile_name}): up to date")
        cache_path = sim_cache(profile_name)
    else:
        _log(f"data ({profile_name}): record and build the cache")
        cache_path = clock.run("data", sim_cache, profile_name)
    train_stage(profile_name, cache_path, clock)
    open_dir = open_loop_stage(profile_name, cache_path, clock)
    results = closed_loop_stage(profile_name, clock)
    compare(list(GEFU_POLICIES + OTHER_POLICIES), RESULTS / "closed_loop")
    path = write_report(profile_name, cache_path, open_dir, results, time.perf_counter() - t0, command, clock)
    _log(f"wrote {path}")
    return path
