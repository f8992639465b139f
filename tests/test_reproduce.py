"""The study report: its answers must follow from the numbers it is given."""

import csv
import dataclasses
import json
import re
import sys
from pathlib import Path

import numpy as np
import pytest

from gefu_sim.data.cache import build_cache
from gefu_sim.data.protocol import ProtocolConfig
from gefu_sim.evaluation.closed_loop import DEFAULT_SCENARIOS, TRACK_SCENARIOS
from gefu_sim.report import write_report
from gefu_sim.study import load_study
from gefu_sim.study_store import StageClock

sys.path.insert(0, str(Path(__file__).parent))
from test_data import synthetic_recording  # noqa: E402

RMSE = {"aps": 30.0, "dvs": 25.0, "cmb": 10.0, "dbl": 20.0, "maqueda": 35.0, "pilotnet": 40.0}


def _interval(mean):
    return {"mean": mean, "lo": mean - 0.01, "hi": mean + 0.01}


@pytest.fixture()
def study(tmp_path):
    """A tiny cache plus stage outputs where closed-loop offset grows with open-loop RMSE."""
    for k, cond in enumerate(("night", "stop_and_go")):
        synthetic_recording(tmp_path / f"r{k}.hdf5", seconds=3.0, seed=k, condition=cond)
    cache = tmp_path / "cache.h5"
    build_cache([tmp_path / "r0.hdf5", tmp_path / "r1.hdf5"], cache,
                ProtocolConfig(sequence_s=1.0, train_s=0.7, keep_fraction=1.0), progress=False)
    open_dir = tmp_path / "open_loop" / "sim_quick"
    open_dir.mkdir(parents=True)
    with open(open_dir / "metrics.csv", "w", newline="") as fh:
        w = csv.DictWriter(fh, ["policy", "strategy", "model", "condition", "rmse_deg", "rmse_deg_lo", "rmse_deg_hi", "eva",
                                "eva_lo", "eva_hi", "direction_acc"])
        w.writeheader()
        for p, r in RMSE.items():
            for j, cond in enumerate(("all", "night", "stop_and_go")):
                rmse, eva = r + j, 1 - (r + j) / 100
                w.writerow({"policy": p, "strategy": p, "model": "gefu", "condition": cond, "rmse_deg": rmse,
                            "rmse_deg_lo": rmse - 0.5, "rmse_deg_hi": rmse + 0.5, "eva": eva, "eva_lo": eva - 0.01,
                            "eva_hi": eva + 0.01, "direction_acc": 0.9})
    (tmp_path / "closed_loop").mkdir()
    (tmp_path / "closed_loop" / "compare.md").write_text("# Compare\n\nintro\n\n| policy | autonomy |\n")
    shift = {"night": 1, "stop_and_go": 2}  # as in the open-loop rows above
    results = {p: {"intervals": {sc: {"autonomy_pct": _interval(100.0 - r - shift.get(sc, 0)),
                                      "mean_abs_offset_m": _interval((r + shift.get(sc, 0)) / 100),
                                      "in_lane_pct": _interval(100.0)}
                                 for sc in DEFAULT_SCENARIOS}} for p, r in RMSE.items()}
    # six episodes per condition: the fewest over which a constant difference is decided (the sign test)
    road = {(sc, 100 + e): 0.05 * ((k * 7 + e * 3) % 5) for k, sc in enumerate(DEFAULT_SCENARIOS) for e in range(6)}
    for p, r in RMSE.items():  # per episode: a road difficulty every policy shares; DBL also wobbles ±0.3 m
        wobble = 0.3 if p == "dbl" else 0.0
        results[p]["per_episode"] = [{"scenario": sc, "seed": sd, "mean_abs_offset_m": r / 100 + v + wobble * (-1) ** sd,
                                      "autonomy_pct": 100.0 - r} for (sc, sd), v in road.items()]
    for p in RMSE:  # the tracks: only APS beats not steering on them (and they stay out of the averages)
        for t in TRACK_SCENARIOS:
            results[p]["intervals"][t] = {"autonomy_pct": _interval(-50.0 if p == "aps" else -300.0),
                                          "mean_abs_offset_m": _interval(0.5), "in_lane_pct": _interval(90.0)}
    straight_autonomy = {sc: 100.0 if sc == "fog" else -200.0 if sc in TRACK_SCENARIOS else -50.0
                         for sc in DEFAULT_SCENARIOS + TRACK_SCENARIOS}
    results["straight"] = {"intervals": {sc: {"autonomy_pct": _interval(straight_autonomy[sc]),
                                              "mean_abs_offset_m": _interval(2.0), "in_lane_pct": _interval(50.0)}
                                         for sc in DEFAULT_SCENARIOS + TRACK_SCENARIOS}}
    clock = StageClock(tmp_path / "timings.json", "quick")
    clock.record("data", 120.0)
    clock.record("train dbl", 600.0)
    clock.record("closed loop dbl", 300.0)
    return cache, open_dir, results, clock, tmp_path


