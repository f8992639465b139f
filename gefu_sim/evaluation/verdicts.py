"""Whether two policies differ: paired intervals, verdicts, and aggregates across conditions.

Within one condition every policy drives the same (episode seed, training seed) list, so the
comparison is paired: the mean of the per-pair differences a − b, with scipy's t-interval
(`ttest_rel`) and a bootstrap interval over the differences (`scipy.stats.bootstrap`, BCa). A
verdict reads the t-interval against zero and against a per-metric equivalence margin; an
inconclusive one also says how large a difference the same n and spread could have detected.

Across conditions the study reports rliable's (Agarwal et al. 2021) interquartile mean and
probability of improvement, with stratified bootstrap intervals (conditions as tasks, training
seed × episode as runs). The definitions are rliable's, computed with scipy: rliable 1.2.0, the
newest release, cannot be imported beside this project's pins — its `library` module needs
arch < 8, arch 7 fails to import on pandas 3 (which highway-env brings), and arch 8 dropped the
`random_state` argument rliable passes; its bootstrap also draws from the global `np.random`
whatever `random_state` says, which our randomness convention forbids. (Checked against rliable
1.2.0 beside pandas 2.3.3: equal point estimates, intervals within bootstrap noise.)
"""

from __future__ import annotations

import functools
import math
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass
from types import MappingProxyType

import numpy as np
from scipy import optimize, stats

CONFIDENCE = 0.95  # two-sided, so α = 0.05
POWER = 0.80
VERDICTS = ("better", "worse", "equivalent", "inconclusive")
CONDITION_FIELD = "scenario"
EPISODE_SEED_FIELD = "seed"
TRAINING_SEED_FIELD = "training_seed"


@dataclass(frozen=True)
class MetricRule:
    """How one per-episode metric is compared: its equivalence margin (in the metric's unit),
    its direction, and how the report prints it."""

    margin: float
    higher_is_better: bool
    label: str
    unit: str  # of a difference (and of the margin): percentage points for shares
    decimals: int
    why: str


# Equivalence margins: the largest difference that would not change how the car drives in a way
# that matters. Offsets: a 0.024 m rise of SDLP is the driving-research yardstick for impairment
# (the effect of 0.05 % blood alcohol, O'Hanlon / Verster et al.), and the car has only ~1 m of free
# lane each side, so 0.02 m is the smallest change worth claiming. Shares of time or of episodes:
# 2 points — for autonomy (100·(1 − 6 s · interventions / elapsed)) that is one intervention per
# 5 min of driving, PilotNet's reporting resolution. Wheel rate: 5 °/s is about a human driver's
# whole mean steering-wheel rate on a straight highway, so a smaller change is below what a
# passenger notices (our policies run 25–400 °/s, so this margin only decides with tight intervals).
METRIC_RULES: Mapping[str, MetricRule] = MappingProxyType({
    "mean_abs_offset_m": MetricRule(0.02, False, "mean |offset|", "m", 3, "0.024 m SDLP = 0.05 % BAC impairment"),
    "rms_offset_m": MetricRule(0.02, False, "RMS offset", "m", 3, "as mean |offset|"),
    "sdlp_m": MetricRule(0.02, False, "SDLP", "m", 3, "0.024 m SDLP = 0.05 % BAC impairment"),
    "autonomy_pct": MetricRule(2.0, True, "autonomy", "points", 1, "one 6 s intervention per 5 min"),
    "in_lane_pct": MetricRule(2.0, True, "time in lane", "points", 1, "2 points of driving time"),
    "completion_pct": MetricRule(2.0, True, "route completion", "points", 1, "2 points of the route"),
    "offroad": MetricRule(0.05, False, "off-road rate", "episodes", 2, "one episode in 20"),
    "crash": MetricRule(0.05, False, "crash rate", "episodes", 2, "one episode in 20"),
    "steering_smoothness_deg_per_s": MetricRule(5.0, False, "steering-wheel rate", "°/s", 1,
                                                "a human's whole highway wheel rate"),
})


