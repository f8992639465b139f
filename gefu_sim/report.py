"""results/README.md: the study written up as a short paper, every sentence built from the
stage outputs (open-loop metrics.csv/table_ii.md, closed-loop json, compare.md, timings).

Section order: summary → setup → sensors → open loop → labels → closed loop → transfer to
highway-env's tracks → the paper's questions → claims → sweeps (RQ2) → differences from the
paper → reproduction (command, commit, machine, compute time) → index.
"""

from __future__ import annotations

import csv
from pathlib import Path

import numpy as np

from gefu_sim.atomic import atomic_write_text
from gefu_sim.data.cache import Cache
from gefu_sim.data.protocol import SLOW, TEST
from gefu_sim.env.scenario import load_scenario
from gefu_sim.evaluation.claims import HOLDS, POOLED, POOLED_PAIRS
from gefu_sim.evaluation.closed_loop import INTERVENTION_OFFSET_M
from gefu_sim.evaluation.closed_loop_metrics import INTERVENTION_PENALTY_S
from gefu_sim.evaluation.open_loop import write_table_ii
from gefu_sim.evaluation.verdicts import metric_rule, sign_test_min_pairs
from gefu_sim.models.checkpoint import git_commit
from gefu_sim.models.profiles import get_profile
from gefu_sim.policies.base import seed_name
from gefu_sim.report_sweeps import sweeps_section
from gefu_sim.study import StudyConfig

PAPER_BEST = "CMB"  # GEFU's Table II on DDD17: CMB, DVS, DBL, APS by RMSE
PAPER_ORDER = "CMB, DVS, DBL, APS"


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


def _cl_mean(study: StudyConfig, results, policy, key) -> float:
    """A closed-loop metric averaged over the conditions."""
    return float(np.mean([_cl(results, policy, s, key)["mean"] for s in study.conditions]))


def _has(study: StudyConfig, results, policy, key) -> bool:
    return all(key in results[policy]["intervals"].get(s, {}) for s in study.conditions)


def _minutes(cache: Cache) -> float:
    """Recorded driving behind the cache, in minutes (each recording's span plus one window)."""
    spans = [np.ptp(cache.t_s[cache.recording == r]) for r in np.unique(cache.recording)]
    return (float(np.sum(spans)) + len(spans) * cache.protocol.window_ms / 1000) / 60


def _slow_share(cache: Cache, condition: str) -> float:
    """Percent of a condition's test samples left out of the scores as too slow."""
    cond = cache.conditions.index(condition) if condition in cache.conditions else -1
    test = (cache.condition == cond) & np.isin(cache.split, (TEST, SLOW))
    return 100.0 * float(np.mean(cache.split[test] == SLOW)) if test.any() else float("nan")


def _rank_pairs(study: StudyConfig, ol, results):
    """(open-loop RMSE, closed-loop mean abs offset, autonomy) per (GEFU model, condition)."""
    xs, ys, zs = [], [], []
    for p in study.models:
        for sc in study.conditions:
            if (p, sc) in ol and p in results:
                xs.append(float(ol[(p, sc)]["rmse_deg"]))
                ys.append(_cl(results, p, sc, "mean_abs_offset_m")["mean"])
                zs.append(_cl(results, p, sc, "autonomy_pct")["mean"])
    return np.array(xs), np.array(ys), np.array(zs)