def quick_with_tracks():
    """The quick study with highway-env's tracks (the full study drives them; the quick one not)."""
    return dataclasses.replace(load_study("quick"), tracks=TRACK_SCENARIOS)


def _claims(results):
    from gefu_sim.evaluation.claims import build_claims

    return build_claims({p: r["per_episode"] for p, r in results.items() if r.get("per_episode")},
                        conditions=DEFAULT_SCENARIOS)


def test_report_answers_follow_the_numbers(study):
    cache, open_dir, results, clock, root = study
    path = write_report(quick_with_tracks(), cache, open_dir, results, 42.0, "gefu-sim reproduce --profile quick", clock.stages,
                        "test machine", root, ["abc123"], claims=_claims(results))
    text = path.read_text()
    # Offsets rise with RMSE and autonomy falls (two conditions × six models): ρ = +1 and −1.
    assert "Over 12 (model, condition) pairs" in text
    assert "Open loop, CMB has the lowest RMSE (10.0°, EVA 0.90)" in text
    assert "CMB drives best (highest autonomy, ties broken by the smaller offset: autonomy 90 %" in text
    assert "mean abs offset is +1.00" in text and "autonomy -1.00" in text
    assert "CMB ≥ DBL hold?** Open loop: RMSE 10.00° (CMB) vs 20.00° (DBL) — holds" in text
    assert "Caveat: in fog even the zero-steering" in text  # only where it kept 100 %
    # Verdicts from claims.json: CMB's constant 0.20 m / 20-point lead over APS is certain from
    # 6 pairs (the sign test), DBL's ±0.3 m wobble around its 0.10 m lead is not.
    assert ("| night | CMB vs APS | 6 | +20.0 [+20.0, +20.0] — better | -0.200 [-0.200, -0.200] — better | "
            "11.0 vs 31.0 — lower |") in text
    assert "| night | DBL vs APS | 6 | +10.0 [+10.0, +10.0] — better | -0.100 [-0.445, +0.245] — inconclusive |" in text
    assert ("Over these 8 comparisons fusion keeps the car closer to the lane centre in 4, further from it in 0, as "
            "close within the margin in 0, and cannot be told apart in 4;") in text
    # Pooled over conditions, paired by road: a constant shift is certain, and 48 pairs decide DBL's wobble.
    assert "| CMB − APS | 48 | -0.200 [-0.200, -0.200] — better | +20.0 [+20.0, +20.0] — better |" in text
    assert "| CMB − DBL | 48 | -0.100 [-0.188, -0.012] — better |" in text
    assert "Across the 6 models alone" in text and "ρ = +1.00 with offset and -1.00 with autonomy" in text
    assert "| aps | -50.0 | 0.50 | -50.0 | 0.50 |" in text  # transfer table: racetrack, lane_keeping
    assert "On `racetrack` 1 of the 6 GEFU-style models keeps more autonomy than not steering at all (-200 %): APS." in text
    assert "Results produced by commit `abc123`" in text
    assert "| cmb | 10.0 | 0.90 | 89.6 | 0.10 | 100.0 |" in text  # headline: closed loop averaged over conditions
    assert "| straight | – | – | -31.2 | 2.00 | 50.0 |" in text
    assert "on 0.1 minutes of simulated" in text  # two 3 s recordings
    assert "Compute time of the study: 17 min — data 2, training 10, open loop 0, closed loop 5" in text
    assert text.index("## Summary") < text.index("## Setup") < text.index("## Open loop") < text.index("## Reproduction")
    assert "| cmb | 11.0 | 12.0 |" in text  # per-condition open-loop table
    assert "CMB, DBL, DVS, APS" in text  # our open-loop ranking, best first