def metric_rule(metric: str) -> MetricRule:
    """The rule of `metric`; a ValueError naming the known ones otherwise."""
    if metric not in METRIC_RULES:
        raise ValueError(f"no equivalence margin for metric {metric!r}; known: {', '.join(METRIC_RULES)}")
    return METRIC_RULES[metric]


@dataclass(frozen=True)
class PairedDifference:
    """Mean of a − b over pairs (metric units) with its 95 % intervals. `ci_*` is scipy's paired
    t-interval, `boot_*` the BCa bootstrap over the differences; both NaN when n < 2. When every
    pair differs alike (sd 0) both are the sign test's: that value from `sign_test_min_pairs`
    pairs on, NaN below."""

    mean: float
    ci_low: float
    ci_high: float
    boot_low: float
    boot_high: float
    n: int
    sd: float  # of the per-pair differences, ddof = 1 (NaN when n < 2)


def paired_differences(a, b, *, n_resamples: int = 9999, seed: int = 0) -> PairedDifference:
    """a, b: shape (n,), one value per pair, same keys in the same order. Pairs where either value
    is not finite (e.g. a direction accuracy with no turns) are left out."""
    a, b = np.asarray(a, float), np.asarray(b, float)
    if a.shape != b.shape or a.ndim != 1:
        raise ValueError(f"paired values need two 1-D arrays of one length, got shapes {a.shape} and {b.shape}")
    keep = np.isfinite(a) & np.isfinite(b)
    a, b = a[keep], b[keep]
    d = a - b
    n = int(d.size)
    if n == 0:
        return PairedDifference(math.nan, math.nan, math.nan, math.nan, math.nan, 0, math.nan)
    mean = float(d.mean())
    if n < 2:
        return PairedDifference(mean, math.nan, math.nan, math.nan, math.nan, 1, math.nan)
    sd = float(d.std(ddof=1))
    # Every pair differs alike (up to rounding of the inputs, e.g. 0.1 − 0.3 vs 0.2 − 0.4; often so
    # for autonomy, which moves in whole interventions): the t-interval would have zero width at
    # any n, a certain verdict from 2 pairs. Distribution-free instead: the sign test's interval
    # of the median difference is that one value once n pairs all on one side of any other value
    # are unlikely enough, and undefined below (no spread to resample either).
    if sd <= 1e-12 * max(1.0, abs(mean)):
        bound = mean if n >= sign_test_min_pairs() else math.nan
        return PairedDifference(mean, bound, bound, bound, bound, n, 0.0)
    ci = stats.ttest_rel(a, b).confidence_interval(CONFIDENCE)
    boot = _bootstrap_interval(d, n_resamples, seed, "BCa")
    if not (math.isfinite(boot.low) and math.isfinite(boot.high)):  # BCa degenerates on a few distinct values
        boot = _bootstrap_interval(d, n_resamples, seed, "percentile")
    return PairedDifference(mean, float(ci.low), float(ci.high), float(boot.low), float(boot.high), n, sd)


@functools.cache
def sign_test_min_pairs(confidence: float = CONFIDENCE) -> int:
    """Fewest pairs whose differences, all on one side of a value, reject it as the median at
    this confidence (scipy's exact two-sided binomial test): 6 at 95 % (p = 2 · 0.5⁶ = 0.031)."""
    n = 1
    while stats.binomtest(n, n, 0.5).pvalue > 1 - confidence:
        n += 1
    return n


def _bootstrap_interval(d: np.ndarray, n_resamples: int, seed: int, method: str):
    return stats.bootstrap((d,), np.mean, n_resamples=n_resamples, confidence_level=CONFIDENCE, method=method,
                           vectorized=True, rng=np.random.default_rng(seed)).confidence_interval


