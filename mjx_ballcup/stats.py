"""Seed statistics, in one place: what a table of per-seed results reports, and how two methods are compared.

A success rate over n starts gets a Wilson interval; per-seed rates get their median (min, max) and the interquartile
mean with a stratified bootstrap interval (rliable's reporting, Agarwal et al. 2021, "Deep RL at the edge of the
statistical precipice"); two methods are compared by the probability of improvement and by an exact permutation test,
a family of such tests by Holm's adjustment. Every function takes plain arrays; ``seed`` makes a bootstrap repeatable.
"""

from __future__ import annotations

import math
import statistics

import numpy as np

BOOTSTRAP_REPS = 2000  # resamples of a bootstrap interval (rliable's default is 2000 too)
EXACT_PERMUTATIONS = 1_000_000  # up to this many distinct relabellings the permutation test enumerates them all


def wilson_interval(successes: int, n: int, confidence: float = 0.95) -> tuple[float, float]:
    """The Wilson score interval of a success rate ``successes / n`` (as scipy's
    ``binomtest(successes, n).proportion_ci(method="wilson")``); (0, 1) for n = 0."""
    if n == 0:
        return (0.0, 1.0)
    if not 0 <= successes <= n:
        raise ValueError(f"successes must lie in [0, n = {n}], got {successes}")
    z = statistics.NormalDist().inv_cdf(0.5 + confidence / 2)
    p = successes / n
    den = 1 + z * z / n
    centre = (p + z * z / (2 * n)) / den
    half = z * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n)) / den
    return (max(0.0, centre - half), min(1.0, centre + half))


def _scores(x, name: str = "scores") -> np.ndarray:
    """(runs,) or (runs, tasks) as a float (runs, tasks) array, every entry finite."""
    a = np.asarray(x, float)
    if a.ndim == 1:
        a = a[:, None]
    if a.ndim != 2 or a.shape[0] == 0:
        raise ValueError(f"{name} must be (runs,) or (runs, tasks) with at least one run, got shape {np.shape(x)}")
    if not np.all(np.isfinite(a)):
        raise ValueError(f"{name} holds NaN or inf")
    return a


def median_min_max(x) -> dict:
    """{median, min, max} of per-seed numbers."""
    a = _scores(x).ravel()
    return dict(median=float(np.median(a)), min=float(np.min(a)), max=float(np.max(a)))


def iqm(x) -> float:
    """The interquartile mean: the mean of the middle 50 % of all scores (runs x tasks pooled), a quarter cut from
    each end (``scipy.stats.trim_mean(x, 0.25)``, as rliable's aggregate IQM)."""
    a = np.sort(_scores(x).ravel())
    cut = int(0.25 * a.size)
    return float(np.mean(a[cut:a.size - cut]))


def stratified_bootstrap(x, statistic=iqm, *, reps: int = BOOTSTRAP_REPS, seed: int = 0) -> np.ndarray:
    """``statistic`` of ``reps`` resamples of ``x`` (runs, tasks): the runs resampled with replacement within each
    task (column) independently, as rliable's StratifiedBootstrap."""
    a = _scores(x)
    runs, tasks = a.shape
    rng = np.random.default_rng(seed)
    idx = rng.integers(0, runs, size=(reps, runs, tasks))
    resampled = np.take_along_axis(np.broadcast_to(a, (reps, runs, tasks)), idx, axis=1)
    if statistic is iqm:  # all resamples at once: the same numbers as iqm on each (the same sort, slice and mean)
        flat = np.sort(resampled.reshape(reps, -1), axis=1)
        cut = int(0.25 * flat.shape[1])
        return np.mean(flat[:, cut:flat.shape[1] - cut], axis=1)
    return np.array([statistic(r) for r in resampled])