def test_the_closed_loop_cmb_vs_dbl_answer_is_claims_json_not_seed_0_means(study):
    """The closed-loop half of "CMB ≥ DBL?" is claims.json's pooled verdict over every paired
    episode, whatever seed 0's per-condition means say (here they favour DBL)."""
    from gefu_sim.report import _cell

    cache, open_dir, results, clock, root = study
    for iv in results["dbl"]["intervals"].values():
        iv["autonomy_pct"] = _interval(100.0)
    claims = _claims(results)
    text = write_report(quick_with_tracks(), cache, open_dir, results, 42.0, "gefu-sim reproduce --study quick",
                        clock.stages, "test machine", root, ["abc123"], claims=claims).read_text()
    off, aut = ({e["id"]: e for e in claims["claims"]}[f"cmb-vs-dbl/all/{m}"] for m in ("mean_abs_offset_m", "autonomy_pct"))
    assert "DBL drives best" in text  # seed 0's means, as the summary says
    assert (f"Closed loop, paired over all conditions: mean |offset| CMB − DBL = {_cell(off)}, 48 pairs, the claim holds; "
            f"autonomy CMB − DBL = {_cell(aut)}, 48 pairs, the claim holds.") in text


def test_stage_clock_keeps_earlier_stages_and_resets_on_another_profile(tmp_path):
    clock = StageClock(tmp_path / "t.json", "quick")
    clock.run("train aps", sum, [1, 2])
    assert "train aps" in StageClock(tmp_path / "t.json", "quick").stages
    assert StageClock(tmp_path / "t.json", "paper").stages == {}
    saved = json.loads((tmp_path / "t.json").read_text())
    assert saved["study"] == "quick" and set(saved["commits"]) == {"train aps"}



@pytest.mark.parametrize("text", ["", "{not json", "[1, 2]"])
def test_unreadable_stage_files_are_recomputed_not_a_traceback(tmp_path, capsys, text):
    from gefu_sim.study_store import cached_json as _cached_json

    path = tmp_path / "timings.json"
    path.write_text(text)
    assert _cached_json(path) is None  # a stage cache that cannot be read is stale
    clock = StageClock(path, "quick")  # and the clock starts over instead of failing
    assert clock.stages == {}
    clock.record("data", 1.0)
    assert json.loads(path.read_text())["stages"] == {"data": 1.0}
    if text != "[1, 2]":
        assert "not valid JSON" in capsys.readouterr().out


def test_the_claims_section_follows_claims_json(study):
    """The report prints one sentence per claims.json entry, and each sentence carries its numbers."""
    from gefu_sim.evaluation.claims import build_claims, claim_sentence, validate_claims

    cache, open_dir, results, clock, root = study
    rows = {p: r["per_episode"] for p, r in results.items() if r.get("per_episode")}
    claims = build_claims(rows, conditions=DEFAULT_SCENARIOS)
    validate_claims(claims)
    assert claims["claims"]
    path = write_report(quick_with_tracks(), cache, open_dir, results, 42.0, "gefu-sim reproduce --study quick", clock.stages,
                        "test machine", root, ["abc123"], claims=claims)
    text = path.read_text()
    assert "## Claims, tested on paired episodes" in text
    for entry in claims["claims"]:
        assert f"- {claim_sentence(entry)}" in text
    undecided = [s for s in claims["skipped"] if not s["id"].startswith("iqm/")]  # the floor claims: no straight rows
    assert undecided and f" {len(undecided)} more could not be decided and are listed under `skipped`" in text