def min_detectable_difference(sd: float, n: int, *, power: float = POWER, confidence: float = CONFIDENCE) -> float:
    """Smallest true mean difference (sd's unit) a two-sided paired t-test at level 1 − confidence
    detects with the given power, for n pairs whose differences have this sd.

    Exact, from the noncentral t: with df = n − 1 and t* its 1 − α/2 quantile, solve for δ
    P(|T| > t*) = power where T ~ nct(df, δ·√n / sd). (The textbook (t* + t_power)·sd/√n is its
    approximation: 14 % low at n = 2, within 1.2 % from n = 5.) inf for n < 2; 0 when sd = 0."""
    if n < 2 or not math.isfinite(sd):
        return math.inf
    if sd == 0.0:
        return 0.0
    df = n - 1
    t_crit = float(stats.t.ppf(1 - (1 - confidence) / 2, df))

    def shortfall(effect: float) -> float:  # effect: δ / sd
        nc = effect * math.sqrt(n)
        # Rejecting with the wrong sign adds a sliver; scipy returns NaN for it at df = 1 and large nc.
        wrong_side = float(stats.nct.cdf(-t_crit, df, nc))
        return float(stats.nct.sf(t_crit, df, nc)) + (wrong_side if math.isfinite(wrong_side) else 0.0) - power

    upper = (t_crit + float(stats.t.ppf(power, df))) / math.sqrt(n)
    while shortfall(upper) < 0:  # the approximation undershoots at tiny n: widen until power is reached
        upper *= 2
    return optimize.brentq(shortfall, 0.0, upper, xtol=1e-10) * sd


@dataclass(frozen=True)
class Verdict:
    label: str  # one of VERDICTS, from a's side: "better" means a is better than b
    min_detectable: float | None  # metric units; only for "inconclusive"


def verdict(diff: PairedDifference, margin: float, higher_is_better: bool) -> Verdict:
    """equivalent when the t-interval lies wholly inside ±margin; else better / worse when it
    excludes 0 (the sign read through the metric's direction); else inconclusive.

    Equivalence is read first: a difference the interval bounds below the margin is too small to
    matter even when it is real (many episodes make tiny differences significant), and calling it
    "better" would let a 2 mm gain carry a claim."""
    lo, hi = diff.ci_low, diff.ci_high
    if math.isfinite(lo) and math.isfinite(hi):
        if -margin <= lo and hi <= margin:
            return Verdict("equivalent", None)
        if lo > 0 or hi < 0:
            return Verdict("better" if (lo > 0) == higher_is_better else "worse", None)
    if diff.sd == 0.0 and diff.n < sign_test_min_pairs():  # no spread, too few pairs: no test at this n decides
        return Verdict("inconclusive", math.inf)
    return Verdict("inconclusive", min_detectable_difference(diff.sd, diff.n))


def _key(row: Mapping, key_fields: Sequence[str]) -> tuple:
    try:
        return tuple(row[f] for f in key_fields)
    except KeyError as err:
        raise ValueError(f"row has no key field {err.args[0]!r} (fields: {', '.join(sorted(row))})") from None


def _by_key(rows: Iterable[Mapping], key_fields: Sequence[str], side: str) -> dict[tuple, Mapping]:
    out: dict[tuple, Mapping] = {}
    for row in rows:
        k = _key(row, key_fields)
        if k in out:  # two episodes under one key: pairing would pick one at random
            raise ValueError(f"policy {side}: two rows with key {dict(zip(key_fields, k))}; add a key field "
                             "that tells them apart (training seed? settings?)")
        out[k] = row
    return out


@dataclass(frozen=True)
class Pairing:
    """Rows of two policies matched by key, in key order; rows without a partner are counted."""

    keys: tuple[tuple, ...]
    rows_a: tuple[Mapping, ...]
    rows_b: tuple[Mapping, ...]
    unpaired_a: int
    unpaired_b: int

    def values(self, metric: str) -> tuple[np.ndarray, np.ndarray]:
        """(a, b): shape (n_pairs,) each, the metric of each pair; NaN where a row lacks it."""
        return (np.array([r.get(metric, math.nan) for r in self.rows_a], float),
                np.array([r.get(metric, math.nan) for r in self.rows_b], float))


