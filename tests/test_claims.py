"""claims.json: built from store-like rows, validated, and put into sentences that follow the numbers."""

import copy
import json
import re

import numpy as np
import pytest

from gefu_sim.evaluation.claims import ClaimSpec, build_claims, claim_sentence, default_claim_specs, validate_claims

CONDITIONS = ("day", "night", "stop_and_go")
EPISODE_SEEDS = range(100, 108)
TRAINING_SEEDS = (0, 1, 2)
# Mean |offset| m of each policy per condition: APS lost at night, DVS lost in stop-and-go,
# CMB and DBL alike (so their comparison is undecided or equivalent), the expert best.
OFFSET_M = {
    "aps": {"day": 0.10, "night": 0.40, "stop_and_go": 0.12},
    "dvs": {"day": 0.11, "night": 0.12, "stop_and_go": 0.45},
    "cmb": {"day": 0.10, "night": 0.13, "stop_and_go": 0.13},
    "dbl": {"day": 0.10, "night": 0.13, "stop_and_go": 0.13},
    "expert": {"day": 0.03, "night": 0.03, "stop_and_go": 0.03},
    "straight": {"day": 0.60, "night": 0.60, "stop_and_go": 0.60},
}


def _rows(seed: int = 0) -> dict[str, list[dict]]:
    rng = np.random.default_rng(seed)
    out = {}
    for policy, by_condition in OFFSET_M.items():
        seeds = TRAINING_SEEDS if policy in ("aps", "dvs", "cmb", "dbl") else (None,)  # expert and straight: no training
        out[policy] = []
        for c in CONDITIONS:
            for s in EPISODE_SEEDS:
                road = 0.02 * np.sin(s)  # what every policy shares on one road: pairing removes it
                for t in seeds:
                    off = max(0.0, by_condition[c] + road + 0.01 * rng.standard_normal())
                    row = {"policy": policy, "scenario": c, "seed": s, "mean_abs_offset_m": off,
                           "autonomy_pct": 100.0 - 50.0 * off + rng.standard_normal()}
                    if t is not None:
                        row["training_seed"] = t
                    out[policy].append(row)
    return out


@pytest.fixture(scope="module")
def claims() -> dict:
    return build_claims(_rows())


def _entry(claims: dict, claim_id: str) -> dict:
    return next(e for e in claims["claims"] if e["id"] == claim_id)


def test_claims_round_trip_through_json_and_validate(claims):
    again = json.loads(json.dumps(claims, allow_nan=False))  # strict JSON: no NaN or inf anywhere
    validate_claims(again)
    assert again["training_seeds"] == [0, 1, 2]
    assert again["episodes_per_condition"] == {c: len(EPISODE_SEEDS) for c in CONDITIONS}
    assert again == claims  # already JSON-native: lists, not tuples
    rows = _rows()
    rows["expert"] = [r for r in rows["expert"] if not (r["scenario"] == "night" and r["seed"] >= 104)]
    # a seed that only some policies drove is no episode the claims can pair
    assert build_claims(rows)["episodes_per_condition"] == {"day": 8, "night": 4, "stop_and_go": 8}
    # The paper's glare and tunnel claims were not driven here: skipped, each with its reason.
    assert {s["id"].split("/")[1] for s in again["skipped"]} == {"glare", "tunnel"}
    assert len(again["claims"]) + len(again["skipped"]) == len(default_claim_specs(CONDITIONS))


def test_the_papers_claims_come_out_as_built_in(claims):
    night = _entry(claims, "dbl-vs-aps/night/mean_abs_offset_m")
    assert (night["verdict"], night["holds"], night["min_detectable"]) == ("better", True, None)
    assert night["n_pairs"] == len(EPISODE_SEEDS) * len(TRAINING_SEEDS)  # both multi-seed: paired per training seed
    assert night["difference"] == pytest.approx(0.13 - 0.40, abs=0.01) and night["margin"] == 0.02
    assert _entry(claims, "cmb-vs-dvs/stop_and_go/mean_abs_offset_m")["verdict"] == "better"
    assert _entry(claims, "cmb-vs-dbl/night/mean_abs_offset_m")["verdict"] in ("equivalent", "inconclusive")
    ceiling = _entry(claims, "aps-vs-expert/night/autonomy_pct")
    assert ceiling["verdict"] == "worse" and ceiling["holds"] is True
    assert ceiling["n_pairs"] == len(EPISODE_SEEDS)  # the expert has no training seed: model seeds averaged per road
    assert _entry(claims, "expert-vs-straight/day/mean_abs_offset_m")["verdict"] == "better"


def test_seed_spread_and_aggregates_are_reported(claims):
    which = ("aps", "night", "mean_abs_offset_m")
    spread = [s for s in claims["seed_spread"] if (s["policy"], s["condition"], s["metric"]) == which]
    assert len(spread) == 1 and spread[0]["training_seeds"] == [0, 1, 2] and spread[0]["sd"] < 0.02
    offset = next(a for a in claims["aggregates"] if a["metric"] == "mean_abs_offset_m")
    assert offset["conditions"] == list(CONDITIONS) and offset["higher_is_better"] is False
    assert offset["iqm"]["expert"]["ci_high"] < offset["iqm"]["straight"]["ci_low"]
    floor = next(p for p in offset["improvement"] if (p["policy_a"], p["policy_b"]) == ("expert", "straight"))
    assert floor["value"] == 1.0