def test_the_sensor_table_goes_into_the_report(study):
    from gefu_sim.realism.sensor_table import COLUMNS, format_markdown

    cache, open_dir, results, clock, root = study
    rows = [{key: ("night" if key == "condition" else 1.5 + k) for k, (key, _, _) in enumerate(COLUMNS)}]
    path = write_report(quick_with_tracks(), cache, open_dir, results, 42.0, "gefu-sim reproduce --study quick", clock.stages,
                        "test machine", root, ["abc123"], sensors=rows)
    text = path.read_text()
    assert "## What each condition does to each sensor" in text and format_markdown(rows).strip() in text


def test_the_label_table_goes_into_the_report(study):
    cache, open_dir, results, clock, root = study
    rows = [{"condition": "night", "n": 640, "label_std_deg": 12.3, "road_std_deg": 11.0, "remainder_std_deg": 5.5,
             "road_share": 0.8}]
    path = write_report(quick_with_tracks(), cache, open_dir, results, 42.0, "gefu-sim reproduce --study quick", clock.stages,
                        "test machine", root, ["abc123"], labels=rows)
    assert "| night | 640 | 12.3 | 11.0 | 5.5 | 0.80 |" in path.read_text()


def test_the_sweeps_section_answers_rq2_from_the_summaries(study):
    cache, open_dir, results, clock, root = study
    summary = {"sweep": "illuminance", "description": "light falls", "param": "lighting.ambient",
               "values": [1.0, 0.01, 1e-4], "episodes": 3, "seconds": 10.0, "seed": 100,
               "plots": ["autonomy_pct.png"],
               "breaking": {"metric": "autonomy_pct", "margin": 10.0, "rule": "paired vs expert",
                            "points": {"aps": {"value": 1e-4, "x": 1e-4}, "dvs": {"value": 0.01, "x": 0.01}, "cmb": None,
                                       "straight": {"value": 1.0, "x": 1.0}},
                            "undecided": {"aps": [], "dvs": [], "cmb": [1.0], "straight": []}},
               "fusion_better_than_both": {"cmb": {"mean_abs_offset_m": [1e-4], "autonomy_pct": []}},
               "fusion_undecided": {"cmb": {"mean_abs_offset_m": [], "autonomy_pct": [1.0, 0.01]}}}
    path = write_report(quick_with_tracks(), cache, open_dir, results, 42.0, "gefu-sim reproduce --study quick", clock.stages,
                        "test machine", root, ["abc123"], sweeps=[summary])
    text = path.read_text()
    assert "## When does fusion beat a single sensor? (RQ2, from the sweeps)" in text
    # ordered along the sweep: DVS breaks at the second value, before APS at the third
    assert "Breaks first (autonomy_pct more than 10 below the expert's on paired episodes): DVS, at `lighting.ambient` = " \
           "0.01; then APS at 0.0001. Not shown to break in the range: CMB (no interval at 1 of 3 values)." in text
    assert ("- CMB better than both APS and DVS (paired, 95 % intervals excluding 0): mean |offset| at 0.0001 (no interval "
            "for a comparison: autonomy at 2 of 3 values).") in text
    assert "fusion is better than both single sensors on 1 (sweep, model, metric) combinations." in text


