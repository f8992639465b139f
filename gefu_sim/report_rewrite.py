"""`gefu-sim report`: the study's claims.json and results/README.md rewritten from what its last
`reproduce` stored — for a fix of the statistics or the prose, which would otherwise cost a
2-hour rerun. Nothing is trained or driven.

Read: the closed-loop results (results/closed_loop/<policy>.json, every training seed's), the
open-loop metrics and per-sample predictions, the sensor table, the sweeps' summaries and
closed-loop results, the stage clock (timings.json), and the data cache the report describes
(built first where it is missing, as `reproduce` would: the same seeds drive the same roads).
Rewritten: results/claims.json and results/README.md; each sweep's summary.json (its breaking
points and fusion wins decided again, by today's rule, from its stored episodes); and, where its
stamp names another interval method than today's, the open-loop metrics.csv and table_ii.md
(from the stored predictions). Every check runs before the first write, so a missing or
mismatched store is one line naming the file and `gefu-sim reproduce` as the fix, and nothing
in results/ changes.
"""

from __future__ import annotations

from pathlib import Path

from gefu_sim.errors import UserError
from gefu_sim.evaluation.closed_loop import episode_settings
from gefu_sim.reproduce import label_stage, sensor_stamp, study_claims
from gefu_sim.study import StudyConfig, load_study
from gefu_sim.study_store import (
    StageClock,
    cached_json,
    log,
    results_dir,
    stage_commits,
    write_claims,
    write_open_loop_stamp,
)


def _fix(study: StudyConfig) -> str:
    return f"run `gefu-sim reproduce --study {study.name}`, which redoes what is missing"


def stored_closed_loop(study: StudyConfig) -> dict[str, dict]:
    """Every policy's and training seed's closed-loop result as the study's last run stored it.
    A missing one, one driven over other episodes than the study names, or one with episodes
    missing (an interrupted run) is a UserError naming the fix: only `reproduce` drives."""
    from gefu_sim.policies.base import seed_name

    plan, out = study.closed_loop, results_dir() / "closed_loop"
    # today's episode settings: a result driven under another scenario content, intervention rule,
    # rollout or simulator version describes another experiment than today's code would run
    today = episode_settings(study.scenarios)
    results = {}
    for name in study.policies:
        for seed in study.seeds_of(name):
            label = seed_name(name, seed)
            path = out / f"{label}.json"
            stored = cached_json(path)
            if stored is None:
                raise UserError(f"{path}: no stored closed-loop result of {label}; {_fix(study)}")
            driven = (stored.get("episodes"), stored.get("seed"), stored.get("seconds"),
                      sorted(stored.get("scenarios", {})))
            wanted = (plan.episodes, plan.seed, plan.seconds, sorted(study.scenarios))
            if driven != wanted:
                raise UserError(f"{path}: driven as (episodes, seed, seconds, conditions) = {driven}, the study "
                                f"{study.name} asks {wanted}; {_fix(study)}")
            stale = sorted(k for k, v in today.items() if (stored.get("settings_fp") or {}).get(k) != v)
            if stale:
                raise UserError(f"{path}: driven under other settings than today's in {', '.join(stale)} (the "
                                f"scenario, the intervention rule, or the rollout's or simulator's version has "
                                f"changed since); {_fix(study)}")
            if stored.get("episodes_stored") != stored.get("episodes_requested"):
                raise UserError(f"{path}: {stored.get('episodes_stored')} of {stored.get('episodes_requested')} "
                                f"episodes stored (an interrupted run); {_fix(study)}")
            results[label] = stored
    return results


