"""Seed statistics, in one place: Wilson intervals of a success rate, the median (min, max) of per-seed rates,
trials to first and consistent success.
"""

from __future__ import annotations

import math

import numpy as np


def wilson_interval(successes: int, n: int, z: float = 1.96) -> tuple[float, float]:
    """95 % Wilson score interval of a success rate."""
    if n == 0:
        return (0.0, 1.0)
    p = successes / n
    den = 1 + z * z / n
    centre = (p + z * z / (2 * n)) / den
    half = z * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n)) / den
    return (max(0.0, centre - half), min(1.0, centre + half))



def first_and_consistent(success: np.ndarray) -> tuple[int | None, int | None]:
    """(iteration of the first success, iteration from which every later one succeeds), 1-based; None: never."""
    ok = np.asarray(success) >= 1
    first = int(np.argmax(ok)) + 1 if ok.any() else None
    if not ok[-1]:
        return first, None
    fails = np.flatnonzero(~ok)
    return first, (int(fails[-1]) + 2 if len(fails) else 1)



def seed_table(rows: list[dict]) -> dict:
    """{noise level: median, min, max and per-policy success rates} of :func:`evaluation.success_by_level`'s rows."""
    by = {}
    for r in rows:
        by.setdefault(r["noise_scale"], []).append(r["success_rate"])
    return {lvl: dict(median=float(np.median(v)), min=float(np.min(v)), max=float(np.max(v)), per_seed=v)
            for lvl, v in by.items()}