def test_a_sweep_driven_with_earlier_checkpoints_is_marked_in_the_report(study):
    cache, open_dir, results, clock, root = study
    results = {p: {**r, "policy_fp": f"fp-{p}"} for p, r in results.items()}
    driven = root / "sweeps" / "speed" / "closed_loop"
    driven.mkdir(parents=True)
    (driven / "aps.json").write_text(json.dumps({"policy_fp": "fp-aps-before-retraining"}))
    (driven / "dvs.json").write_text(json.dumps({"policy_fp": "fp-dvs"}))
    summary = {"sweep": "speed", "description": "faster", "param": "speed", "values": [30.0, 90.0], "episodes": 2,
               "seconds": 10.0, "seed": 100, "plots": [], "policies": ["aps", "dvs", "expert"],
               "breaking": {"metric": "autonomy_pct", "margin": 10.0, "points": {"aps": None, "dvs": None}},
               "fusion_better_than_both": {}}
    path = write_report(quick_with_tracks(), cache, open_dir, results, 42.0, "gefu-sim reproduce --study quick", clock.stages,
                        "test machine", root, ["abc123"], sweeps=[summary])
    text = path.read_text()
    assert "*In the `speed` sweep, the episodes of aps were driven with earlier checkpoints than the tables above" in text
    (driven / "aps.json").write_text(json.dumps({"policy_fp": "fp-aps"}))  # redriven: no mark
    text = write_report(quick_with_tracks(), cache, open_dir, results, 42.0, "gefu-sim reproduce --study quick",
                        clock.stages, "test machine", root, ["abc123"], sweeps=[summary]).read_text()
    assert "earlier checkpoints" not in text and "earlier definition" not in text
    summary["definition_changed"] = ["set", "open_loop_seconds"]  # the sweep file changed since (gefu-sim report)
    text = write_report(quick_with_tracks(), cache, open_dir, results, 42.0, "gefu-sim reproduce --study quick",
                        clock.stages, "test machine", root, ["abc123"], sweeps=[summary]).read_text()
    assert ("*The `speed` sweep was driven under an earlier definition (set, open_loop_seconds differ from "
            "`sweeps/speed.toml` now); `gefu-sim reproduce` redrives it.*") in text
    summary["settings_changed"] = ["dvs"]  # driven by an older rollout or simulator (gefu-sim report)
    text = write_report(quick_with_tracks(), cache, open_dir, results, 42.0, "gefu-sim reproduce --study quick",
                        clock.stages, "test machine", root, ["abc123"], sweeps=[summary]).read_text()
    assert "*In the `speed` sweep, the episodes of dvs were driven under other episode settings than today's" in text


def test_a_restated_sweep_names_the_policies_driven_under_older_settings(tmp_path, monkeypatch):
    from gefu_sim.evaluation.closed_loop import episode_settings
    from gefu_sim.report_rewrite import restated_sweep
    from gefu_sim.study import load_study, study_sweep
    from gefu_sim.sweep.run import sweep_dirs

    monkeypatch.chdir(tmp_path)
    study = load_study("quick")
    cfg = study_sweep(study, "dvs_noise")
    folder, _ = sweep_dirs(cfg)
    (folder / "closed_loop").mkdir(parents=True)
    today = episode_settings(cfg.scenarios())
    for p in cfg.all_policies:
        fp = today if p != "aps" else dict.fromkeys(today, "0" * 16)  # aps: an older rollout's episodes
        (folder / "closed_loop" / f"{p}.json").write_text(json.dumps({"settings_fp": fp, "per_episode": []}))
    (folder / "summary.json").write_text(json.dumps({"sweep": "dvs_noise"}))
    monkeypatch.setattr("gefu_sim.sweep.results.sweep_verdicts", lambda cfg, closed: {})
    assert restated_sweep(study, "dvs_noise")["settings_changed"] == ["aps"]


def test_the_open_loop_section_shows_the_spread_over_training_seeds(study):
    cache, open_dir, results, clock, root = study
    with open(open_dir / "metrics.csv") as fh:
        first = next(csv.DictReader(fh))  # aps, all
    with open(open_dir / "metrics.csv", "a", newline="") as fh:
        w = csv.DictWriter(fh, list(first))
        for k, r in ((1, 32.0), (2, 34.0)):
            w.writerow({**first, "policy": f"aps_seed{k}", "rmse_deg": r, "eva": 0.5})
    path = write_report(quick_with_tracks(), cache, open_dir, results, 42.0, "gefu-sim reproduce --study quick", clock.stages,
                        "test machine", root, ["abc123"])
    assert "| aps | 0, 1, 2 | 30.0, 32.0, 34.0 | 32.0 ± 2.0 |" in path.read_text()


