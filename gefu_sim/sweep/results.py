"""A sweep's outputs, made from its per-episode store and open-loop metrics: the table (per
value and policy, each metric with its 95 % interval), one plot per metric with the swept
value on the x axis, the breaking point of each policy and the values where fusion beats both
single sensors — results/sweeps/<name>/{table.csv,table.md,<metric>.png,summary.json}.

Breaking point: the first value, in the sweep's order (rising stress), where the policy is worse
than the expert on the episodes both drove on the same seeds: the 95 % t-interval of the paired
difference policy − expert lies wholly beyond the margin on the metric's bad side (autonomy: below
−10 points, by default). Values where the pairs give no interval (too few, or all alike over
fewer than 6: verdicts.paired_differences) are listed as undecided, not as held.

Fusion beats both single sensors at a value when the paired differences fusion − APS and
fusion − DVS over the episodes all three drove on the same seeds are both *better* under the
verdict rule of the claims (gefu_sim/evaluation/verdicts.py: the 95 % t-interval excludes 0).
"""

from __future__ import annotations

import csv
import io
import json
import math
from pathlib import Path

import numpy as np

from gefu_sim.atomic import atomic_write_text
from gefu_sim.evaluation.verdicts import metric_rule, pair_rows, paired_differences, verdict
from gefu_sim.sweep.config import CEILING, FLOOR, SweepConfig

CLOSED_METRICS = ("mean_abs_offset_m", "autonomy_pct", "in_lane_pct")
OPEN_METRIC = "rmse_deg"
LABELS = {"mean_abs_offset_m": "mean abs offset (m)", "autonomy_pct": "autonomy (%)", "in_lane_pct": "time in lane (%)",
          "rmse_deg": "open-loop RMSE (°)"}
FUSION, SINGLES = ("cmb", "dbl"), ("aps", "dvs")


def _nan_interval() -> dict[str, float]:
    return {"mean": math.nan, "lo": math.nan, "hi": math.nan}


def _open_rows(open_dir: Path | None) -> dict[tuple[str, str], dict[str, float]]:
    """(policy, condition) → RMSE interval, from metrics.csv."""
    if open_dir is None or not (open_dir / "metrics.csv").exists():
        return {}
    with open(open_dir / "metrics.csv") as fh:
        return {(r["policy"], r["condition"]): {"mean": float(r["rmse_deg"]), "lo": float(r["rmse_deg_lo"]),
                                                "hi": float(r["rmse_deg_hi"])} for r in csv.DictReader(fh)}


def _floor_rmse(cache_path: Path | None) -> dict[str, float]:
    """Per condition, the RMSE of always answering 0° (the zero-steering floor) on the test split."""
    if cache_path is None or not cache_path.exists():
        return {}
    from gefu_sim.data.cache import Cache
    from gefu_sim.data.protocol import TEST

    cache = Cache(cache_path)
    test = cache.split == TEST
    return {c: float(np.sqrt(np.mean(cache.steering_deg[test & (cache.condition == j)].astype(np.float64) ** 2)))
            for j, c in enumerate(cache.conditions) if np.any(test & (cache.condition == j))}


def sweep_rows(cfg: SweepConfig, closed: dict[str, dict], open_dir: Path | None, cache_path: Path | None) -> list[dict]:
    """One row per (value, policy): the value, its x, episodes, and each metric's interval."""
    ol, floor = _open_rows(open_dir), _floor_rmse(cache_path)
    rows = []
    for value, sc in zip(cfg.values, cfg.scenarios()):
        for policy in cfg.all_policies:
            res = closed.get(policy, {})
            iv = res.get("intervals", {}).get(sc.name, {})
            episodes = sum(1 for r in res.get("per_episode", []) if r["scenario"] == sc.name)
            row = {"value": value, "x": cfg.x_of(sc, value), "scenario": sc.name, "policy": policy, "episodes": episodes}
            for m in CLOSED_METRICS:
                row[m] = dict(iv[m]) if m in iv else _nan_interval()
            if policy == CEILING and sc.name in floor:
                row[OPEN_METRIC] = {"mean": 0.0, "lo": 0.0, "hi": 0.0}  # the labels are the expert's own steering
            elif policy == FLOOR and sc.name in floor:
                row[OPEN_METRIC] = {"mean": floor[sc.name], "lo": math.nan, "hi": math.nan}
            else:
                row[OPEN_METRIC] = ol.get((policy, sc.name), _nan_interval())
            rows.append(row)
    return rows


def _paired(closed: dict[str, dict], a: str, b: str, scenario: str, metric: str):
    """a − b over the episodes both drove in `scenario` on the same seeds (verdicts.paired_differences)."""
    rows = {p: [r for r in closed[p].get("per_episode", []) if r["scenario"] == scenario] for p in (a, b)}
    return paired_differences(*pair_rows(rows[a], rows[b], ("scenario", "seed")).values(metric))


