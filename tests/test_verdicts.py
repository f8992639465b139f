"""Paired differences, verdicts, pairing, and the rliable-style aggregates, on hand-made rows."""

import math

import numpy as np
import pytest
from scipy import stats

from gefu_sim.evaluation.verdicts import (
    METRIC_RULES,
    aggregate_iqm,
    iqm,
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

OFFSET = METRIC_RULES["mean_abs_offset_m"]
AUTONOMY = METRIC_RULES["autonomy_pct"]


def _noise(n: int, sd: float, seed: int = 0) -> np.ndarray:
    return np.random.default_rng(seed).normal(0.0, sd, n)


def test_clear_improvement_is_better():
    b = 0.3 + _noise(20, 0.05, 1)  # mean |offset| m: lower is better
    a = b - 0.1 + _noise(20, 0.01, 2)
    v = verdict(paired_differences(a, b), OFFSET.margin, OFFSET.higher_is_better)
    assert (v.label, v.min_detectable) == ("better", None)


def test_clear_worsening_is_worse():
    b = 95 + _noise(20, 2.0, 1)  # autonomy %: higher is better
    a = b - 10 + _noise(20, 1.0, 2)
    assert verdict(paired_differences(a, b), AUTONOMY.margin, AUTONOMY.higher_is_better).label == "worse"


def test_direction_follows_the_metric():
    """One interval above zero reads better for a higher-is-better metric, worse for a lower one."""
    d = paired_differences(np.arange(10.0) + 1, np.arange(10.0))
    assert verdict(d, 0.1, True).label == "better" and verdict(d, 0.1, False).label == "worse"


def test_identical_rows_are_equivalent():
    a = 0.2 + _noise(12, 0.05)
    d = paired_differences(a, a.copy())
    assert (d.mean, d.ci_low, d.ci_high, d.sd) == (0.0, 0.0, 0.0, 0.0)
    v = verdict(d, OFFSET.margin, OFFSET.higher_is_better)
    assert (v.label, v.min_detectable) == ("equivalent", None)


def test_the_sign_test_needs_six_pairs_at_95_percent():
    n = sign_test_min_pairs()
    assert n == 6
    assert stats.binomtest(n, n).pvalue <= 0.05 < stats.binomtest(n - 1, n - 1).pvalue


def test_a_constant_difference_over_too_few_pairs_decides_nothing():
    """Autonomy moves in whole interventions, so pairs often differ alike: 100 vs −220 % twice is
    no evidence a t-interval of zero width could claim; six such pairs are (the sign test)."""
    for n in (2, 5):
        d = paired_differences(np.full(n, 100.0), np.full(n, -220.0))
        assert d.mean == 320.0 and d.sd == 0.0 and all(math.isnan(x) for x in (d.ci_low, d.ci_high, d.boot_low, d.boot_high))
        v = verdict(d, AUTONOMY.margin, AUTONOMY.higher_is_better)
        assert (v.label, v.min_detectable) == ("inconclusive", math.inf)
    six = paired_differences(np.full(6, 100.0), np.full(6, -220.0))
    assert (six.ci_low, six.ci_high) == (320.0, 320.0)
    assert verdict(six, AUTONOMY.margin, AUTONOMY.higher_is_better).label == "better"
    ties = paired_differences(np.full(3, 100.0), np.full(3, 100.0))  # at the ceiling together, 3 times
    assert verdict(ties, AUTONOMY.margin, AUTONOMY.higher_is_better).label == "inconclusive"


def test_a_real_difference_inside_the_margin_is_equivalent():
    """The margin is read before zero: a 5 mm gain, however certain, does not make a policy better."""
    b = np.linspace(0.1, 0.3, 30)
    d = paired_differences(b - 0.005 + _noise(30, 0.001), b)
    assert d.ci_high < 0 and d.ci_low > -OFFSET.margin
    assert verdict(d, OFFSET.margin, False).label == "equivalent"
    assert verdict(d, 0.001, False).label == "better"  # the same interval against a tighter margin


def test_noisy_rows_are_inconclusive_and_the_detectable_difference_shrinks_with_n():
    mdds = []
    for n in (6, 24, 96):
        d_m = np.tile([0.1, -0.1], n // 2)  # mean 0, sd ~0.1 m: the interval straddles 0 and the margin
        b = np.full(n, 0.3)
        v = verdict(paired_differences(b + d_m, b), OFFSET.margin, OFFSET.higher_is_better)
        assert v.label == "inconclusive" and math.isfinite(v.min_detectable)
        # from the sample sd of the differences (ddof 1; the population sd would be √(5/6) of it at n = 6)
        assert v.min_detectable == pytest.approx(min_detectable_difference(np.std(d_m, ddof=1), n), rel=1e-9)
        mdds.append(v.min_detectable)
    assert mdds[0] > mdds[1] > mdds[2] > 0
    assert mdds[1] / mdds[2] == pytest.approx(2.0, rel=0.1)  # ~1/√n


def test_t_interval_matches_scipy_ttest_rel():
    a, b = 1.0 + _noise(15, 0.3, 1), 0.9 + _noise(15, 0.3, 2)
    d = paired_differences(a, b)
    ci = stats.ttest_rel(a, b).confidence_interval(0.95)
    assert (d.ci_low, d.ci_high) == pytest.approx((ci.low, ci.high), abs=1e-12)
    assert d.n == 15 and d.sd == pytest.approx(np.std(a - b, ddof=1)) and d.mean == pytest.approx(np.mean(a - b))


def test_bootstrap_interval_is_deterministic_and_close_to_the_t_interval():
    a, b = _noise(50, 1.0, 1), _noise(50, 1.0, 2)
    d1, d2 = paired_differences(a, b, seed=3), paired_differences(a, b, seed=3)
    assert d1 == d2
    assert d1.boot_low < d1.mean < d1.boot_high
    assert (d1.boot_low, d1.boot_high) == pytest.approx((d1.ci_low, d1.ci_high), abs=0.1)


def test_a_shift_equal_up_to_rounding_is_exact_and_every_interval_finite():
    a = np.array([0.1, 0.2, 0.3, 0.7, 0.9, 1.3]) + 0.0
    d = paired_differences(a - 0.2, a)  # −0.2 in every pair, to within float rounding
    assert d.sd == 0.0 and d.ci_low == d.ci_high == d.boot_low == d.boot_high == d.mean == pytest.approx(-0.2)
    few = paired_differences([1.0, 1.0, 1.0, 2.0], [0.0, 0.0, 0.0, 0.0])  # three equal differences and one other
    assert all(math.isfinite(x) for x in (few.boot_low, few.boot_high)) and few.boot_low <= few.mean <= few.boot_high


def test_non_finite_pairs_are_left_out_and_tiny_samples_give_no_interval():
    d = paired_differences([1.0, np.nan, 3.0, 4.0], [0.0, 1.0, np.inf, 3.5])
    assert d.n == 2 and d.mean == pytest.approx(0.75)
    one = paired_differences([1.0], [0.0])
    assert one.n == 1 and math.isnan(one.ci_low)
    v = verdict(one, 0.1, True)
    assert v.label == "inconclusive" and v.min_detectable == math.inf


def test_min_detectable_difference_is_the_exact_power_solution():
    # G*Power (paired t, two-tailed α = 0.05, power 0.8, n = 10): effect size dz = 0.996.
    assert min_detectable_difference(1.0, 10) == pytest.approx(0.996, abs=1e-3)
    assert min_detectable_difference(0.5, 10) == pytest.approx(0.5 * min_detectable_difference(1.0, 10))
    approx = (stats.t.ppf(0.975, 49) + stats.t.ppf(0.8, 49)) / math.sqrt(50)
    assert min_detectable_difference(1.0, 50) == pytest.approx(approx, rel=0.01)
    assert math.isfinite(min_detectable_difference(1.0, 2))  # df = 1: scipy's NaN tail handled
    assert min_detectable_difference(1.0, 1) == math.inf and min_detectable_difference(0.0, 5) == 0.0


def test_every_margin_is_positive_and_unknown_metrics_are_named():
    assert all(r.margin > 0 for r in METRIC_RULES.values())
    with pytest.raises(ValueError, match="no equivalence margin for metric 'bogus'"):
        metric_rule("bogus")


def _row(scenario, seed, value, **extra):
    return {"scenario": scenario, "seed": seed, "autonomy_pct": value, **extra}


def test_pairing_drops_and_counts_unmatched_rows():
    rows_a = [_row("night", s, float(s)) for s in (1, 2, 3, 4, 5)]
    rows_b = [_row("night", s, 10.0 * s) for s in (8, 5, 4, 3, 6, 7)]  # other order: pairing sorts by key
    p = pair_rows(rows_a, rows_b, ("scenario", "seed"))
    assert p.keys == (("night", 3), ("night", 4), ("night", 5))
    assert (p.unpaired_a, p.unpaired_b) == (2, 3)
    a, b = p.values("autonomy_pct")
    assert a.tolist() == [3.0, 4.0, 5.0] and b.tolist() == [30.0, 40.0, 50.0]


def test_pairing_rejects_ambiguous_keys_and_missing_fields():
    with pytest.raises(ValueError, match="two rows with key"):
        pair_rows([_row("day", 1, 1.0, training_seed=0), _row("day", 1, 2.0, training_seed=1)], [], ("scenario", "seed"))
    with pytest.raises(ValueError, match="no key field 'training_seed'"):
        pair_rows([_row("day", 1, 1.0)], [], ("scenario", "seed", "training_seed"))


def test_mean_over_training_seeds_gives_one_row_per_episode():
    rows = [_row("day", 1, v, training_seed=t) for t, v in enumerate((90.0, 92.0, 94.0))] + [_row("day", 2, 80.0)]
    out = mean_over_training_seeds(rows, ["autonomy_pct"])
    assert out == [{"scenario": "day", "seed": 1, "autonomy_pct": 92.0}, {"scenario": "day", "seed": 2, "autonomy_pct": 80.0}]


def test_training_seed_spread_per_condition():
    rows = [_row(c, s, base + t, training_seed=t) for c, base in (("day", 90.0), ("night", 50.0))
            for t in (0, 1, 2) for s in (1, 2)]
    spread = training_seed_spread(rows + [_row("fog", 1, 1.0, training_seed=0)], "autonomy_pct")
    assert [s.condition for s in spread] == ["day", "night"]  # fog: one seed, no spread
    day = spread[0]
    assert day.training_seeds == (0, 1, 2) and day.seed_means == (90.0, 91.0, 92.0)
    assert (day.mean, day.sd, day.low, day.high) == (91.0, 1.0, 90.0, 92.0)


def test_score_matrix_is_runs_by_conditions_and_rejects_ragged_ones():
    rows = [_row(c, s, 10 * i + s, training_seed=t) for i, c in enumerate(("day", "night")) for t in (0, 1) for s in (1, 2)]
    m = score_matrix(rows, "autonomy_pct", ["night", "day"])
    assert m.shape == (4, 2) and m[:, 0].tolist() == [11, 12, 11, 12] and m[:, 1].tolist() == [1, 2, 1, 2]
    with pytest.raises(ValueError, match="same number"):
        score_matrix(rows[:-1], "autonomy_pct", ["day", "night"])


def test_iqm_is_the_quartile_trimmed_mean():
    scores = np.array([[0.0, 100.0], [1.0, 2.0], [3.0, 4.0], [5.0, -50.0]])  # 8 values: drop 2 each end
    assert iqm(scores) == pytest.approx(np.mean([1.0, 2.0, 3.0, 4.0]))


def test_dominating_policy_has_probability_of_improvement_one():
    rng = np.random.default_rng(0)
    good, bad = 90 + rng.random((9, 4)), 50 + rng.random((9, 4))  # runs × conditions, autonomy %
    p = probability_of_improvement(good, bad, reps=300)
    assert (p.value, p.ci_low, p.ci_high) == (1.0, 1.0, 1.0)
    assert probability_of_improvement(bad, good, reps=300).value == 0.0
    assert probability_of_improvement(bad, good, higher_is_better=False, reps=300).value == 1.0  # e.g. offsets
    est = aggregate_iqm({"good": good, "bad": bad}, reps=500)
    assert est["bad"].ci_high < est["good"].ci_low
    assert est["good"].ci_low <= est["good"].value <= est["good"].ci_high


def test_probability_of_improvement_is_rliables_mann_whitney_definition():
    rng = np.random.default_rng(1)
    x, y = rng.integers(0, 4, (6, 3)).astype(float), rng.integers(0, 4, (5, 3)).astype(float)  # ties on purpose
    want = np.mean([stats.mannwhitneyu(x[:, t], y[:, t], alternative="greater").statistic / 30 for t in range(3)])
    p = probability_of_improvement(x, y, reps=200)
    assert p.value == pytest.approx(want) and p.ci_low <= p.value <= p.ci_high
    assert probability_of_improvement(x, x, reps=50).value == 0.5


def test_aggregates_are_deterministic_and_independent_of_the_other_policies():
    rng = np.random.default_rng(2)
    a, b = rng.random((6, 3)), rng.random((6, 3))
    assert aggregate_iqm({"a": a, "b": b}, reps=300)["a"] == aggregate_iqm({"a": a}, reps=300)["a"]
    assert probability_of_improvement(a, b, reps=200, seed=4) == probability_of_improvement(a, b, reps=200, seed=4)


def test_inputs_are_not_mutated():
    a, b = _noise(10, 1.0, 1), _noise(10, 1.0, 2)
    a0, b0 = a.copy(), b.copy()
    paired_differences(a, b)
    probability_of_improvement(a.reshape(5, 2), b.reshape(5, 2), higher_is_better=False, reps=50)
    assert np.array_equal(a, a0) and np.array_equal(b, b0)