def test_build_is_deterministic_and_takes_read_rows_mappings():
    specs = [ClaimSpec("c", "cmb beats aps at night", "night", "mean_abs_offset_m", "cmb", "aps", ("better",))]
    rows = _rows()
    as_store = {p: dict(enumerate(rs)) for p, rs in rows.items()}  # store.read_rows gives {key: row}
    assert build_claims(rows, specs) == build_claims(as_store, specs)


def test_missing_policies_and_conditions_are_skipped_with_a_reason():
    rows = _rows()
    del rows["dvs"]
    specs = [ClaimSpec("a", "dvs", "night", "mean_abs_offset_m", "cmb", "dvs", ("better",)),
             ClaimSpec("b", "fog", "fog", "mean_abs_offset_m", "cmb", "aps", ("better",))]
    out = build_claims(rows, specs)
    assert out["claims"] == []
    assert out["skipped"] == [{"id": "a", "reason": "no rows of dvs in night"}, {"id": "b", "reason": "no rows of cmb in fog"}]
    validate_claims(out)


def test_unpaired_rows_are_counted():
    rows = _rows()
    rows["aps"] = [r for r in rows["aps"] if not (r["scenario"] == "night" and r["seed"] == 100)]
    spec = ClaimSpec("x", "cmb beats aps at night", "night", "mean_abs_offset_m", "cmb", "aps", ("better",))
    e = build_claims(rows, [spec])["claims"][0]
    assert (e["n_pairs"], e["n_unpaired_a"], e["n_unpaired_b"]) == ((len(EPISODE_SEEDS) - 1) * 3, 3, 0)


def test_a_model_with_other_training_seeds_is_paired_per_road_not_truncated():
    """Seeds {0, 1, 2} against a model trained on seed 0 alone: each side's seeds are averaged
    per road, so seeds 1 and 2 count instead of being dropped as unpaired."""
    rows = _rows()
    rows["aps"] = [r for r in rows["aps"] if r["training_seed"] == 0]
    spec = ClaimSpec("x", "cmb beats aps at night", "night", "mean_abs_offset_m", "cmb", "aps", ("better",))
    e = build_claims(rows, [spec])["claims"][0]
    assert (e["n_pairs"], e["n_unpaired_a"], e["n_unpaired_b"]) == (len(EPISODE_SEEDS), 0, 0)
    night = [r for r in rows["cmb"] if r["scenario"] == "night"]
    aps = {r["seed"]: r["mean_abs_offset_m"] for r in rows["aps"] if r["scenario"] == "night"}
    per_road = [np.mean([r["mean_abs_offset_m"] for r in night if r["seed"] == s]) - aps[s] for s in EPISODE_SEEDS]
    assert e["difference"] == pytest.approx(np.mean(per_road), abs=1e-12)


def test_a_constant_difference_over_too_few_pairs_is_skipped_with_the_reason():
    """Two roads on which the expert keeps 100 % and zero steering −220 %: a zero-width interval
    from 2 pairs would call it certain; the claim is left undecided, saying why."""
    rows = {"expert": [{"scenario": "day", "seed": s, "autonomy_pct": 100.0} for s in (100, 101)],
            "straight": [{"scenario": "day", "seed": s, "autonomy_pct": -220.0} for s in (100, 101)]}
    spec = ClaimSpec("e", "the expert beats zero steering by day", "day", "autonomy_pct", "expert", "straight", ("better",))
    out = build_claims(rows, [spec])
    assert out["claims"] == []
    assert out["skipped"][0] == {"id": "e", "reason": "all 2 pairs differ by exactly +320.0 points: no spread for a "
                                                      "t-interval, and the sign test needs 6 pairs for one"}
    validate_claims(out)


def _corrupt(claims: dict, **change) -> dict:
    bad = copy.deepcopy(claims)
    bad["claims"][0].update(change)
    return bad


@pytest.mark.parametrize("change, message", [
    (lambda e: {"ci_low": e["difference"] + 0.01}, "does not contain the difference"),
    (lambda e: {"verdict": "maybe"}, "verdict 'maybe' is not one of"),
    (lambda e: {"verdict": "worse", "holds": False}, "does not follow from interval"),
    (lambda e: {"n_pairs": -1}, "pair counts must be"),
    (lambda e: {"n_pairs": 3.5}, "n_pairs = 3.5 is not int"),
    (lambda e: {"min_detectable": 0.1}, "min_detectable must be null"),
    (lambda e: {"holds": False}, "disagrees with verdict"),
    (lambda e: {"expected": ["probably"]}, "expected must list verdicts"),
    (lambda e: {"higher_is_better": 1}, "higher_is_better = 1 is not bool"),
])
def test_corrupted_entries_are_rejected_in_one_line(claims, change, message):
    bad = _corrupt(claims, **change(claims["claims"][0]))
    with pytest.raises(ValueError, match=re.escape(message)) as err:
        validate_claims(bad)
    text = str(err.value)
    assert "\n" not in text and text.startswith(f"claims: claims[0] ({claims['claims'][0]['id']})")