def _summary(study: StudyConfig, ol, results, cache: Cache, rho_off: float, n_pairs: int) -> list[str]:
    models = [p for p in study.models if (p, "all") in ol]
    best_ol = min(models, key=lambda p: float(ol[(p, "all")]["rmse_deg"]))
    learned = [p for p in models if p in results]
    best_cl = min(learned, key=lambda p: (-_cl_mean(study, results, p, "autonomy_pct"),
                                          _cl_mean(study, results, p, "mean_abs_offset_m")))
    refs = [f"the expert {_cl_mean(study, results, 'expert', 'autonomy_pct'):.0f} % / "
            f"{_cl_mean(study, results, 'expert', 'mean_abs_offset_m'):.2f} m" if "expert" in results else "",
            f"the zero-steering policy {_cl_mean(study, results, 'straight', 'autonomy_pct'):.0f} % / "
            f"{_cl_mean(study, results, 'straight', 'mean_abs_offset_m'):.2f} m" if "straight" in results else ""]
    return ["## Summary", "",
            f"We trained {len(models)} steering regressors — " + _model_list(models) + " — on "
            f"{_minutes(cache):.2g} minutes of simulated DAVIS346 driving in "
            f"{len(cache.conditions)} conditions, and scored each twice: open loop on held-out frames, as the paper "
            "does, and closed loop, steering a highway-env car along roads no model saw in training. "
            f"Open loop, {best_ol.upper()} has the lowest RMSE ({float(ol[(best_ol, 'all')]['rmse_deg']):.1f}°, EVA "
            f"{float(ol[(best_ol, 'all')]['eva']):.2f}); on DDD17 the paper's best is {PAPER_BEST}. Closed loop, "
            f"{best_cl.upper()} drives best (highest autonomy, ties broken by the smaller offset: autonomy "
            f"{_cl_mean(study, results, best_cl, 'autonomy_pct'):.0f} %, mean "
            f"|offset| {_cl_mean(study, results, best_cl, 'mean_abs_offset_m'):.2f} m averaged over the conditions, training "
            "seed 0; whether a gap is real is for the paired claims below; "
            + "; ".join(r for r in refs if r) + "). "
            f"Across {n_pairs} (model, condition) pairs the rank correlation between open-loop RMSE and closed-loop "
            f"offset is ρ = {_rho(rho_off)}.", "",
            *headline_table(study, ol, results), "",
            "Closed-loop columns are means over the conditions of the per-condition means of training seed 0's "
            "checkpoints; – : not an open-loop model.",
            ""]


def headline_table(study: StudyConfig, ol, results) -> list[str]:
    """One row per policy: open-loop RMSE/EVA (test split, all conditions) and closed-loop
    scores averaged over the conditions."""
    lines = ["| policy | open-loop RMSE (°) | EVA | autonomy (%) | mean abs offset (m) | in lane (%) | wheel rate (°/s) |",
             "|---|---|---|---|---|---|---|"]
    for p in [p for p in study.models + study.baselines if p in results or (p, "all") in ol]:
        o = ol.get((p, "all"))
        # the wheel rate beside the lane keeping: a model that keeps the lane by jittering is not driving like a person
        cl = [f"{_cl_mean(study, results, p, k):.{d}f}" if p in results and _has(study, results, p, k) else ""
              for k, d in (("autonomy_pct", 1), ("mean_abs_offset_m", 2), ("in_lane_pct", 1),
                           ("steering_smoothness_deg_per_s", 0))]
        lines.append(f"| {p} | " + (f"{float(o['rmse_deg']):.1f} | {float(o['eva']):.2f}" if o else "– | –")
                     + " | " + " | ".join(cl) + " |")
    return lines


REFERENCES = {"expert": "the expert (privileged state)", "straight": "a zero-steering policy",
              "sb3_ppo_state": "stable-baselines3 PPO on the privileged state",
              "sb3_ppo_dvs": "stable-baselines3 PPO on DVS frames"}


# How the summary names each trained model, in the study's order
MODEL_PHRASES = {"aps": "GEFU@1 on grayscale frames (APS)", "dvs": "on event frames (DVS)",
                 "cmb": "on both in one image (CMB)", "dbl": "GEFU@2 with one backbone per input fused at pooling (DBL)",
                 "maqueda": "Maqueda et al.'s event model", "pilotnet": "PilotNet",
                 "xu": "Xu et al.'s FCN-LSTM (xu)", "mid": "fusion at mid depth (mid)",
                 "late": "gated late fusion (late)", "cmb_vit": "CMB on a small Vision Transformer (cmb_vit)",
                 "dvs_voxel": "a 5-bin voxel grid (dvs_voxel)", "cmb_voxel": "voxel grid plus grayscale (cmb_voxel)",
                 "dvs_timesurface": "time surfaces (dvs_timesurface)"}


def _model_list(models: list[str]) -> str:
    """'A, B, C and D' over the models' phrases (a model without one goes by its name)."""
    phrases = [MODEL_PHRASES.get(m, m) for m in models]
    return phrases[0] if len(phrases) == 1 else ", ".join(phrases[:-1]) + " and " + phrases[-1]