def pair_rows(rows_a: Iterable[Mapping], rows_b: Iterable[Mapping], key_fields: Sequence[str]) -> Pairing:
    """Pairs per-episode rows (store rows: dicts) of two policies by the values of `key_fields`,
    e.g. ("scenario", "seed", "training_seed"). Each key must be unique within a policy."""
    a, b = _by_key(rows_a, key_fields, "a"), _by_key(rows_b, key_fields, "b")
    common = sorted(a.keys() & b.keys(), key=repr)  # repr: keys may mix types (None seconds)
    return Pairing(tuple(common), tuple(a[k] for k in common), tuple(b[k] for k in common),
                   len(a) - len(common), len(b) - len(common))


def mean_over_training_seeds(rows: Iterable[Mapping], metrics: Sequence[str],
                             key_fields: Sequence[str] = (CONDITION_FIELD, EPISODE_SEED_FIELD)) -> list[dict]:
    """One row per key (default (condition, episode seed)) holding each metric's mean over the
    rows that share it — the training seeds of one episode — so a multi-seed model pairs with a
    policy that has no training seed (expert, straight). Non-finite values are left out of a mean."""
    groups: dict[tuple, list[Mapping]] = {}
    for row in rows:
        groups.setdefault(_key(row, key_fields), []).append(row)
    out = []
    for k, group in groups.items():
        merged = dict(zip(key_fields, k))
        for m in metrics:
            v = np.array([r.get(m, math.nan) for r in group], float)
            merged[m] = float(v[np.isfinite(v)].mean()) if np.isfinite(v).any() else math.nan
        out.append(merged)
    return out


@dataclass(frozen=True)
class SeedSpread:
    """Spread over training seeds of one policy's per-condition mean of one metric."""

    condition: str
    training_seeds: tuple[int, ...]
    seed_means: tuple[float, ...]  # mean over that seed's episodes, metric units
    mean: float
    sd: float  # across seed means, ddof = 1
    low: float
    high: float


def training_seed_spread(rows: Iterable[Mapping], metric: str) -> list[SeedSpread]:
    """Per condition (in first-seen order), the metric's mean for each training seed and their
    spread; only conditions with ≥ 2 training seeds. The episode-level intervals of
    `paired_differences` do not contain this source of variation, hence it is reported apart."""
    means: dict[str, dict[int, list[float]]] = {}
    for row in rows:
        if TRAINING_SEED_FIELD not in row:
            continue
        v = float(row.get(metric, math.nan))
        if math.isfinite(v):
            means.setdefault(row[CONDITION_FIELD], {}).setdefault(int(row[TRAINING_SEED_FIELD]), []).append(v)
    out = []
    for condition, by_seed in means.items():
        if len(by_seed) < 2:
            continue
        seeds = tuple(sorted(by_seed))
        m = np.array([np.mean(by_seed[s]) for s in seeds])
        out.append(SeedSpread(condition, seeds, tuple(float(x) for x in m), float(m.mean()), float(m.std(ddof=1)),
                              float(m.min()), float(m.max())))
    return out


def score_matrix(rows: Iterable[Mapping], metric: str, conditions: Sequence[str]) -> np.ndarray:
    """shape (runs, tasks): the metric of each run (training seed × episode, in key order) in each
    condition (task), for rliable-style aggregates. Every condition needs the same number of runs."""
    runs: dict[str, list[tuple[tuple, float]]] = {c: [] for c in conditions}
    for row in rows:
        if row[CONDITION_FIELD] in runs:
            order = (row.get(TRAINING_SEED_FIELD, -1), row[EPISODE_SEED_FIELD])
            runs[row[CONDITION_FIELD]].append((order, float(row.get(metric, math.nan))))
    counts = {c: len(v) for c, v in runs.items()}
    if len(set(counts.values())) != 1 or not min(counts.values(), default=0):
        raise ValueError(f"{metric}: each condition needs the same number (≥ 1) of runs, got {counts}")
    return np.array([[v for _, v in sorted(runs[c])] for c in conditions], float).T