def restated_sweep(study: StudyConfig, name: str) -> dict:
    """A sweep's stored summary with its breaking points and fusion wins decided again, by
    today's rule, from its stored closed-loop results (all of its policies'), and the fields of
    its definition that differ from today's sweep file (`definition_changed`)."""
    from gefu_sim.study import study_sweep
    from gefu_sim.sweep.results import definition, sweep_verdicts
    from gefu_sim.sweep.run import sweep_dirs

    cfg = study_sweep(study, name)
    folder, _ = sweep_dirs(cfg)
    summary = cached_json(folder / "summary.json")
    if summary is None:
        raise UserError(f"{folder / 'summary.json'}: sweep {name} has no stored summary; {_fix(study)}")
    closed = {}
    for p in cfg.all_policies:
        path = folder / "closed_loop" / f"{p}.json"
        closed[p] = cached_json(path)
        if closed[p] is None:
            raise UserError(f"{path}: sweep {name} has no stored closed-loop result of {p}; {_fix(study)}")
    changed = [k for k, v in definition(cfg).items() if summary.get(k) != v]
    today = episode_settings(cfg.scenarios())
    outdated = sorted(p for p, r in closed.items() if any((r.get("settings_fp") or {}).get(k) != v for k, v in today.items()))
    return {**summary, **sweep_verdicts(cfg, closed), "definition_changed": changed, "settings_changed": outdated}


def _cache(study: StudyConfig) -> Path:
    """The study's data cache: built where it is missing (the recordings are seeded: the same
    drives), refused where it exists but no longer matches its recordings or protocol (the
    stored results were made from other data than it would describe)."""
    from gefu_sim.pipeline import sim_cache, sim_cache_is_current, sim_dirs

    _, path = sim_dirs(study.profile)
    if path.exists() and not sim_cache_is_current(study.profile):
        raise UserError(f"{path} is out of date with its recordings or protocol, so it is not the data the stored "
                        f"results came from; {_fix(study)}")
    if not path.exists():
        log(f"data ({study.profile}): record and build the cache the report describes")
    return sim_cache(study.profile)


def rewrite_report(study: StudyConfig | str = "quick") -> Path:
    """Rewrite the study's report from its stores (module docstring); returns results/README.md."""
    from gefu_sim.data.cache import Cache
    from gefu_sim.evaluation.metrics import INTERVALS
    from gefu_sim.evaluation.open_loop import rescored, write_metrics
    from gefu_sim.report import write_report
    from gefu_sim.sweep.results import write_summary

    study = load_study(study) if isinstance(study, str) else study
    results = results_dir()
    closed = stored_closed_loop(study)  # the cheap checks first: a missing result fails before any recording
    sensors = cached_json(results / "sensors.json")
    if sensors is None or sensors.get("stamp") != sensor_stamp(study):
        raise UserError(f"{results / 'sensors.json'}: no stored sensor table of the study's conditions by today's "
                        f"simulator; {_fix(study)}")
    sweeps = [restated_sweep(study, name) for name in study.sweeps]
    clock = StageClock(results / "timings.json", study.name)
    if not clock.stages:
        raise UserError(f"{clock.path}: no stage times of the study {study.name}; {_fix(study)}")
    cache_path = _cache(study)
    open_dir = results / "open_loop" / cache_path.stem
    if not (open_dir / "metrics.csv").exists():
        raise UserError(f"{open_dir / 'metrics.csv'}: no stored open-loop metrics; {_fix(study)}")
    stamp = cached_json(open_dir / "stamp.json") or {}
    stale_intervals = stamp.get("intervals") != INTERVALS
    try:
        claims = study_claims(study, closed)
        labels = label_stage(study)
        scored = rescored(open_dir, Cache(cache_path).protocol.window_ms) if stale_intervals else None
    except (ValueError, OSError) as exc:  # an ambiguous store, old recordings, a missing predictions file
        raise UserError(f"{exc}; {_fix(study)}") from None
    # Every check passed: the writes. (A failure from here on is a bug, not bad input.)
    if scored is not None:
        log(f"open loop: intervals again from the stored predictions ({INTERVALS})")
        write_metrics(open_dir, *scored, merge=False)
        write_open_loop_stamp(open_dir, {**stamp, "intervals": INTERVALS})
    command = f"gefu-sim report --study {study.name}"
    path = write_report(study, cache_path, open_dir, closed, 0.0, f"gefu-sim reproduce --study {study.name}",
                        clock.stages, clock.machine or "unknown (not in timings.json)", results,
                        stage_commits(study, clock), claims=claims, sensors=sensors["rows"], labels=labels,
                        sweeps=sweeps, rewritten_by=command)
    write_claims(claims)
    for summary in sweeps:
        write_summary(results / "sweeps" / summary["sweep"], summary)
    log(f"wrote {path}, {results / 'claims.json'} and the sweeps' summaries")
    return path