def _setup(study: StudyConfig, cache: Cache, results) -> list[str]:
    cl = study.closed_loop
    prof, paper = get_profile(study.profile), get_profile("paper")
    pr = cache.protocol
    first = next(iter(results.values()), {})
    day = load_scenario("day")
    size = f"{prof.input_size}×{prof.input_size}" if prof.input_size else f"{cache.crop}×{cache.crop}"
    return ["## Setup", "",
            f"**Data.** Per condition ({', '.join(cache.conditions)}), DDD17-format recordings written by "
            f"`gefu-sim collect`: {study.data.train_minutes:g} min for training, in which an expert (curvature "
            "feed-forward plus lateral feedback) drives with DART noise injected, and "
            f"{study.data.test_minutes:g} min for the test split, separate noise-free drives on seeds never used "
            "in training. The label is the expert's steering-wheel angle (ISO sign, degrees). "
            f"The cache holds {len(cache)} samples of {pr.window_ms:g} ms, a {cache.crop}×{cache.crop} crop of the "
            f"{day.camera.width}×{day.camera.height} sensor. "
            f"As in Maqueda et al.'s code, training keeps samples at ≥ {pr.train_min_speed_kmh:g} "
            f"km/h and keeps {100 * pr.keep_fraction:.0f} % of those with |steering| < {pr.small_steer_deg:g}°; "
            f"scores count test samples at ≥ {pr.test_min_speed_kmh:g} km/h. Labels: mean "
            f"{cache.label_scaling.mean_deg:.1f}°, std {cache.label_scaling.std_deg:.1f}° (training split).", "",
            f"**Models.** The `{study.profile}` profile: {prof.backbone} on the crop resized to {size}, batch "
            f"{prof.batch_size}, Adam {prof.lr:g} (decay {prof.weight_decay:g}), at most {prof.epochs} epochs with "
            f"early stopping (patience {prof.patience})"
            + (f", {prof.max_train_samples} training samples drawn per epoch" if prof.max_train_samples else "")
            + f"; no ImageNet initialisation (no weights can be downloaded here). The paper's profile is {paper.backbone} "
            f"at {cache.crop}×{cache.crop}, batch {paper.batch_size}, Adam {paper.lr:g}, {paper.epochs} epochs.", "",
            f"**Closed loop.** Each policy steers (speed is held by the scenario) for {cl.episodes} episodes × "
            f"{cl.seconds:g} s per condition, seeds {cl.seed}, {cl.seed + 1}, …; highway-env runs at {day.sim_hz} Hz with the "
            f"sensors fed every sub-step, the policy acts at {day.policy_hz} Hz. When the car drifts more than "
            f"{first.get('intervention_offset_m', INTERVENTION_OFFSET_M):g} m from the lane centre, leaves the road or "
            f"crashes, it is re-centred and the episode goes on; autonomy = 1 − {INTERVENTION_PENALTY_S:g} s × "
            "interventions / elapsed time (Bojarski et al. 2016), which goes negative when interventions come more "
            "often than every 6 s. Intervals are 95 % t-intervals over the episodes. References: "
            + ", ".join(REFERENCES.get(b, b) for b in study.baselines) + ".", ""]


def _open_loop(study: StudyConfig, ol, cache: Cache, open_dir: Path) -> list[str]:
    lines = ["## Open loop (Table II analogue, test split)", "",
             write_table_ii(open_dir).read_text().split("\n", 2)[2].strip(), "",
             "Per condition, RMSE in degrees:", "",
             "| policy | " + " | ".join(cache.conditions) + " |", "|---|" + "---|" * len(cache.conditions)]
    for p in study.models:
        lines.append(f"| {p} | " + " | ".join(f"{float(ol[(p, c)]['rmse_deg']):.1f}" if (p, c) in ol else ""
                                                for c in cache.conditions) + " |")
    lines += _seed_spread(study, ol)
    lines += _gates(open_dir, cache.conditions)
    return lines + ["", f"![Fig. 2: predictions along a test sequence](open_loop/{open_dir.name}/fig2_sequence.png)", "",
                    f"![Fig. 3: wrong-direction predictions](open_loop/{open_dir.name}/fig3_wrong_direction.png)", ""]


def _gates(open_dir: Path, conditions: list[str]) -> list[str]:
    """Late fusion's gate per condition (open-loop test split): the weight it puts on the
    grayscale branch, 1 − it on the events. Empty without a gated model's predictions."""
    lines = []
    for path in sorted(open_dir.glob("predictions_*.csv")):
        with path.open() as fh:
            reader = csv.DictReader(fh)
            if "gate_aps" not in (reader.fieldnames or ()):  # only gated models log one: skip the rest unread
                continue
            rows = list(reader)
        if not rows:
            continue
        gate = np.array([float(r["gate_aps"]) for r in rows])
        cond = np.array([r["condition"] for r in rows])
        cells = [f"{gate[cond == c].mean():.2f}" if np.any(cond == c) else "" for c in conditions]
        lines.append(f"| {path.stem.removeprefix('predictions_')} | " + " | ".join(cells) + f" | {gate.mean():.2f} |")
    if not lines:
        return []
    return ["", "Late fusion's gate, mean weight on the grayscale branch per condition (1 − it on the events; "
            "`gate_aps` in the predictions CSV):", "",
            "| model | " + " | ".join(conditions) + " | all |", "|---|" + "---|" * (len(conditions) + 1), *lines]