def _stored_study(study, monkeypatch, machine="machine of the run"):
    """The fixture's outputs laid out as a finished study leaves them in a workspace (results/
    and the data cache), for a study of the fixture's policies; returns (study config, closed)."""
    import shutil

    from gefu_sim import pipeline, report_rewrite
    from gefu_sim.study import load_study

    cache, open_dir, results, clock, root = study
    work = root / "work"
    (work / "results" / "closed_loop").mkdir(parents=True)
    monkeypatch.chdir(work)
    cfg = dataclasses.replace(load_study("quick"), models=tuple(RMSE), baselines=("straight",), training_seeds=(0,),
                              single_seed_models=(), sweeps=())
    plan = cfg.closed_loop
    from gefu_sim.evaluation.closed_loop import episode_settings

    settings = episode_settings(cfg.scenarios)
    closed = {}
    for p, r in results.items():
        closed[p] = {**r, "episodes": plan.episodes, "seed": plan.seed, "seconds": plan.seconds,
                     "scenarios": {sc: {} for sc in cfg.scenarios}, "settings_fp": settings}
        (work / "results" / "closed_loop" / f"{p}.json").write_text(json.dumps(closed[p]))
    shutil.copy(root / "closed_loop" / "compare.md", work / "results" / "closed_loop" / "compare.md")
    shutil.copytree(open_dir, work / "results" / "open_loop" / "sim_quick")
    from gefu_sim.evaluation.metrics import INTERVALS  # scored by today's method: nothing to rescore

    (work / "results" / "open_loop" / "sim_quick" / "stamp.json").write_text(json.dumps({"intervals": INTERVALS}))
    from gefu_sim.reproduce import sensor_stamp

    (work / "results" / "sensors.json").write_text(json.dumps({"stamp": sensor_stamp(cfg), "rows": []}))
    (work / "results" / "timings.json").write_text(json.dumps({"study": "quick", "machine": machine,
                                                               "stages": clock.stages, "commits": {"data": "abc123"}}))
    (work / "data" / "cache").mkdir(parents=True)
    shutil.copy(cache, work / "data" / "cache" / "sim_quick.h5")
    # the real data stage records 16 drives: here the fixture's cache stands in for it
    monkeypatch.setattr(pipeline, "sim_cache_is_current", lambda profile: True)
    monkeypatch.setattr(pipeline, "sim_cache", lambda profile, progress=True: work / "data" / "cache" / f"sim_{profile}.h5")
    monkeypatch.setattr(report_rewrite, "label_stage", lambda s: [])
    return cfg, closed


def test_the_report_is_rewritten_from_the_stored_results_alone(study, monkeypatch):
    """`gefu-sim report`: claims.json and README.md from the stores, with today's statistics, the
    stage clock's machine and commits, and a line saying no stage ran again."""
    from gefu_sim.evaluation.claims import claim_sentence
    from gefu_sim.report_rewrite import rewrite_report
    from gefu_sim.reproduce import study_claims

    cfg, closed = _stored_study(study, monkeypatch)
    path = rewrite_report(cfg)
    text = path.read_text()
    claims = json.loads((path.parent / "claims.json").read_text())
    assert claims == json.loads(json.dumps(study_claims(cfg, closed)))
    assert claims["claims"] and all(f"- {claim_sentence(e)}" in text for e in claims["claims"])
    assert "Machine: machine of the run" in text and "Results produced by commit `abc123`" in text
    assert "This report was rewritten from the stored results by `gefu-sim report --study quick` (no stage ran again)." in text
    assert "Command: `gefu-sim reproduce --study quick`" in text