def bootstrap_ci(x, statistic=iqm, *, confidence: float = 0.95, reps: int = BOOTSTRAP_REPS,
                 seed: int = 0) -> tuple[float, float]:
    """The percentile interval of ``statistic`` over a stratified bootstrap of ``x`` (runs,) or (runs, tasks)."""
    boot = stratified_bootstrap(x, statistic, reps=reps, seed=seed)
    lo, hi = np.percentile(boot, [50 * (1 - confidence), 50 * (1 + confidence)])
    return (float(lo), float(hi))


def probability_of_improvement(x, y) -> float:
    """P(X > Y) + P(X = Y) / 2 for a run X of method x and a run Y of method y, averaged over tasks (columns):
    the Mann-Whitney U statistic of each task over n_x n_y (rliable's probability of improvement)."""
    a, b = _scores(x, "x"), _scores(y, "y")
    if a.shape[1] != b.shape[1]:
        raise ValueError(f"x and y must have the same tasks (columns), got {a.shape[1]} and {b.shape[1]}")
    per_task = [np.mean((a[:, None, t] > b[None, :, t]) + 0.5 * (a[:, None, t] == b[None, :, t]))
                for t in range(a.shape[1])]
    return float(np.mean(per_task))


def probability_of_improvement_ci(x, y, *, confidence: float = 0.95, reps: int = BOOTSTRAP_REPS,
                                  seed: int = 0) -> tuple[float, float]:
    """The percentile interval of :func:`probability_of_improvement` over stratified bootstraps of x and y."""
    a, b = _scores(x, "x"), _scores(y, "y")
    if a.shape[1] != b.shape[1]:
        raise ValueError(f"x and y must have the same tasks (columns), got {a.shape[1]} and {b.shape[1]}")
    rng = np.random.default_rng(seed)
    ia, ib = np.empty((reps, *a.shape), int), np.empty((reps, *b.shape), int)
    for r in range(reps):  # the draws in the order of one resample after another
        ia[r] = rng.integers(0, a.shape[0], size=a.shape)
        ib[r] = rng.integers(0, b.shape[0], size=b.shape)
    ra, rb = a[ia, np.arange(a.shape[1])], b[ib, np.arange(b.shape[1])]  # (reps, runs, tasks)
    # probability_of_improvement of every resample at once: per task the mean over the run pairs, then over tasks
    wins = (ra[:, :, None, :] > rb[:, None, :, :]) + 0.5 * (ra[:, :, None, :] == rb[:, None, :, :])
    per_task = wins.reshape(reps, -1, a.shape[1]).mean(axis=1)
    vals = per_task.mean(axis=1)
    lo, hi = np.percentile(vals, [50 * (1 - confidence), 50 * (1 + confidence)])
    return (float(lo), float(hi))


def permutation_p(a, b, *, seed: int = 0, resamples: int = 100_000) -> float:
    """Two-sided permutation p of the difference of the means of the independent samples ``a`` and ``b``
    (``scipy.stats.permutation_test``): exact, every relabelling enumerated, when there are at most
    :data:`EXACT_PERMUTATIONS` of them (10 against 10 seeds: 184,756), else ``resamples`` random ones of ``seed``."""
    from scipy import stats as sps

    a, b = np.asarray(a, float).ravel(), np.asarray(b, float).ravel()
    if a.size == 0 or b.size == 0:
        raise ValueError(f"permutation_p needs two non-empty samples, got sizes {a.size} and {b.size}")
    if min(a.size, b.size) < 2:
        raise ValueError(f"permutation_p needs two or more observations in each sample, got {a.size} and {b.size}")
    exact = math.comb(a.size + b.size, a.size) <= EXACT_PERMUTATIONS
    if exact:
        return _exact_permutation_p(a, b)
    res = sps.permutation_test((a, b), lambda x, y, axis: np.mean(x, axis=axis) - np.mean(y, axis=axis),
                               permutation_type="independent", alternative="two-sided", vectorized=True,
                               n_resamples=np.inf if exact else resamples, rng=np.random.default_rng(seed))
    return float(res.pvalue)