def _seed_spread(study: StudyConfig, ol) -> list[str]:
    """Each multi-seed model's whole-test-split RMSE per training seed: how much of a gap between
    two models one retraining could open."""
    rows = []
    for p in study.models:
        seeds = [k for k in study.seeds_of(p) if (seed_name(p, k), "all") in ol]
        if len(seeds) > 1:
            r = np.array([float(ol[(seed_name(p, k), "all")]["rmse_deg"]) for k in seeds])
            rows.append(f"| {p} | {', '.join(str(k) for k in seeds)} | {', '.join(f'{v:.1f}' for v in r)} | "
                        f"{r.mean():.1f} ± {r.std(ddof=1):.1f} |")
    if not rows:
        return []
    return ["", "Across training seeds (whole test split; the tables above are seed 0's):", "",
            "| model | training seeds | RMSE per seed (°) | mean ± sd (°) |", "|---|---|---|---|", *rows]


# The rollout videos the report links: the only ones tracked in git (.gitignore lists the same
# names; tests/test_packaging.py checks that the two agree). The rest stay in the ignored folder.
REPORT_VIDEOS = ("dbl_night", "cmb_tunnel", "aps_glare", "straight_day")


def _closed_loop(results_dir: Path) -> list[str]:
    folder = results_dir / "closed_loop" / "videos"
    videos = sorted(folder.glob("*.mp4")) if folder.is_dir() else []
    picks = [v for v in videos if v.stem in REPORT_VIDEOS]
    return ["## Closed loop", "", (results_dir / "closed_loop" / "compare.md").read_text().split("\n", 3)[3].strip(), "",
            "![closed-loop comparison](closed_loop/compare.png)", "",
            "Rollout videos (APS with the policy's and the expert's steering | DVS | top-down), the first 10 s of "
            "the policy's first episode in the condition: "
            + (", ".join(f"[{v.stem}](closed_loop/videos/{v.name})" for v in picks) or "none")
            + f". The study films only these; `gefu-sim evaluate` films every condition's first episode "
              f"({len(videos)} in `closed_loop/videos/`, not tracked in git).", ""]


FUSION_QUESTIONS = (("night", "aps"), ("glare", "aps"), ("tunnel", "aps"), ("stop_and_go", "dvs"))


def _claim_index(claims: dict | None) -> dict[tuple[str, str, str, str], dict]:
    """claims.json's entries by (policy_a, policy_b, condition, metric)."""
    return {(e["policy_a"], e["policy_b"], e["condition"], e["metric"]): e for e in (claims or {}).get("claims", [])}


def _cell(entry: dict | None) -> str:
    """'+0.02 [-0.01, +0.05] — inconclusive' from a claims entry (the paired difference a − b,
    its 95 % t-interval and verdict), at the metric's precision; blank where it was not decided."""
    if entry is None:
        return ""
    d = metric_rule(entry["metric"]).decimals
    return (f"{entry['difference']:+.{d}f} [{entry['ci_low']:+.{d}f}, {entry['ci_high']:+.{d}f}] — "
            f"{entry['verdict']}")


def _pooled(index: dict) -> list[str]:
    """Fusion vs single modality pooled over the conditions, from claims.json (condition POOLED)."""
    pairs = [(a, b) for a, b in POOLED_PAIRS if (a, b, POOLED, "mean_abs_offset_m") in index]
    if not pairs:
        return []
    lines = ["**Pooled over the conditions.** Every policy drove the same roads (condition and seed), so episodes "
             "pair up across all conditions; the paired difference removes the spread the two policies share (some "
             "roads and conditions are harder for everyone):", "",
             "| comparison | pairs | Δ mean abs offset (m) | Δ autonomy (points) |", "|---|---|---|---|"]
    for a, b in pairs:
        off, aut = index[(a, b, POOLED, "mean_abs_offset_m")], index.get((a, b, POOLED, "autonomy_pct"))
        lines.append(f"| {a.upper()} − {b.upper()} | {off['n_pairs']} | {_cell(off)} | {_cell(aut)} |")
    return lines + [""]


