"""Seed statistics against scipy and against numbers worked out by hand."""

import itertools

import numpy as np
import pytest
from scipy import stats as sps

from mjx_ballcup import stats


@pytest.mark.parametrize("k,n", [(0, 1), (1, 1), (7, 20), (913, 1000), (1000, 1000), (3, 200)])
def test_wilson_interval_equals_scipys(k, n):
    ci = sps.binomtest(k, n).proportion_ci(method="wilson", confidence_level=0.95)
    assert stats.wilson_interval(k, n) == pytest.approx((ci.low, ci.high), abs=1e-12)
    ci90 = sps.binomtest(k, n).proportion_ci(method="wilson", confidence_level=0.9)
    assert stats.wilson_interval(k, n, confidence=0.9) == pytest.approx((ci90.low, ci90.high), abs=1e-12)


def test_wilson_refuses_impossible_counts():
    with pytest.raises(ValueError, match="successes must lie in"):
        stats.wilson_interval(5, 4)


def test_iqm_by_hand_and_as_scipys_trimmed_mean():
    assert stats.iqm([1, 2, 3, 4, 5, 6, 7, 8]) == 4.5  # 1, 2 and 7, 8 cut: (3 + 4 + 5 + 6) / 4
    assert stats.iqm([0.2]) == 0.2
    x = np.random.default_rng(3).random((10, 4))
    assert stats.iqm(x) == pytest.approx(sps.trim_mean(x.ravel(), 0.25), abs=1e-15)


def test_median_min_max():
    assert stats.median_min_max([0.9, 0.5, 1.0, 0.7]) == dict(median=0.8, min=0.5, max=1.0)


def test_bootstrap_interval_with_a_fixed_seed_equals_a_plain_loop():
    x = np.array([0.91, 0.95, 0.97, 0.88, 0.99, 0.93, 0.96, 0.85, 0.98, 0.94])
    got = stats.bootstrap_ci(x, reps=500, seed=7)
    rng = np.random.default_rng(7)
    idx = rng.integers(0, 10, size=(500, 10, 1))  # the same draws, resampled one by one
    vals = [sps.trim_mean(x[idx[r, :, 0]], 0.25) for r in range(500)]
    assert got == pytest.approx(tuple(np.percentile(vals, [2.5, 97.5])), abs=1e-15)
    assert got == stats.bootstrap_ci(x, reps=500, seed=7)  # repeatable
    assert got[0] <= stats.iqm(x) <= got[1]


def test_bootstrap_interval_agrees_with_scipys_percentile_bootstrap():
    x = np.random.default_rng(0).normal(size=40)
    ours = stats.bootstrap_ci(x, np.mean, reps=20_000, seed=1)
    ref = sps.bootstrap((x,), np.mean, n_resamples=20_000, method="percentile", rng=np.random.default_rng(2))
    assert ours == pytest.approx((ref.confidence_interval.low, ref.confidence_interval.high), abs=0.02)


def test_stratified_bootstrap_resamples_within_each_task():
    x = np.array([[0.0, 10.0], [1.0, 11.0], [2.0, 12.0]])
    boot = stats.stratified_bootstrap(x, lambda r: (r[:, 0].max(), r[:, 1].min()), reps=200, seed=0)
    assert boot[:, 0].max() <= 2.0 and boot[:, 1].min() >= 10.0  # no run crosses from one task to another


def test_probability_of_improvement_by_hand_and_as_mann_whitney():
    # x beats y in 5 of 9 pairs, ties in 2: (5 + 2 / 2) / 9
    assert stats.probability_of_improvement([1, 2, 3], [2, 2, 0]) == pytest.approx(6 / 9)
    a, b = np.random.default_rng(1).random(10), np.random.default_rng(2).random(8)
    u = sps.mannwhitneyu(a, b).statistic
    assert stats.probability_of_improvement(a, b) == pytest.approx(u / 80)
    lo, hi = stats.probability_of_improvement_ci(a, b, reps=300)
    assert 0 <= lo <= stats.probability_of_improvement(a, b) <= hi <= 1


def _exact_two_sided(a, b):
    """Every relabelling enumerated; p = 2 min(P(T <= t), P(T >= t)), at most 1 (scipy's two-sided definition)."""
    pooled = np.concatenate([a, b])
    t = np.mean(a) - np.mean(b)
    ts = []
    for idx in itertools.combinations(range(pooled.size), len(a)):
        mask = np.zeros(pooled.size, bool)
        mask[list(idx)] = True
        ts.append(pooled[mask].mean() - pooled[~mask].mean())
    ts = np.array(ts)
    eps = 1e-12 * max(1, abs(t))
    return min(1.0, 2 * min(np.mean(ts <= t + eps), np.mean(ts >= t - eps)))


def test_exact_permutation_p_by_hand_and_by_enumeration():
    # [1, 2, 3] against [4, 5, 6]: the observed split is the most extreme of C(6, 3) = 20, on either side: 2 / 20
    assert stats.permutation_p([1, 2, 3], [4, 5, 6]) == pytest.approx(0.1)
    rng = np.random.default_rng(5)
    a, b = rng.random(6), rng.random(5) + 0.2
    assert stats.permutation_p(a, b) == pytest.approx(_exact_two_sided(a, b), abs=1e-12)
    assert stats.permutation_p([0.5, 0.5], [0.5, 0.5]) == 1.0


def test_holm_by_hand():
    # sorted 0.01, 0.03, 0.04 times 3, 2, 1: 0.03, 0.06, 0.04 -> made non-decreasing: 0.03, 0.06, 0.06
    assert stats.holm([0.01, 0.04, 0.03]) == pytest.approx([0.03, 0.06, 0.06])
    assert stats.holm([0.5, 0.9]) == pytest.approx([1.0, 1.0])
    assert stats.holm([]) == []


def test_bad_scores_are_refused_naming_the_problem():
    with pytest.raises(ValueError, match="NaN or inf"):
        stats.iqm([0.1, float("nan")])
    with pytest.raises(ValueError, match="at least one run"):
        stats.iqm([])
    with pytest.raises(ValueError, match="same tasks"):
        stats.probability_of_improvement(np.zeros((3, 2)), np.zeros((3, 1)))


def test_the_vectorised_exact_permutation_p_is_scipys_to_the_bit():
    """stats' own exact enumeration (fast) against scipy.stats.permutation_test's (its loop), on success rates of
    1000 starts with ties, equal samples and unequal sizes; and fewer than two observations refused."""
    from scipy import stats as sps

    rng = np.random.default_rng(7)
    for na, nb in [(2, 2), (5, 7), (8, 8), (3, 9), (6, 6)]:
        for same in (False, True):
            a = rng.integers(900, 1000, na) / 1000
            b = np.resize(a, nb) if same else rng.integers(900, 1000, nb) / 1000
            want = sps.permutation_test((a, b), lambda x, y, axis: np.mean(x, axis=axis) - np.mean(y, axis=axis),
                                        permutation_type="independent", alternative="two-sided", vectorized=True,
                                        n_resamples=np.inf).pvalue
            assert stats.permutation_p(a, b) == float(want), (na, nb, same)
    with pytest.raises(ValueError, match="two or more observations in each sample, got 1 and 3"):
        stats.permutation_p([0.5], [0.1, 0.2, 0.3])