def test_a_minimum_detectable_difference_that_is_not_the_power_solution_is_rejected():
    noisy = {p: [{"scenario": "day", "seed": s, "mean_abs_offset_m": 0.2 + 0.1 * np.sin(3 * s + (p == "aps"))}
                 for s in range(100, 105)] for p in ("cmb", "aps")}
    spec = ClaimSpec("n", "cmb beats aps by day", "day", "mean_abs_offset_m", "cmb", "aps", ("better",))
    out = build_claims(noisy, [spec])
    assert out["claims"][0]["verdict"] == "inconclusive"
    validate_claims(out)
    out["claims"][0]["min_detectable"] *= 2
    with pytest.raises(ValueError, match="is not the power solution for sd"):
        validate_claims(out)


def test_structural_faults_are_rejected(claims):
    missing = copy.deepcopy(claims)
    del missing["claims"][1]["margin"]
    with pytest.raises(ValueError, match=r"claims\[1\] .*missing field\(s\) margin"):
        validate_claims(missing)
    twice = copy.deepcopy(claims)
    twice["claims"].append(copy.deepcopy(twice["claims"][0]))
    with pytest.raises(ValueError, match="appears twice"):
        validate_claims(twice)
    with pytest.raises(ValueError, match="top-level 'claims' must be a list"):
        validate_claims({k: v for k, v in claims.items() if k != "claims"})
    with pytest.raises(ValueError, match="episodes_per_condition"):
        validate_claims({**claims, "episodes_per_condition": {"day": -1}})


def test_claim_sentence_follows_the_verdict_and_the_numbers(claims):
    seen = set()
    for e in claims["claims"]:
        s = claim_sentence(e)
        a, b, v = e["policy_a"], e["policy_b"], e["verdict"]
        seen.add(v)
        assert (f"{a} is better than {b}" in s) == (v == "better")
        assert (f"{a} is worse than {b}" in s) == (v == "worse")
        assert (f"{a} and {b} are equivalent" in s) == (v == "equivalent")
        assert (f"{a} and {b} cannot be told apart" in s) == (v == "inconclusive")
        assert ("80 % power" in s) == (v == "inconclusive")
        dec = 3 if e["metric"].endswith("_m") else 1
        assert f"= {e['difference']:+.{dec}f} " in s and f"CI {e['ci_low']:.{dec}f} to {e['ci_high']:.{dec}f}" in s
        assert f"{e['n_pairs']} pairs" in s
        status = {True: "holds.", False: "does not hold.", None: "is undecided."}[e["holds"]]
        assert s.endswith(f"“{e['claim']}” {status}")
    assert {"better", "worse"} <= seen


def test_claim_sentence_for_each_verdict():
    base = {"id": "x", "claim": "cmb beats aps at night", "condition": "night", "metric": "mean_abs_offset_m",
            "policy_a": "cmb", "policy_b": "aps", "n_pairs": 12, "margin": 0.02, "expected": ["better"]}
    better = claim_sentence({**base, "difference": -0.05, "ci_low": -0.08, "ci_high": -0.02, "verdict": "better",
                             "min_detectable": None, "holds": True})
    assert better == ("At night, cmb is better than aps on mean |offset| (lower is better): cmb − aps = -0.050 m, "
                      "95 % CI -0.080 to -0.020, 12 pairs. The claim “cmb beats aps at night” holds.")
    small = claim_sentence({**base, "difference": -0.01, "ci_low": -0.015, "ci_high": -0.005, "verdict": "equivalent",
                            "min_detectable": None, "holds": False})
    assert "inside the ±0.020 m margin (the interval excludes 0: a real difference, too small to matter)" in small
    same = claim_sentence({**base, "difference": 0.001, "ci_low": -0.01, "ci_high": 0.012, "verdict": "equivalent",
                           "min_detectable": None, "holds": False})
    assert "cmb and aps are equivalent" in same and "inside the ±0.020 m margin" in same and same.endswith("does not hold.")
    unsure = claim_sentence({**base, "difference": -0.02, "ci_low": -0.09, "ci_high": 0.05, "verdict": "inconclusive",
                             "min_detectable": 0.0812, "holds": None})
    assert "cannot be told apart" in unsure and "only a difference of 0.081 m or more would be detected at 80 % power" in unsure
    assert unsure.endswith("is undecided.")


def test_an_ambiguous_store_is_reported_with_the_claim():
    rows = _rows()
    rows["aps"].append(dict(rows["aps"][-1]))  # one (condition, episode, training seed) twice
    spec = ClaimSpec("x", "cmb beats aps in stop-and-go", "stop_and_go", "mean_abs_offset_m", "cmb", "aps", ("better",))
    with pytest.raises(ValueError, match=r"claim x \(cmb = a, aps = b\): policy b: two rows with key"):
        build_claims(rows, [spec])
