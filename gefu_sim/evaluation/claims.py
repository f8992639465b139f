"""The study's claims as data: each one a paired comparison with its numbers and verdict.

`build_claims` turns per-episode store rows (per policy) into a `results/claims.json`-style dict;
`validate_claims` checks such a dict (types, verdicts that follow from their intervals);
`claim_sentence` is the one English sentence the report prints for an entry, so a test can hold
the prose to the numbers. The statistics live in `verdicts`; this module only arranges them.

Schema (top level): training_seeds [int], episodes_per_condition {condition: int}, claims [entry],
skipped [{id, reason}], seed_spread [{policy, condition, metric, training_seeds, seed_means, mean,
sd, low, high}], aggregates [{metric, higher_is_better, conditions, iqm {policy: {value, ci_low,
ci_high}}, improvement [{policy_a, policy_b, value, ci_low, ci_high}]}]. An entry: see `ENTRY_TYPES`.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass

from gefu_sim.evaluation.verdicts import (
    CONDITION_FIELD,
    EPISODE_SEED_FIELD,
    TRAINING_SEED_FIELD,
    VERDICTS,
    PairedDifference,
    aggregate_iqm,
    mean_over_training_seeds,
    metric_rule,
    min_detectable_difference,
    pair_rows,
    paired_differences,
    probability_of_improvement,
    score_matrix,
    sign_test_min_pairs,
    training_seed_spread,
    verdict,
)

# Offset first: autonomy saturates at 100 % in the gentle conditions, where the offset still ranks.
DEFAULT_METRICS = ("mean_abs_offset_m", "autonomy_pct")
FUSION = ("cmb", "dbl")
MODELS = ("aps", "dvs", "cmb", "dbl")
# The condition of a claim pooled over all the study's conditions: episodes still pair by
# (condition, seed), so the condition-to-condition spread both policies share cancels.
POOLED = "all"
POOLED_PAIRS = (("cmb", "aps"), ("dbl", "aps"), ("cmb", "dvs"), ("dbl", "dvs"), ("cmb", "dbl"))
WHERE = {POOLED: "over all conditions",
         "day": "by day", "dusk": "at dusk", "night": "at night", "tunnel": "in the tunnel", "glare": "in glare",
         "fog": "in fog", "stop_and_go": "in stop-and-go traffic", "fast": "at high speed",
         "racetrack": "on the racetrack", "lane_keeping": "on the lane-keeping track"}


# An entry's `holds` in words, after "the claim".
HOLDS = {True: "holds", False: "does not hold", None: "is undecided"}


def where(condition: str) -> str:
    return WHERE.get(condition, f"in {condition}")


@dataclass(frozen=True)
class ClaimSpec:
    """One comparison to decide: policy_a vs policy_b on `metric` in `condition`. `expected`: the
    verdicts (from a's side) under which the claim holds."""

    id: str
    claim: str
    condition: str
    metric: str
    policy_a: str
    policy_b: str
    expected: tuple[str, ...]


def _spec(a: str, b: str, condition: str, metric: str, claim: str, expected: tuple[str, ...]) -> ClaimSpec:
    return ClaimSpec(f"{a}-vs-{b}/{condition}/{metric}", claim, condition, metric, a, b, expected)


def default_claim_specs(conditions: Sequence[str], metrics: Sequence[str] = DEFAULT_METRICS) -> tuple[ClaimSpec, ...]:
    """The paper's claims, closed loop — fusion beats APS in bad light and DVS in static scenes,
    CMB is at least as good as DBL everywhere — per condition and pooled over them (POOLED),
    plus the table's floor and ceiling in every condition: the expert beats zero steering (else
    the condition cannot rank anything) and no model beats the privileged expert (else
    something leaks or the expert is weak)."""
    specs = []
    for m in metrics:
        for c in ("night", "glare", "tunnel"):
            specs += [_spec(f, "aps", c, m, f"fusion ({f}) beats aps {where(c)}", ("better",)) for f in FUSION]
        specs += [_spec(f, "dvs", "stop_and_go", m, f"fusion ({f}) beats dvs {where('stop_and_go')}", ("better",))
                  for f in FUSION]
        for c in conditions:
            specs.append(_spec("cmb", "dbl", c, m, f"cmb drives at least as well as dbl {where(c)}", ("better", "equivalent")))
            specs += [_spec(p, "expert", c, m, f"{p} drives no better than the expert {where(c)}", ("worse", "equivalent"))
                      for p in MODELS]
            specs.append(_spec("expert", "straight", c, m, f"the expert beats zero steering {where(c)}", ("better",)))
        for a, b in POOLED_PAIRS:
            claim, expected = ((f"cmb drives at least as well as dbl {where(POOLED)}", ("better", "equivalent"))
                               if (a, b) == ("cmb", "dbl") else (f"fusion ({a}) beats {b} {where(POOLED)}", ("better",)))
            specs.append(_spec(a, b, POOLED, m, claim, expected))
    return tuple(specs)


def _rows(rows) -> list[Mapping]:
    """A policy's rows as a list: accepts a list of dicts or `store.read_rows`' {key: row}."""
    return list(rows.values()) if isinstance(rows, Mapping) else list(rows)


def _conditions(rows_by_policy: Mapping[str, list[Mapping]]) -> list[str]:
    seen: dict[str, None] = {}
    for rows in rows_by_policy.values():
        for r in rows:
            seen.setdefault(r[CONDITION_FIELD], None)
    return list(seen)


def _compare(rows_a: list[Mapping], rows_b: list[Mapping], metric: str):
    """Pairing of two policies' rows in one condition: by (condition, episode seed, training seed)
    when both sides carry the same training seeds (seed k of one model against seed k of the
    other — independent trainings, so any matching is fair); otherwise each side's training seeds
    are averaged per episode first, so a multi-seed model pairs with the expert's single run of
    that road, or with a model trained on other seeds, without dropping any seed's episodes."""
    def seeds(rows):
        return {r[TRAINING_SEED_FIELD] for r in rows} if all(TRAINING_SEED_FIELD in r for r in rows) else None

    seeds_a = seeds(rows_a)
    if seeds_a is not None and seeds_a == seeds(rows_b):
        return pair_rows(rows_a, rows_b, (CONDITION_FIELD, EPISODE_SEED_FIELD, TRAINING_SEED_FIELD))
    return pair_rows(mean_over_training_seeds(rows_a, [metric]), mean_over_training_seeds(rows_b, [metric]),
                     (CONDITION_FIELD, EPISODE_SEED_FIELD))


def claim_entry(spec: ClaimSpec, rows_a: list[Mapping], rows_b: list[Mapping], *, seed: int = 0) -> dict | str:
    """The claims.json entry of one spec from the two policies' rows in its condition, or the
    reason it cannot be decided (a str)."""
    rule = metric_rule(spec.metric)
    for name, rows in ((spec.policy_a, rows_a), (spec.policy_b, rows_b)):
        if not rows:
            return f"no rows of {name} in {spec.condition}"
    try:
        pairing = _compare(rows_a, rows_b, spec.metric)
    except ValueError as err:  # name the comparison, so a bad store is found from the message alone
        raise ValueError(f"claim {spec.id} ({spec.policy_a} = a, {spec.policy_b} = b): {err}") from None
    diff = paired_differences(*pairing.values(spec.metric), seed=seed)
    if diff.n < 2:
        return f"{diff.n} pair(s) with a finite {spec.metric} (need 2 for an interval)"
    if not math.isfinite(diff.ci_low):
        return (f"all {diff.n} pairs differ by exactly {diff.mean:+.{rule.decimals}f} {rule.unit}: no spread for a "
                f"t-interval, and the sign test needs {sign_test_min_pairs()} pairs for one")
    v = verdict(diff, rule.margin, rule.higher_is_better)
    return {
        "id": spec.id, "claim": spec.claim, "condition": spec.condition, "metric": spec.metric,
        "policy_a": spec.policy_a, "policy_b": spec.policy_b, "higher_is_better": rule.higher_is_better,
        "difference": diff.mean, "ci_low": diff.ci_low, "ci_high": diff.ci_high,
        "boot_low": diff.boot_low, "boot_high": diff.boot_high, "sd": diff.sd,
        "n_pairs": diff.n, "n_unpaired_a": pairing.unpaired_a, "n_unpaired_b": pairing.unpaired_b,
        "verdict": v.label, "min_detectable": v.min_detectable, "margin": rule.margin,
        "expected": list(spec.expected), "holds": _holds(v.label, spec.expected),
    }


def _holds(label: str, expected: Sequence[str]) -> bool | None:
    """True / False, or None while the data cannot decide (inconclusive, not itself expected)."""
    if label in expected:
        return True
    return None if label == "inconclusive" else False


def _aggregates(rows_by_policy: Mapping[str, list[Mapping]], specs: Sequence[ClaimSpec], conditions: Sequence[str],
                seed: int) -> tuple[list[dict], list[dict]]:
    """(aggregates, skipped): per metric, rliable's IQM of each policy and P(improvement) of each
    compared pair, over the conditions every policy drove (tasks), so the aggregates compare."""
    common = [c for c in conditions if all(any(r[CONDITION_FIELD] == c for r in rows) for rows in rows_by_policy.values())]
    out, skipped = [], []
    for metric in dict.fromkeys(s.metric for s in specs):
        rule = metric_rule(metric)
        scores = {}
        for policy, rows in rows_by_policy.items():
            try:
                scores[policy] = score_matrix(rows, metric, common)
            except ValueError as err:
                skipped.append({"id": f"iqm/{policy}/{metric}", "reason": str(err)})
        pairs = dict.fromkeys((s.policy_a, s.policy_b) for s in specs if s.metric == metric
                              and s.policy_a in scores and s.policy_b in scores)
        improvement = []
        for a, b in pairs:
            p = probability_of_improvement(scores[a], scores[b], higher_is_better=rule.higher_is_better, seed=seed)
            improvement.append({"policy_a": a, "policy_b": b, "value": p.value, "ci_low": p.ci_low, "ci_high": p.ci_high})
        iqm = {p: {"value": e.value, "ci_low": e.ci_low, "ci_high": e.ci_high}
               for p, e in aggregate_iqm(scores, seed=seed).items()}
        out.append({"metric": metric, "higher_is_better": rule.higher_is_better, "conditions": list(common),
                    "iqm": iqm, "improvement": improvement})
    return out, skipped


def build_claims(rows_by_policy: Mapping[str, Iterable[Mapping]], specs: Sequence[ClaimSpec] | None = None,
                 conditions: Sequence[str] | None = None, *, seed: int = 0) -> dict:
    """rows_by_policy: {policy: its store rows}. conditions: those to expand the every-condition
    claims over (default: those in the rows, first seen first). Deterministic for a seed."""
    rows_by_policy = {p: _rows(r) for p, r in rows_by_policy.items()}
    conditions = list(conditions) if conditions is not None else _conditions(rows_by_policy)
    specs = default_claim_specs(conditions) if specs is None else specs
    in_condition = {(p, c): [r for r in rows if (r[CONDITION_FIELD] in conditions if c == POOLED
                                                 else r[CONDITION_FIELD] == c)]
                    for p, rows in rows_by_policy.items() for c in {s.condition for s in specs}}
    claims, skipped = [], []
    for spec in specs:
        entry = claim_entry(spec, in_condition.get((spec.policy_a, spec.condition), []),
                            in_condition.get((spec.policy_b, spec.condition), []), seed=seed)
        if isinstance(entry, str):
            skipped.append({"id": spec.id, "reason": entry})
        else:
            claims.append(entry)
    every = [r for rows in rows_by_policy.values() for r in rows]
    # the episodes every policy drove in a condition (the union would count a seed one policy
    # alone drove as one the claims could pair)
    per_policy = [{c: {r[EPISODE_SEED_FIELD] for r in rows if r[CONDITION_FIELD] == c} for c in conditions}
                  for rows in rows_by_policy.values()]
    episodes = {c: len(set.intersection(*(p[c] for p in per_policy))) if per_policy else 0 for c in conditions}
    spread = [{"policy": p, "metric": m, **{k: list(v) if isinstance(v, tuple) else v for k, v in dataclasses.asdict(s).items()}}
              for p, rows in rows_by_policy.items() for m in dict.fromkeys(x.metric for x in specs)
              for s in training_seed_spread(rows, m)]
    aggregates, unranked = _aggregates(rows_by_policy, specs, conditions, seed)
    return {
        "training_seeds": sorted({int(r[TRAINING_SEED_FIELD]) for r in every if TRAINING_SEED_FIELD in r}),
        "episodes_per_condition": episodes,
        "claims": claims,
        "skipped": skipped + unranked,
        "seed_spread": spread,
        "aggregates": aggregates,
    }


# Entry field -> allowed types (bool is not a number here, though Python says it is an int).
_NUMBER = (int, float)
ENTRY_TYPES: Mapping[str, tuple[type, ...]] = {
    "id": (str,), "claim": (str,), "condition": (str,), "metric": (str,), "policy_a": (str,), "policy_b": (str,),
    "higher_is_better": (bool,), "difference": _NUMBER, "ci_low": _NUMBER, "ci_high": _NUMBER,
    "boot_low": _NUMBER, "boot_high": _NUMBER, "sd": _NUMBER, "n_pairs": (int,), "n_unpaired_a": (int,),
    "n_unpaired_b": (int,), "verdict": (str,), "min_detectable": (*_NUMBER, type(None)), "margin": _NUMBER,
    "expected": (list,), "holds": (bool, type(None)),
}
TOP_TYPES: Mapping[str, type] = {"training_seeds": list, "episodes_per_condition": dict, "claims": list,
                                 "skipped": list, "seed_spread": list, "aggregates": list}


def _check_entry(e, where_: str) -> None:
    def fail(msg: str):
        raise ValueError(f"claims: {where_}: {msg}")

    if not isinstance(e, dict):
        fail(f"an entry must be an object, got {type(e).__name__}")
    missing = [k for k in ENTRY_TYPES if k not in e]
    if missing:
        fail(f"missing field(s) {', '.join(missing)}")
    for k, types in ENTRY_TYPES.items():
        bad_bool = isinstance(e[k], bool) and bool not in types
        if bad_bool or not isinstance(e[k], types):
            fail(f"{k} = {e[k]!r} is not {' or '.join(t.__name__ for t in types)}")
    if e["verdict"] not in VERDICTS:
        fail(f"verdict {e['verdict']!r} is not one of {', '.join(VERDICTS)}")
    for k in ("difference", "ci_low", "ci_high", "boot_low", "boot_high", "sd", "margin"):
        if not math.isfinite(e[k]):
            fail(f"{k} = {e[k]} is not finite")
    if e["n_pairs"] < 0 or e["n_unpaired_a"] < 0 or e["n_unpaired_b"] < 0:
        fail("pair counts must be ≥ 0")
    if e["margin"] < 0 or e["sd"] < 0:
        fail("margin and sd must be ≥ 0")
    if not e["ci_low"] <= e["difference"] <= e["ci_high"]:
        fail(f"the interval [{e['ci_low']}, {e['ci_high']}] does not contain the difference {e['difference']}")
    bad = [v for v in e["expected"] if v not in VERDICTS]
    if bad or not e["expected"]:
        fail(f"expected must list verdicts among {', '.join(VERDICTS)}, got {e['expected']!r}")
    mdd = e["min_detectable"]
    if e["verdict"] != "inconclusive" and mdd is not None:
        fail(f"min_detectable must be null for a {e['verdict']} verdict")
    if e["verdict"] == "inconclusive" and (mdd is None or not math.isfinite(mdd) or mdd < 0) and e["n_pairs"] >= 2:
        fail(f"an inconclusive verdict over {e['n_pairs']} pairs needs a finite min_detectable ≥ 0, got {mdd!r}")
    if e["verdict"] == "inconclusive" and e["n_pairs"] >= 2 and e["sd"] > 0:
        expected_mdd = min_detectable_difference(e["sd"], e["n_pairs"])
        if not math.isclose(mdd, expected_mdd, rel_tol=1e-6):
            fail(f"min_detectable = {mdd} is not the power solution for sd {e['sd']} over {e['n_pairs']} pairs "
                 f"({expected_mdd})")
    # The verdict must follow from the numbers under the one rule that made it (n = 0 skips the power solve).
    label = verdict(PairedDifference(e["difference"], e["ci_low"], e["ci_high"], math.nan, math.nan, 0, math.nan),
                    e["margin"], e["higher_is_better"]).label
    if label != e["verdict"]:
        fail(f"verdict {e['verdict']!r} does not follow from interval [{e['ci_low']}, {e['ci_high']}] and margin "
             f"±{e['margin']} (that is {label!r})")
    if e["holds"] != _holds(e["verdict"], e["expected"]):
        fail(f"holds = {e['holds']!r} disagrees with verdict {e['verdict']!r} and expected {e['expected']!r}")


def validate_claims(obj) -> None:
    """Raise ValueError (one line naming the entry and the fault) unless `obj` is a well-formed
    claims dict whose verdicts follow from its numbers."""
    if not isinstance(obj, dict):
        raise ValueError(f"claims: the top level must be an object, got {type(obj).__name__}")
    for k, t in TOP_TYPES.items():
        if not isinstance(obj.get(k), t):
            raise ValueError(f"claims: top-level {k!r} must be a {t.__name__}, got {type(obj.get(k)).__name__}")
    if not all(isinstance(s, int) and not isinstance(s, bool) for s in obj["training_seeds"]):
        raise ValueError(f"claims: training_seeds must be integers, got {obj['training_seeds']!r}")
    for c, n in obj["episodes_per_condition"].items():
        if not isinstance(n, int) or isinstance(n, bool) or n < 0:
            raise ValueError(f"claims: episodes_per_condition[{c!r}] = {n!r} is not an integer ≥ 0")
    ids = set()
    for i, e in enumerate(obj["claims"]):
        label = f"claims[{i}]" + (f" ({e['id']})" if isinstance(e, dict) and isinstance(e.get("id"), str) else "")
        _check_entry(e, label)
        if e["id"] in ids:
            raise ValueError(f"claims: {label}: id {e['id']!r} appears twice")
        ids.add(e["id"])
    for i, s in enumerate(obj["skipped"]):
        if not (isinstance(s, dict) and isinstance(s.get("id"), str) and isinstance(s.get("reason"), str)):
            raise ValueError(f"claims: skipped[{i}] must be an object with string id and reason, got {s!r}")


def _num(x: float, decimals: int) -> str:
    return f"{x:.{decimals}f}"


def claim_sentence(entry: Mapping) -> str:
    """The report's sentence for one entry: what was measured, the verdict in words, and whether
    the claim holds. Numbers are printed at the metric's precision (METRIC_RULES)."""
    rule = metric_rule(entry["metric"])
    a, b, dec, unit = entry["policy_a"], entry["policy_b"], rule.decimals, rule.unit
    place = where(entry["condition"])
    place = place[0].upper() + place[1:]
    label = f"{rule.label} ({'higher' if rule.higher_is_better else 'lower'} is better)"
    numbers = (f"{a} − {b} = {entry['difference']:+.{dec}f} {unit}, 95 % CI {_num(entry['ci_low'], dec)} to "
               f"{_num(entry['ci_high'], dec)}, {entry['n_pairs']} pairs")
    margin = f"±{_num(entry['margin'], dec)} {unit}"
    v = entry["verdict"]
    if v in ("better", "worse"):
        text = f"{place}, {a} is {v} than {b} on {label}: {numbers}"
    elif v == "equivalent":
        real = entry["ci_low"] > 0 or entry["ci_high"] < 0  # significant, yet below the margin
        text = (f"{place}, {a} and {b} are equivalent on {label}: {numbers}, inside the {margin} margin"
                + (" (the interval excludes 0: a real difference, too small to matter)" if real else ""))
    else:
        mdd = entry["min_detectable"]
        power = (f"; only a difference of {_num(mdd, dec)} {unit} or more would be detected at 80 % power"
                 if mdd is not None else "")
        text = f"{place}, {a} and {b} cannot be told apart on {label}: {numbers}{power}"
    return f"{text}. The claim “{entry['claim']}” {HOLDS[entry['holds']]}."

