"""The study report's RQ2 section: when fusion beats a single sensor, from the sweeps' summaries
(results/sweeps/<name>/summary.json, gefu_sim/sweep/results.py), each sweep marked where its
episodes were driven with earlier checkpoints or under an earlier definition of its sweep file.
"""

from __future__ import annotations

from pathlib import Path

from gefu_sim.config import load_json
from gefu_sim.evaluation.verdicts import metric_rule, sign_test_min_pairs


def _values_text(values: list[float]) -> str:
    return ", ".join(f"{v:g}" for v in values)


def _sweep_lines(summary: dict) -> list[str]:
    """One sweep's answer: who breaks first, and where fusion beats both single sensors."""
    name, param, values = summary["sweep"], summary["param"], summary["values"]
    brk = summary["breaking"]
    order = {v: k for k, v in enumerate(values)}
    broken = sorted(((p, pt) for p, pt in brk["points"].items() if pt and p != "straight"),
                    key=lambda item: order[item[1]["value"]])
    intact = [p for p, pt in brk["points"].items() if not pt and p != "straight"]
    plots = " · ".join(f"[{Path(f).stem}](sweeps/{name}/{f})" for f in summary["plots"])
    lines = [f"**{name}** — {summary['description']}: `{param}` over {_values_text(values)} "
             f"({summary['episodes']} episodes × {summary['seconds']:g} s per value and policy, seeds from "
             f"{summary['seed']}; plots: {plots}; table: [`sweeps/{name}/table.md`](sweeps/{name}/table.md)).", ""]
    undecided = brk.get("undecided", {})  # summaries written before the paired rule have none

    def held(p: str) -> str:
        n = len(undecided.get(p, []))
        return p.upper() + (f" (no interval at {n} of {len(values)} values)" if n else "")

    worse = "below" if metric_rule(brk["metric"]).higher_is_better else "above"
    below = f"{brk['metric']} more than {brk['margin']:g} {worse} the expert's" + (
        " on paired episodes" if brk.get("rule") == "paired vs expert" else " interval")
    if broken:
        first, point = broken[0]
        rest = "; ".join(f"{p.upper()} at {pt['value']:g}" for p, pt in broken[1:])
        lines.append(f"- Breaks first ({below}): {first.upper()}, at `{param}` = {point['value']:g}"
                     + (f"; then {rest}" if rest else "")
                     + (f". Not shown to break in the range: {', '.join(held(p) for p in intact)}." if intact else "."))
    else:
        lines.append(f"- No model was shown to break in the range ({below}): {', '.join(held(p) for p in intact)}.")
    floor = brk["points"].get("straight")
    if floor:
        floor_text = f"falls below the expert from {floor['value']:g} on."
    elif undecided.get("straight"):
        floor_text = (f"is not shown to fall below the expert: no interval at {len(undecided['straight'])} of "
                      f"{len(values)} values (too few episodes, or all alike over fewer than {sign_test_min_pairs()}).")
    else:
        floor_text = "never falls below the expert here: these episodes cannot separate driving from not steering."

    lines.append("- Zero steering (the floor) " + floor_text)
    for fusion, by_metric in summary["fusion_better_than_both"].items():
        parts = [f"{metric_rule(m).label} at {_values_text(v)}" for m, v in by_metric.items() if v]
        open_ = [f"{metric_rule(m).label} at {len(v)}" for m, v in summary.get("fusion_undecided", {}).get(fusion, {}).items()
                 if v]
        lines.append(f"- {fusion.upper()} better than both APS and DVS (paired, 95 % intervals excluding 0): "
                     + ("; ".join(parts) if parts else "at no value")
                     + (f" (no interval for a comparison: {', '.join(open_)} of {len(values)} values)" if open_ else "")
                     + ".")
    return lines + [""]


def stale_sweep_policies(summary: dict, results: dict, sweeps_dir: Path) -> list[str]:
    """The sweep's learned policies whose episodes were driven with other weights than the
    checkpoints in the study's tables (their policy fingerprints differ: the checkpoint was
    retrained after the sweep ran). A normal `reproduce` redrives them; a report written from
    stores alone must say so rather than put two sets of weights side by side unmarked."""
    stale = []
    for name in summary.get("policies", []):
        path = sweeps_dir / summary["sweep"] / "closed_loop" / f"{name}.json"
        if name not in results or not path.exists():
            continue
        driven = load_json(path, "rerun the sweep").get("policy_fp")
        if driven != results[name].get("policy_fp"):
            stale.append(name)
    return stale


def sweeps_section(summaries: list[dict] | None, results: dict | None = None, sweeps_dir: Path | None = None) -> list[str]:
    """RQ2 from the dose-response curves (results/sweeps/*/summary.json), each marked where its
    learned policies were driven with earlier checkpoints than the tables'."""
    if not summaries:
        return []
    wins = sum(bool(v) for s in summaries for by in s["fusion_better_than_both"].values() for v in by.values())
    lines = ["## When does fusion beat a single sensor? (RQ2, from the sweeps)", "",
             "Each sweep varies one stressor of a base condition, and every policy drives the same seeds at every value "
             "(`gefu-sim sweep`, gefu_sim/sweep/). A model *breaks* at the first value where its paired difference to "
             "the expert on the breaking metric (same seeds) lies wholly beyond the margin on the worse side; fusion is "
             "*better than both* single sensors where its paired differences to APS and to DVS both exclude 0 in its "
             "favour. A value whose pairs give no interval (fewer than 2, or all alike over fewer than "
             f"{sign_test_min_pairs()}) decides "
             f"neither. Over the {len(summaries)} sweeps, fusion is better than both single sensors on "
             f"{wins} (sweep, model, metric) combinations" + (" — at this size none is shown." if not wins else "."), ""]
    for summary in summaries:
        stale = stale_sweep_policies(summary, results, sweeps_dir) if results and sweeps_dir else []
        if summary.get("definition_changed"):
            lines += [f"*The `{summary['sweep']}` sweep was driven under an earlier definition "
                      f"({', '.join(summary['definition_changed'])} "
                      f"{'differs' if len(summary['definition_changed']) == 1 else 'differ'} from "
                      f"`sweeps/{summary['sweep']}.toml` now); "
                      "`gefu-sim reproduce` redrives it.*", ""]
        if summary.get("settings_changed"):
            lines += [f"*In the `{summary['sweep']}` sweep, the episodes of {', '.join(summary['settings_changed'])} "
                      "were driven under other episode settings than today's code runs (the scenario, the intervention "
                      "rule, or the rollout's or simulator's version has changed since); `gefu-sim reproduce` "
                      "redrives them.*", ""]
        if stale:
            lines += [f"*In the `{summary['sweep']}` sweep, the episodes of {', '.join(stale)} were driven with earlier "
                      "checkpoints than the tables above (their policy fingerprints differ); `gefu-sim reproduce` "
                      "redrives them.*", ""]
        lines += _sweep_lines(summary)
    return lines