def _tracks(study: StudyConfig, results, results_dir: Path) -> list[str]:
    """Transfer to highway-env's racetrack and lane-keeping road, where no training data came from."""
    cl = study.closed_loop
    tracks = [t for t in study.tracks if any(t in r.get("intervals", {}) for r in results.values())]
    if not tracks:
        return []
    names = [p for p in study.models + study.baselines if p in results and all(t in results[p]["intervals"] for t in tracks)]
    lines = ["## Transfer to highway-env's own tracks", "",
             f"The same policies on {' and '.join(f'`{t}`' for t in tracks)} ({cl.episodes} episodes × {cl.seconds:g} s, seeds "
             f"{cl.seed}, {cl.seed + 1}, …): roads with other curvature and scenery than the recordings, so these scores "
             "measure transfer, and they are kept out of the averages above.", "",
             "| policy | " + " | ".join(f"{t} autonomy (%) | {t} mean abs offset (m)" for t in tracks) + " |",
             "|---|" + "---|---|" * len(tracks)]
    for p in names:
        lines.append(f"| {p} | " + " | ".join(f"{_cl(results, p, t, 'autonomy_pct')['mean']:.1f} | "
                                                f"{_cl(results, p, t, 'mean_abs_offset_m')['mean']:.2f}" for t in tracks) + " |")
    if "straight" in results:
        for t in tracks:
            floor = _cl(results, "straight", t, "autonomy_pct")["mean"]
            above = [p.upper() for p in study.models if p in names and _cl(results, p, t, "autonomy_pct")["mean"] > floor]
            verb = "keeps" if len(above) == 1 else "keep"
            lines += ["", f"On `{t}` {len(above)} of the {sum(p in names for p in study.models)} GEFU-style models {verb} "
                      f"more autonomy than not steering at all ({floor:.0f} %)" + (f": {', '.join(above)}." if above else ".")]
    if (results_dir / "closed_loop" / "compare_tracks.png").exists():
        lines += ["", "![closed-loop comparison on the tracks](closed_loop/compare_tracks.png)"]
    return lines + [""]


def _questions(study: StudyConfig, ol, results, claims: dict | None, rho_off, rho_aut, n_pairs) -> list[str]:
    """The paper's claims as a table of fusion-vs-single-modality comparisons (verdicts from
    claims.json), then CMB vs DBL and whether open-loop RMSE predicts driving."""
    cl = study.closed_loop
    index = _claim_index(claims)
    lines = ["## The paper's questions, answered from these numbers", "",
             "**Does fusion beat grayscale at night, in glare and in tunnels, and events in stop-and-go?** Each cell: "
             "the paired difference fusion − single modality over the episodes both drove, its 95 % t-interval and "
             "the verdict of `claims.json` (*better*/*worse*: the interval excludes 0; *equivalent*: it lies inside "
             "the metric's margin; else *inconclusive*).", "",
             "| condition | comparison | pairs | Δ autonomy (points) | Δ mean abs offset (m) | open-loop RMSE (°) |",
             "|---|---|---|---|---|---|"]
    tally = {"offset": [], "rmse": []}
    for sc, single in FUSION_QUESTIONS:
        for f in ("cmb", "dbl"):
            aut, off = (index.get((f, single, sc, m)) for m in ("autonomy_pct", "mean_abs_offset_m"))
            if aut is None and off is None:
                continue
            if off is not None:
                tally["offset"].append(off["verdict"])
            rmse = ""
            if (f, sc) in ol and (single, sc) in ol:
                ra, rb = float(ol[(f, sc)]["rmse_deg"]), float(ol[(single, sc)]["rmse_deg"])
                rmse = f"{ra:.1f} vs {rb:.1f} — {'lower' if ra < rb else 'higher'}"
                tally["rmse"].append(ra < rb)
            pairs = (off or aut)["n_pairs"]
            lines.append(f"| {sc} | {f.upper()} vs {single.upper()} | {pairs} | {_cell(aut)} | {_cell(off)} | {rmse} |")
    n = len(tally["offset"])
    counts = {v: tally["offset"].count(v) for v in ("better", "worse", "equivalent", "inconclusive")}
    lines += ["", f"Over these {n} comparisons fusion keeps the car closer to the lane centre in {counts['better']}, "
              f"further from it in {counts['worse']}, as close within the margin in {counts['equivalent']}, and cannot be "
              f"told apart in {counts['inconclusive']}; open loop its RMSE is lower in {sum(tally['rmse'])} of "
              f"{len(tally['rmse'])}.", ""]
    lines += _pooled(index)
    easy = [sc for sc in study.conditions
            if "straight" in results and _cl(results, "straight", sc, "autonomy_pct")["mean"] >= 99]
    if easy:
        lines += [f"Caveat: in {' and '.join(easy)} even the zero-steering policy keeps 100 % autonomy over these "
                  f"{cl.seconds:g} s episodes (the road bends too little in that time to push a car that does not steer "
                  "out of its lane), so there autonomy cannot separate the models; the mean offset still can.", ""]
    r_cmb, r_dbl = float(ol[("cmb", "all")]["rmse_deg"]), float(ol[("dbl", "all")]["rmse_deg"])
    lines += [f"**Does the paper's CMB ≥ DBL hold?** Open loop: RMSE {r_cmb:.2f}° (CMB) vs {r_dbl:.2f}° (DBL) — "
              f"{'holds' if r_cmb <= r_dbl else 'does not hold'} here. {_cmb_vs_dbl_closed_loop(index)}", "",
              f"**Does open-loop RMSE predict closed-loop driving?** Over {n_pairs} (model, condition) pairs, Spearman ρ "
              f"between open-loop RMSE and closed-loop mean abs offset is {_rho(rho_off)}, and between open-loop RMSE and "
              f"autonomy {_rho(rho_aut)} (a perfect predictor would give +1 and −1). {_across_models(study, ol, results)} "
              "Codevilla et al. (2018, \"On offline "
              "evaluation of vision-based driving models\") found offline error only weakly predictive of driving "
              "quality across models and conditions.", ""]
    return lines