def _exact_permutation_p(a: np.ndarray, b: np.ndarray) -> float:
    """scipy.stats.permutation_test's exact two-sided p of the difference of the means, the same numbers in one
    vectorised pass: every split of the pooled samples into groups of a's and b's sizes (a's members in increasing
    order, then the rest, as scipy enumerates them), the statistic by the same means of the same rows, and scipy's
    relative tolerance for ties (100 machine epsilons of the observed statistic). scipy's own loop builds each split
    in Python, about 3 s for 10 against 10 seeds; this takes about 0.1 s (tests/test_stats.py holds the two equal)."""
    import itertools

    na, n = a.size, a.size + b.size
    count = math.comb(n, na)
    first = np.fromiter(itertools.chain.from_iterable(itertools.combinations(range(n), na)), int,
                        count=count * na).reshape(count, na)
    rest = np.ones((count, n), bool)
    rest[np.arange(count)[:, None], first] = False
    idx = np.concatenate([first, np.nonzero(rest)[1].reshape(count, n - na)], axis=1)
    batch = np.concatenate([a, b])[idx]
    null = np.mean(batch[..., :na], axis=-1) - np.mean(batch[..., na:], axis=-1)
    observed = np.mean(a, axis=-1) - np.mean(b, axis=-1)
    gamma = abs(np.finfo(np.float64).eps * 100 * observed)
    less = np.count_nonzero(null <= observed + gamma) / count
    greater = np.count_nonzero(null >= observed - gamma) / count
    return float(np.clip(min(less, greater) * 2, 0.0, 1.0))


def holm(pvals) -> list:
    """Holm's step-down adjustment of a family of p-values (Holm 1979), in their given order: the k-th smallest
    times (m - k + 1), made non-decreasing along the sorted order and clipped at 1. An adjusted p < 0.05 keeps the
    chance of any false separation in the family below 5 %."""
    p = np.asarray(pvals, float)
    if p.size == 0:
        return []
    order = np.argsort(p, kind="stable")
    adj = np.minimum(1.0, np.maximum.accumulate(p[order] * (p.size - np.arange(p.size))))
    out = np.empty_like(p)
    out[order] = adj
    return out.tolist()


def summarize(x, *, reps: int = BOOTSTRAP_REPS, seed: int = 0) -> dict:
    """Per-seed numbers summarized as a report's cell: n, median, min, max, iqm and its 95 % bootstrap interval."""
    a = _scores(x)
    lo, hi = bootstrap_ci(a, reps=reps, seed=seed)
    return dict(n=int(a.shape[0]), **median_min_max(a), iqm=iqm(a), iqm_ci95=[lo, hi])


def compare(x, y, *, reps: int = BOOTSTRAP_REPS, seed: int = 0) -> dict:
    """Method x against method y on the same tasks: the probability that x improves on y (with its 95 % bootstrap
    interval) and the permutation p of their means (before any adjustment for the family)."""
    lo, hi = probability_of_improvement_ci(x, y, reps=reps, seed=seed)
    return dict(prob_improvement=probability_of_improvement(x, y), prob_improvement_ci95=[lo, hi],
                permutation_p=permutation_p(np.asarray(x, float), np.asarray(y, float), seed=seed))


def first_and_consistent(success: np.ndarray) -> tuple[int | None, int | None]:
    """(iteration of the first success, iteration from which every later one succeeds), 1-based; None: never."""
    ok = np.asarray(success) >= 1
    first = int(np.argmax(ok)) + 1 if ok.any() else None
    if not ok[-1]:
        return first, None
    fails = np.flatnonzero(~ok)
    return first, (int(fails[-1]) + 2 if len(fails) else 1)


def seed_table(rows: list[dict]) -> dict:
    """{noise level: median, min, max and per-policy success rates} of per-policy success rows."""
    by = {}
    for r in rows:
        by.setdefault(r["noise_scale"], []).append(r["success_rate"])
    return {lvl: dict(**median_min_max(v), per_seed=v) for lvl, v in by.items()}