@dataclass(frozen=True)
class IntervalEstimate:
    value: float
    ci_low: float  # percentile interval of the stratified bootstrap, CONFIDENCE
    ci_high: float


def iqm(scores: np.ndarray) -> float:
    """rliable's `aggregate_iqm`: the 25 % trimmed mean over all runs and tasks together."""
    return float(stats.trim_mean(np.asarray(scores, float), 0.25, axis=None))


def _resample_runs(scores: np.ndarray, reps: int, rng: np.random.Generator) -> np.ndarray:
    """(reps, runs, tasks): runs drawn with replacement within each task independently — rliable's
    StratifiedBootstrap without task resampling (tasks are the study's fixed conditions)."""
    runs, tasks = scores.shape
    return scores[rng.integers(0, runs, size=(reps, runs, tasks)), np.arange(tasks)]


def _percentile(samples: np.ndarray) -> tuple[float, float]:
    tail = 100 * (1 - CONFIDENCE) / 2
    lo, hi = np.percentile(samples, [tail, 100 - tail])
    return float(lo), float(hi)


def aggregate_iqm(scores_by_policy: Mapping[str, np.ndarray], *, reps: int = 2000, seed: int = 0) -> dict[str, IntervalEstimate]:
    """scores_by_policy: {policy: shape (runs, tasks)} (see `score_matrix`). The IQM of each with a
    95 % stratified-bootstrap interval; each policy's bootstrap starts from `seed` (deterministic,
    and independent of which other policies are passed)."""
    out = {}
    for policy, scores in scores_by_policy.items():
        scores = np.asarray(scores, float)
        boot = _resample_runs(scores, reps, np.random.default_rng(seed)).reshape(reps, -1)
        out[policy] = IntervalEstimate(iqm(scores), *_percentile(stats.trim_mean(boot, 0.25, axis=1)))
    return out


def _improvement(x: np.ndarray, y: np.ndarray) -> np.ndarray:
    """rliable's `probability_of_improvement`: per task P(X > Y) + ½ P(X = Y) over all run pairs
    (the Mann–Whitney U / (runs_x · runs_y) rliable takes from scipy), averaged over tasks.
    x: (..., runs_x, tasks), y: (..., runs_y, tasks) -> shape (...)."""
    gt = (x[..., :, None, :] > y[..., None, :, :]).mean(axis=(-3, -2))
    eq = (x[..., :, None, :] == y[..., None, :, :]).mean(axis=(-3, -2))
    return (gt + 0.5 * eq).mean(axis=-1)


def probability_of_improvement(scores_x: np.ndarray, scores_y: np.ndarray, *, higher_is_better: bool = True,
                               reps: int = 1000, seed: int = 0) -> IntervalEstimate:
    """P(a run of X scores better than one of Y on the same task), averaged over tasks, with a
    95 % bootstrap interval that resamples the runs of X and of Y independently within each task
    (rliable's StratifiedIndependentBootstrap). scores_*: (runs, tasks), tasks in the same order."""
    x, y = np.asarray(scores_x, float), np.asarray(scores_y, float)
    if x.ndim != 2 or y.ndim != 2 or x.shape[1] != y.shape[1]:
        raise ValueError(f"scores need shapes (runs, tasks) with equal tasks, got {x.shape} and {y.shape}")
    if not higher_is_better:  # "better" is "lower": flip both so the one formula serves
        x, y = -x, -y
    rng = np.random.default_rng(seed)
    bx, by = _resample_runs(x, reps, rng), _resample_runs(y, reps, rng)
    chunk = max(1, 2**24 // (x.shape[0] * y.shape[0] * x.shape[1]))  # bounds the (reps, runs_x, runs_y, tasks) comparison
    boot = np.concatenate([_improvement(bx[i:i + chunk], by[i:i + chunk]) for i in range(0, reps, chunk)])
    return IntervalEstimate(float(_improvement(x, y)), *_percentile(boot))