def _cmb_vs_dbl_closed_loop(index: dict) -> str:
    """The closed-loop half of the CMB ≥ DBL answer: claims.json's pooled verdicts (training
    seed × episode pairs over all conditions), one per metric, so it cannot disagree with them."""
    parts = [f"{metric_rule(m).label} CMB − DBL = {_cell(e)}, {e['n_pairs']} pairs, the claim {HOLDS[e['holds']]}"
             for m in ("mean_abs_offset_m", "autonomy_pct") if (e := index.get(("cmb", "dbl", POOLED, m)))]
    return ("Closed loop, paired over all conditions: " + "; ".join(parts) + "." if parts
            else "Closed loop: not decided (claims.json's `skipped` gives the reason).")


def _across_models(study: StudyConfig, ol, results) -> str:
    """Rank correlation over models alone: RMSE on the whole test split vs closed-loop scores
    averaged over the conditions (the question a model-selection step asks)."""
    models = [p for p in study.models if (p, "all") in ol and p in results]
    rmse = np.array([float(ol[(p, "all")]["rmse_deg"]) for p in models])
    off = np.array([_cl_mean(study, results, p, "mean_abs_offset_m") for p in models])
    aut = np.array([_cl_mean(study, results, p, "autonomy_pct") for p in models])
    return (f"Across the {len(models)} models alone (RMSE on the whole test split, closed-loop scores averaged over the "
            f"conditions), ρ = {_rho(spearman(rmse, off))} with offset and {_rho(spearman(rmse, aut))} with autonomy.")


def _differences(study: StudyConfig, ol, cache: Cache) -> list[str]:
    cl = study.closed_loop
    prof = get_profile(study.profile)
    order = sorted((p for p in ("aps", "dvs", "cmb", "dbl") if (p, "all") in ol), key=lambda p: float(ol[(p, "all")]["rmse_deg"]))
    others = [_slow_share(cache, c) for c in cache.conditions if c != "stop_and_go"]
    return ["## Where we differ from the paper", "",
            f"- Open-loop ranking here (best first, by RMSE): {', '.join(p.upper() for p in order)}; the paper's on "
            f"DDD17: {PAPER_ORDER}.",
            f"- Our errors are measured on steering-wheel angles of a simulated expert with DART noise (labels span "
            f"{cache.steering_deg.min():.0f}° to {cache.steering_deg.max():.0f}°, std {cache.label_scaling.std_deg:.0f}°), "
            f"from {_minutes(cache):.2g} minutes of data, trained with the {study.profile} profile ({prof.backbone}"
            + (f" at {prof.input_size}×{prof.input_size}" if prof.input_size else "") + f", {prof.epochs} epochs at most, "
            "no ImageNet start) — the paper trains ImageNet ResNet50 at 200×200 on 12 h of real driving for 100 epochs. "
            "The noise injected to show the expert's corrections makes our labels far more spread (and partly "
            "unpredictable from one frame) than a human's; small data and small inputs cap what any model learns; "
            "the renderer's scenes are simpler than real roads (box scenery, no weather texture).",
            f"- Speed thresholds as in Maqueda et al.'s code leave out {_slow_share(cache, 'stop_and_go'):.0f} % of "
            f"stop_and_go's test samples (the stops) and at most {max(others) if others else float('nan'):.0f} % of any "
            "other condition's. In the closed loop every step counts, stops included.",
            f"- Closed-loop episodes use seeds from {cl.seed} on: roads, traffic and noise that the recordings (seed 0) "
            "never showed the models. The closed loop measures what the paper cannot: errors compound, and a model "
            "whose open-loop error is dominated by the expert's noisy corrections may still drive well, or not.", ""]