def breaking_points(cfg: SweepConfig, closed: dict[str, dict]) -> tuple[dict[str, dict | None], dict[str, list[float]]]:
    """(points, undecided). points: per policy (the expert excepted), the first value in the
    sweep's order where it is worse than the expert by more than the margin on paired episodes
    — the 95 % t-interval of policy − expert wholly beyond the margin on the metric's bad side —
    as {"value", "x"}, or None. undecided: per policy, the values before that where the pairs
    gave no interval (fewer than 2, or all alike over fewer than 6: verdicts.paired_differences),
    so a None there means "not shown to break", not "held"."""
    metric, margin = cfg.breaking.metric, cfg.breaking.margin
    higher = metric_rule(metric).higher_is_better
    points: dict[str, dict | None] = {}
    undecided: dict[str, list[float]] = {}
    for policy in [p for p in cfg.all_policies if p != CEILING]:
        points[policy], undecided[policy] = None, []
        if policy not in closed or CEILING not in closed:
            continue
        for value, sc in zip(cfg.values, cfg.scenarios()):
            d = _paired(closed, policy, CEILING, sc.name, metric)
            if not (math.isfinite(d.ci_low) and math.isfinite(d.ci_high)):
                undecided[policy].append(value)
            elif (d.ci_high < -margin) if higher else (d.ci_low > margin):
                points[policy] = {"value": value, "x": cfg.x_of(sc, value)}
                break
    return points, undecided


def fusion_wins(cfg: SweepConfig, closed: dict[str, dict]) -> tuple[dict[str, dict[str, list[float]]],
                                                                     dict[str, dict[str, list[float]]]]:
    """(wins, undecided). wins: per fusion model and closed-loop metric, the values where it is
    better than both APS and DVS on paired episodes (empty lists where never; absent where a
    model was not driven). undecided: the values where a comparison had no interval at all."""
    wins: dict[str, dict[str, list[float]]] = {}
    undecided: dict[str, dict[str, list[float]]] = {}
    if not all(p in closed for p in SINGLES):
        return wins, undecided
    for fusion in (f for f in FUSION if f in closed):
        wins[fusion], undecided[fusion] = {}, {}
        for metric in ("mean_abs_offset_m", "autonomy_pct"):
            rule = metric_rule(metric)
            wins[fusion][metric], undecided[fusion][metric] = [], []
            for value, sc in zip(cfg.values, cfg.scenarios()):
                diffs = [_paired(closed, fusion, single, sc.name, metric) for single in SINGLES]
                if not all(math.isfinite(d.ci_low) for d in diffs):
                    undecided[fusion][metric].append(value)
                if [verdict(d, rule.margin, rule.higher_is_better).label for d in diffs] == ["better", "better"]:
                    wins[fusion][metric].append(value)
    return wins, undecided


def definition(cfg: SweepConfig) -> dict:
    """What a sweep drove, as its summary.json records it (JSON values): a stored summary whose
    definition differs from today's sweep file was driven under another definition."""
    return json.loads(json.dumps({
        "base": cfg.base, "param": cfg.param, "values": list(cfg.values), "couple": list(cfg.couple),
        "set": dict(cfg.fixed), "episodes": cfg.closed_loop.episodes, "seconds": cfg.closed_loop.seconds,
        "seed": cfg.closed_loop.seed, "open_loop_seconds": cfg.open_loop.seconds}))


def sweep_verdicts(cfg: SweepConfig, closed: dict[str, dict]) -> dict:
    """The summary's decided parts, from the per-episode rows alone (so a report can restate
    them from a sweep's stored closed-loop results): breaking points and fusion wins."""
    points, undecided = breaking_points(cfg, closed)
    wins, wins_undecided = fusion_wins(cfg, closed)
    return {"breaking": {"metric": cfg.breaking.metric, "margin": cfg.breaking.margin, "rule": "paired vs expert",
                         "points": points, "undecided": undecided},
            "fusion_better_than_both": wins, "fusion_undecided": wins_undecided}


def _fmt(iv: dict[str, float], decimals: int) -> str:
    if not math.isfinite(iv["mean"]):
        return "–"
    if not (math.isfinite(iv["lo"]) and math.isfinite(iv["hi"])):
        return f"{iv['mean']:.{decimals}f}"
    return f"{iv['mean']:.{decimals}f} [{iv['lo']:.{decimals}f}, {iv['hi']:.{decimals}f}]"