@pytest.mark.parametrize("damage, message", [
    (lambda w: (w / "results" / "closed_loop" / "dbl.json").unlink(),
     "dbl.json: no stored closed-loop result of dbl; run `gefu-sim reproduce --study quick`, which redoes what is missing"),
    (lambda w: (w / "results" / "closed_loop" / "cmb.json").write_text(json.dumps(
        {**json.loads((w / "results" / "closed_loop" / "cmb.json").read_text()), "episodes_stored": 3,
         "episodes_requested": 16})), "cmb.json: 3 of 16 episodes stored (an interrupted run)"),
    (lambda w: (w / "results" / "closed_loop" / "aps.json").write_text(json.dumps({"episodes": 1, "seed": 100})),
     "aps.json: driven as (episodes, seed, seconds, conditions) = (1, 100, None, []), the study quick asks"),
    (lambda w: (w / "results" / "closed_loop" / "dvs.json").write_text(json.dumps(
        {**json.loads((w / "results" / "closed_loop" / "dvs.json").read_text()), "settings_fp": {"night": "0" * 16}})),
     "dvs.json: driven under other settings than today's in day, dusk, fast, fog, glare, night, stop_and_go, "
     "tunnel (the scenario, the intervention rule, or the rollout's or simulator's version has changed since)"),
    (lambda w: (w / "results" / "sensors.json").write_text("{not json"),
     "sensors.json: no stored sensor table of the study's conditions by today's simulator; run `gefu-sim reproduce"),
    (lambda w: (w / "results" / "sensors.json").write_text(json.dumps(
        {"stamp": {"simulator_version": 3, "conditions": json.loads((w / "results" / "sensors.json").read_text())[
            "stamp"]["conditions"]}, "rows": []})),
     "sensors.json: no stored sensor table of the study's conditions by today's simulator"),
    (lambda w: (w / "results" / "open_loop" / "sim_quick" / "metrics.csv").unlink(),
     "metrics.csv: no stored open-loop metrics; run `gefu-sim reproduce --study quick`"),
])
def test_a_missing_or_mismatched_store_is_named_and_nothing_is_written(study, monkeypatch, damage, message):
    from gefu_sim.errors import UserError
    from gefu_sim.report_rewrite import rewrite_report

    cfg, _ = _stored_study(study, monkeypatch)
    work = Path.cwd()
    damage(work)
    with pytest.raises(UserError, match=re.escape(message)):
        rewrite_report(cfg)
    assert not (work / "results" / "README.md").exists() and not (work / "results" / "claims.json").exists()


def test_a_fault_found_after_the_cheap_checks_still_leaves_every_store_as_it_was(study, monkeypatch):
    """Recordings too old for the labels table fail after the open-loop rescore was decided: the
    metrics it would rewrite, their stamp, the report and the claims are all untouched."""
    from gefu_sim import report_rewrite
    from gefu_sim.errors import UserError
    from gefu_sim.report_rewrite import rewrite_report

    cfg, _ = _stored_study(study, monkeypatch)
    ol = Path.cwd() / "results" / "open_loop" / "sim_quick"
    (ol / "stamp.json").write_text(json.dumps({"aps": "fp"}))  # intervals of another method: a rescore is due
    before = {f: (ol / f).read_bytes() for f in ("metrics.csv", "stamp.json")}

    def old_recordings(_study):
        raise ValueError("test_s50.hdf5: no /gefu/road_steering_wheel_angle (recorded before issue 15; re-record it)")

    monkeypatch.setattr(report_rewrite, "label_stage", old_recordings)
    with pytest.raises(UserError, match=re.escape("recorded before issue 15; re-record it); run `gefu-sim reproduce")):
        rewrite_report(cfg)
    assert {f: (ol / f).read_bytes() for f in before} == before
    assert not (Path.cwd() / "results" / "README.md").exists() and not (Path.cwd() / "results" / "claims.json").exists()


def test_the_report_command_names_the_missing_store_in_one_line(tmp_path, monkeypatch):
    from cli_inprocess import run_main

    monkeypatch.chdir(tmp_path)
    r = run_main("report", "--study", "quick")
    assert r.returncode == 2 and "Traceback" not in r.stderr
    assert r.stderr.strip().count("\n") == 0
    assert "results/closed_loop/aps.json: no stored closed-loop result of aps; run `gefu-sim reproduce --study quick`" in r.stderr