def _reproduction(command: str, machine: str, stage_seconds: dict[str, float], seconds_taken: float,
                  commits: list[str], n_sweeps: int = 0, rewritten_by: str | None = None) -> list[str]:
    total = sum(stage_seconds.values())
    group = lambda prefix: sum(v for k, v in stage_seconds.items() if k.startswith(prefix)) / 60  # noqa: E731
    # a sweep's episodes driven by `gefu-sim sweep` before the study ran are in its store, not its clock
    sweeps = (f"sweeps {group('sweep'):.0f}" if group("sweep") or not n_sweeps else
              "sweeps not timed here (driven by `gefu-sim sweep` before this study ran)")
    return ["## Reproduction", "",
            f"Command: `{command}` (or `make reproduce`, which also sets up `.venv`)  ",
            "Results produced by commit " + ", ".join(f"`{c}`" for c in commits) + f"; report written by `{git_commit()}`  ",
            f"Machine: {machine}  ",
            f"Compute time of the study: {total / 60:.0f} min — data {group('data'):.0f}, training {group('train'):.0f}, "
            f"open loop {group('open loop'):.0f}, closed loop {group('closed loop'):.0f}, {sweeps} (each "
            "stage timed when it ran; "
            f"per stage in `timings.json`). "
            + (f"This report was rewritten from the stored results by `{rewritten_by}` (no stage ran again)."
               if rewritten_by else f"This invocation: {seconds_taken / 60:.1f} min."), "",
            "Each stage is cached by a fingerprint of its inputs, so rerunning the command redoes only what changed.", ""]


def _labels(rows: list[dict] | None) -> list[str]:
    """What the open-loop RMSE measures: per condition, the test labels' spread and the share of
    it that is the road (gefu_sim/evaluation/labels.py)."""
    if not rows:
        return []
    lines = ["**What the test labels hold.** The test split is noise-free drives on unseen roads; per condition, the "
             "labels' std, the std of their road part (the expert's curvature feed-forward alone) and the road's "
             "share of the label variance (1 − var(label − road) / var(label)), over the samples the open loop scores "
             "(slower ones are left out, as the RMSE leaves them out). An RMSE well below the label std on a "
             "condition whose labels are mostly road means the model reads the road.", "",
             "| condition | test samples | label std (°) | road part std (°) | remainder std (°) | road share |",
             "|---|---|---|---|---|---|"]
    lines += [f"| {r['condition']} | {r['n']} | {r['label_std_deg']:.1f} | {r['road_std_deg']:.1f} | "
              f"{r['remainder_std_deg']:.1f} | {r['road_share']:.2f} |" for r in rows]
    return lines + [""]


def _sensors(rows: list[dict] | None) -> list[str]:
    """What each condition does to each sensor (gefu_sim/realism/sensor_table.py)."""
    if not rows:
        return []
    from gefu_sim.realism.sensor_table import format_markdown

    return ["## What each condition does to each sensor", "",
            "The expert drives each condition (seed 100, 4 s moving after 1 s of warm-up, then held at a standstill "
            "for 1 s; `tunnel` measured inside its first tunnel). APS: mean DN, saturated (DN ≥ 254) and crushed "
            "(DN ≤ 1) pixels, median exposure, the lane markings' contrast over the asphalt beside them and its "
            "contrast-to-noise ratio; DVS: events per pixel per second on the ground rows and above the horizon, "
            "moving and at a standstill (the noise floor).", "", format_markdown(rows).strip(), ""]


