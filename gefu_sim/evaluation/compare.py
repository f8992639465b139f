"""`gefu-sim compare`: the closed-loop results of several policies side by side."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from gefu_sim.atomic import atomic_path, atomic_write_text
from gefu_sim.config import load_json
from gefu_sim.errors import UserError
from gefu_sim.evaluation.closed_loop_metrics import HEADLINE_TITLES

METRICS = tuple(HEADLINE_TITLES.items())  # the closed loop's headline


def load_results(names: list[str], out_dir: Path) -> dict[str, dict]:
    results = {}
    for name in names:
        path = out_dir / f"{name}.json"
        if not path.exists():
            raise UserError(f"no closed-loop results for {name} ({path}); run `gefu-sim evaluate --policy {name}` first")
        results[name] = load_json(path, f"rerun `gefu-sim evaluate --policy {name}` to rewrite it")
        if not isinstance(results[name], dict) or not isinstance(results[name].get("intervals"), dict):
            raise UserError(f"{path}: not a closed-loop result (no per-scenario intervals); rerun "
                            f"`gefu-sim evaluate --policy {name}` to rewrite it")
    return results


def _driven(result: dict, scenario: str) -> tuple:
    """What a result's episodes of one scenario were: (seeds, seconds, settings fingerprint)."""
    seeds = sorted(int(r["seed"]) for r in result.get("per_episode", []) if r.get("scenario") == scenario)
    return seeds, result.get("seconds"), (result.get("settings_fp") or {}).get(scenario)


def check_paired(results: dict[str, dict], scenarios) -> None:
    """Side by side, policies must have driven the same episodes: per scenario the same seeds,
    episode length and settings (scenario content, intervention rule, rollout and simulator
    versions). Else the table would compare different roads; a UserError names the first pair.
    A policy that did not drive a scenario leaves its cells empty."""
    for s in scenarios:
        drove = {name: _driven(r, s) for name, r in results.items() if _driven(r, s)[0]}
        if not drove:
            continue
        first, want = next(iter(drove.items()))
        for name, got in drove.items():
            if got != want:
                shown = {"seeds": lambda v: str(v[0]), "seconds": lambda v: f"{v[1]} s",
                         "settings": lambda v: v[2] or "none recorded"}
                what = [k for k, a, b in zip(shown, want, got) if a != b]
                detail = "; ".join(f"{k} {shown[k](want)} against {shown[k](got)}" for k in what)
                raise UserError(f"{first} and {name} drove different {s} episodes ({detail}); evaluate them with the "
                                f"same --scenarios, --episodes, --seed and --seconds (and today's code) to compare them")


def compare(names: list[str], out_dir: Path, scenarios=None, stem: str = "compare") -> dict:
    """out_dir/<stem>.md (table) and <stem>.png (bars with 95 % intervals) of the named
    policies' results over `scenarios` (default: those in the first policy's results)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    results = load_results(names, out_dir)
    scenarios = list(scenarios or next(iter(results.values()))["intervals"])
    check_paired(results, scenarios)
    lines = ["| scenario | metric | " + " | ".join(names) + " |", "|---|---|" + "---|" * len(names)]
    for s in scenarios:
        for key, title in METRICS:
            cells = []
            for n in names:
                m = results[n]["intervals"].get(s, {}).get(key)
                cells.append("" if m is None else f"{m['mean']:.2f}" + (f" ± {(m['hi'] - m['lo']) / 2:.2f}"
                                                                        if np.isfinite(m["lo"]) else ""))
            lines.append(f"| {s} | {title} | " + " | ".join(cells) + " |")
    table = "\n".join(lines)
    md = out_dir / f"{stem}.md"
    atomic_write_text(md, "# Closed-loop comparison\n\nMean over episodes ± half-width of the 95 % t-interval.\n\n"
                      + table + "\n")

    fig, axes = plt.subplots(len(METRICS), 1, figsize=(max(8, 1.4 * len(scenarios) * len(names) / 3), 2.4 * len(METRICS)),
                             sharex=True)
    width = 0.8 / len(names)
    x = np.arange(len(scenarios))
    for ax, (key, title) in zip(axes, METRICS):
        for j, n in enumerate(names):
            ms = [results[n]["intervals"].get(s, {}).get(key, {"mean": np.nan, "lo": np.nan, "hi": np.nan}) for s in scenarios]
            mean = np.array([m["mean"] for m in ms])
            err = np.array([(m["hi"] - m["lo"]) / 2 for m in ms])
            ax.bar(x + (j - (len(names) - 1) / 2) * width, mean, width, yerr=np.nan_to_num(err), capsize=2, label=n)
        ax.set_ylabel(title, fontsize=8)
    axes[0].legend(ncol=len(names), fontsize=7, loc="lower right")
    axes[-1].set_xticks(x, scenarios)
    fig.tight_layout()
    png = out_dir / f"{stem}.png"
    with atomic_path(png) as tmp_png:
        fig.savefig(tmp_png, dpi=90)
    plt.close(fig)
    return {"table": table, "md": str(md), "png": str(png)}