def test_the_report_rescores_open_loop_intervals_made_by_another_method(study, monkeypatch):
    """Metrics whose stamp names another interval method are redone from the stored per-sample
    predictions (no model runs), the point values from those predictions; the stamp then names
    today's method, and a second rewrite leaves them alone."""
    from gefu_sim.evaluation.metrics import INTERVALS
    from gefu_sim.report_rewrite import rewrite_report

    cfg, _ = _stored_study(study, monkeypatch)
    ol = Path.cwd() / "results" / "open_loop" / "sim_quick"
    rng = np.random.default_rng(0)
    n = 200
    y = 10 * np.sin(np.arange(n) / 20)
    cond = np.where(np.arange(n) < n // 2, "night", "stop_and_go")
    for p, r in RMSE.items():
        pred = y + r / 10 * rng.standard_normal(n)
        (ol / f"predictions_{p}.csv").write_text("index,t_s,recording,condition,steering_deg,predicted_deg\n" + "".join(
            f"{k},{0.05 * k:.3f},{int(k >= n // 2)},{cond[k]},{y[k]:.4f},{pred[k]:.4f}\n" for k in range(n)))
    (ol / "stamp.json").write_text(json.dumps({"aps": "fp-of-aps"}))  # written before the block bootstrap
    rewrite_report(cfg)
    with open(ol / "metrics.csv") as fh:
        rows = {(r["policy"], r["condition"]): r for r in csv.DictReader(fh)}
    with open(ol / "predictions_aps.csv") as fh:
        aps = list(csv.DictReader(fh))
    err = np.array([float(r["predicted_deg"]) - float(r["steering_deg"]) for r in aps])
    assert float(rows[("aps", "all")]["rmse_deg"]) == pytest.approx(np.sqrt(np.mean(err**2)), abs=1e-4)
    assert rows[("aps", "night")]["n"] == "100"
    stamp = json.loads((ol / "stamp.json").read_text())
    assert stamp["intervals"] == INTERVALS and stamp["aps"] == "fp-of-aps" and "metrics" in stamp
    written = (ol / "metrics.csv").stat().st_mtime_ns
    rewrite_report(cfg)  # current now: not redone (a redo would write the file again)
    assert (ol / "metrics.csv").stat().st_mtime_ns == written


def test_reproduce_retrains_a_k_frame_model_cut_under_the_old_sequence_rule(tmp_path, monkeypatch):
    """A K-frame checkpoint without today's sequence rule is retrained; a one-frame model, whose
    samples the rule does not touch, and a K-frame one with the rule are kept."""
    from gefu_sim import reproduce
    from gefu_sim.models import train
    from gefu_sim.models.profiles import get_profile
    from gefu_sim.policies.specs import load_policy_spec

    monkeypatch.chdir(tmp_path)
    cfg = dataclasses.replace(load_study("quick"), models=("xu", "aps"), baselines=(), training_seeds=(0,),
                              single_seed_models=(), sweeps=())
    for name in cfg.models:
        path = load_policy_spec(name).checkpoint_path(cfg.profile, training_seed=0)
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_bytes(b"")
    meta = {"seed": 0, "profile": get_profile(cfg.profile).to_dict(), "validation": train.VALIDATION}
    trained = []
    monkeypatch.setattr(reproduce, "read_meta", lambda path: meta)
    monkeypatch.setattr(reproduce, "checkpoint_staleness", lambda *args: None)
    monkeypatch.setattr(train, "train_policy", lambda spec, *args, **kwargs: trained.append(spec.name))
    clock = StageClock(tmp_path / "timings.json", "quick")
    reproduce.train_stage(cfg, tmp_path / "cache.h5", clock)
    assert trained == ["xu"]
    meta["sequences"] = train.SEQUENCES
    trained.clear()
    reproduce.train_stage(cfg, tmp_path / "cache.h5", clock)
    assert trained == []