def _claims(claims: dict | None) -> list[str]:
    """The claims tested on the paired episodes (results/claims.json), one sentence each."""
    if not claims:
        return []
    from gefu_sim.evaluation.claims import claim_sentence

    entries = claims["claims"]
    verdicts = [e["verdict"] for e in entries]
    counts = ", ".join(f"{verdicts.count(v)} {v}" for v in ("better", "worse", "equivalent", "inconclusive"))
    lines = ["## Claims, tested on paired episodes (`claims.json`)", "",
             f"{len(entries)} comparisons, each over the episodes both policies drove on the same roads (condition and "
             f"seed), training seeds {claims['training_seeds'] or [0]}: {counts}. A verdict is *equivalent* when the "
             "95 % interval of the paired difference lies inside the metric's margin, *better*/*worse* when it "
             "excludes 0, else *inconclusive* with the smallest difference these episodes would detect at 80 % power "
             "(`gefu_sim/evaluation/verdicts.py`)." + _skipped_claims(claims), ""]
    lines += [f"- {claim_sentence(e)}" for e in entries]
    return lines + [""]


def _skipped_claims(claims: dict) -> str:
    """A sentence on the claims no interval could decide (claims.json's `skipped`), by reason."""
    # a spec is either decided (an entry) or skipped; the aggregates' skips (iqm/...) are not claims
    reasons = [s["reason"] for s in claims.get("skipped", []) if not s["id"].startswith("iqm/")]
    if not reasons:
        return ""
    alike = sum("no spread" in r for r in reasons)
    return (f" {len(reasons)} more could not be decided and are listed under `skipped` in claims.json with the reason"
            + (f"; {alike} of them because every pair differed by the same amount over too few pairs for an interval "
               f"(the sign test needs {sign_test_min_pairs()})" if alike else "") + ".")


def write_report(study: StudyConfig, cache_path: Path, open_dir: Path, results: dict, seconds_taken: float,
                 command: str, stage_seconds: dict[str, float], machine: str, results_dir: Path,
                 commits: list[str], claims: dict | None = None, sensors: list[dict] | None = None,
                 labels: list[dict] | None = None, sweeps: list[dict] | None = None,
                 rewritten_by: str | None = None) -> Path:
    """Write results_dir/README.md. open_dir holds metrics.csv and table_ii.md, results_dir/
    closed_loop/compare.md the comparison; results maps policy → its closed-loop json.
    rewritten_by: the command that rewrote it from stored results (`gefu-sim report`), if any."""
    ol, cache = _open_loop_rows(open_dir), Cache(cache_path)
    xs, ys, zs = _rank_pairs(study, ol, results)
    rho_off, rho_aut = spearman(xs, ys), spearman(xs, zs)
    lines = [f"# Do event-camera steering models drive? GEFU in closed loop (the `{study.name}` study, "
             f"{study.profile} profile)", "",
             "Every number below was produced by the code in this repository on gefu-sim's own simulated data; the "
             "paper's numbers are from real DDD17 driving and are quoted only for orientation.", ""]
    lines += _summary(study, ol, results, cache, rho_off, len(xs))
    lines += _setup(study, cache, results)
    lines += _sensors(sensors)
    lines += _open_loop(study, ol, cache, open_dir)
    lines += _labels(labels)
    lines += _closed_loop(results_dir)
    lines += _tracks(study, results, results_dir)
    lines += _questions(study, ol, results, claims, rho_off, rho_aut, len(xs))
    lines += _claims(claims)
    lines += sweeps_section(sweeps, results, results_dir / "sweeps")
    lines += _differences(study, ol, cache)
    lines += _reproduction(command, machine, stage_seconds, seconds_taken, commits, len(study.sweeps), rewritten_by)
    lines += ["## Index", "",
              f"- Open loop: `open_loop/{open_dir.name}/` (metrics.csv, table_ii.md, predictions_*.csv, fig2_sequence.png, "
              "fig3_wrong_direction.png)",
              "- Closed loop: `closed_loop/<policy>.{csv,json,md}`, `compare.md`, `compare.png`, `compare_tracks.{md,png}`; "
              "SB3 training curves "
              "`closed_loop/sb3_ppo_*_curve.{csv,png}`; rollout videos `closed_loop/videos/<policy>_<scenario>.mp4`",
              "- Sweeps: `sweeps/<name>/` (table.md, table.csv, summary.json, one PNG per metric)",
              "- Compute time per stage: `timings.json`; benchmarks: `bench/*.json`", ""]
    path = results_dir / "README.md"
    atomic_write_text(path, "\n".join(lines))
    return path