def table_markdown(cfg: SweepConfig, rows: list[dict]) -> str:
    decimals = {"mean_abs_offset_m": 3, "autonomy_pct": 1, "in_lane_pct": 1, "rmse_deg": 1}
    x_col = "" if cfg.x == "value" else f" {cfg.axis_label} |"
    lines = [f"| {cfg.param} |{x_col} policy | episodes | " + " | ".join(LABELS[m] for m in (*CLOSED_METRICS, OPEN_METRIC))
             + " |", "|---|" + ("---|" if x_col else "") + "---|---|" + "---|" * (len(CLOSED_METRICS) + 1)]
    for r in rows:
        x = "" if cfg.x == "value" else f" {r['x']:.1f} |"
        lines.append(f"| {r['value']:g} |{x} {r['policy']} | {r['episodes']} | "
                     + " | ".join(_fmt(r[m], decimals[m]) for m in (*CLOSED_METRICS, OPEN_METRIC)) + " |")
    return "\n".join(lines)


def _csv(rows: list[dict]) -> str:
    buf = io.StringIO()
    metrics = (*CLOSED_METRICS, OPEN_METRIC)
    w = csv.writer(buf)
    w.writerow(["value", "x", "scenario", "policy", "episodes"] + [f"{m}{s}" for m in metrics for s in ("", "_lo", "_hi")])
    for r in rows:
        w.writerow([f"{r['value']:g}", f"{r['x']:.6g}", r["scenario"], r["policy"], r["episodes"]]
                   + [f"{r[m][k]:.6g}" for m in metrics for k in ("mean", "lo", "hi")])
    return buf.getvalue()


def plot_metric(cfg: SweepConfig, rows: list[dict], metric: str, path: Path) -> None:
    """One line per policy with its 95 % band; the expert (ceiling) and zero steering (floor)
    in black, dashed and dotted."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from gefu_sim.media import save_figure

    fig, ax = plt.subplots(figsize=(6.4, 4.0))
    for k, policy in enumerate(cfg.all_policies):
        mine = [r for r in rows if r["policy"] == policy and math.isfinite(r[metric]["mean"])]
        if not mine:
            continue
        x = np.array([r["x"] for r in mine])
        y = np.array([r[metric]["mean"] for r in mine])
        lo = np.array([r[metric]["lo"] for r in mine])
        hi = np.array([r[metric]["hi"] for r in mine])
        order = np.argsort(x)
        style = {CEILING: dict(color="black", ls="--"), FLOOR: dict(color="black", ls=":")}.get(
            policy, dict(color=f"C{k}", ls="-"))
        label = {CEILING: "expert (ceiling)", FLOOR: "zero steering (floor)"}.get(policy, policy)
        ax.plot(x[order], y[order], marker="o", ms=3, label=label, **style)
        band = np.isfinite(lo) & np.isfinite(hi)
        if band.any():
            ax.fill_between(x[order][band[order]], lo[order][band[order]], hi[order][band[order]], alpha=0.15,
                            color=style["color"])
    if cfg.log_x:
        ax.set_xscale("log")
    xs = [r["x"] for r in rows if r["policy"] == cfg.all_policies[0]]
    if len(xs) > 1 and xs[0] > xs[-1]:
        ax.invert_xaxis()  # values are given in the order of rising stress: it rises to the right
    ax.set_xlabel(cfg.axis_label + ("  (stress rises →)" if len(xs) > 1 else ""))
    ax.set_ylabel(LABELS[metric])
    ax.set_title(f"{cfg.name}: {LABELS[metric]} ({cfg.closed_loop.episodes} episodes × {cfg.closed_loop.seconds:g} s "
                 "per point)" if metric != OPEN_METRIC else f"{cfg.name}: {LABELS[metric]}", fontsize=9)
    ax.grid(alpha=0.3)
    ax.legend(fontsize=7)
    fig.tight_layout()
    save_figure(fig, path)


def write_results(cfg: SweepConfig, closed: dict[str, dict], open_dir: Path | None, out: Path,
                  cache_path: Path | None = None) -> dict:
    """table.csv, table.md, one PNG per metric and summary.json in `out` (cache_path: the
    open-loop cache, for the zero-steering floor's RMSE); returns the summary."""
    rows = sweep_rows(cfg, closed, open_dir, cache_path)
    atomic_write_text(out / "table.csv", _csv(rows))
    atomic_write_text(out / "table.md", f"# Sweep {cfg.name}: {cfg.description}\n\n{table_markdown(cfg, rows)}\n")
    plots = []
    for metric in (*CLOSED_METRICS, OPEN_METRIC):
        if any(math.isfinite(r[metric]["mean"]) for r in rows):
            plot_metric(cfg, rows, metric, out / f"{metric}.png")
            plots.append(f"{metric}.png")
    summary = {"sweep": cfg.name, "description": cfg.description, **definition(cfg), "x": cfg.x,
               "x_label": cfg.axis_label, "log_x": cfg.log_x, "policies": list(cfg.all_policies),
               **sweep_verdicts(cfg, closed), "plots": plots, "rows": rows}
    write_summary(out, summary)
    return summary


def write_summary(out: Path, summary: dict) -> None:
    """out/summary.json, the sweep's summary (numpy floats as floats)."""
    atomic_write_text(out / "summary.json", json.dumps(summary, indent=1, default=float))
