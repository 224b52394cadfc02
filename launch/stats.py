"""The one way intervals are computed for bench, sweep and tools/select_policy.py: a mean with the
half-width of its 95 % Student t interval, and a success rate with its 95 % Wilson interval. (bench
used the normal approximation before: its interval column was 1.96 where t gives 2.09 at 20 maps.)"""

from __future__ import annotations

import math

import numpy as np


def mean_ci(xs) -> tuple[float, float]:
    """Mean and the half-width of its 95 % confidence interval (Student t; nan mean and 0 for no value,
    0 for one value)."""
    from scipy import stats

    a = np.asarray(xs, float)
    if len(a) < 2:
        return (float(a.mean()) if len(a) else math.nan), 0.0
    return float(a.mean()), float(stats.t.ppf(0.975, len(a) - 1) * a.std(ddof=1) / math.sqrt(len(a)))


def interval(xs) -> tuple[float, float]:
    """The 95 % interval of the mean as (low, high); nan, nan below two values."""
    if len(xs) < 2:
        return math.nan, math.nan
    m, h = mean_ci(xs)
    return m - h, m + h


def wilson(k: int, n: int, z: float = 1.96) -> tuple[float, float]:
    """95 % Wilson score interval of a success rate k / n."""
    if n == 0:
        return 0.0, 1.0
    p = k / n
    d = 1 + z * z / n
    c = (p + z * z / (2 * n)) / d
    h = z * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n)) / d
    return max(0.0, c - h), min(1.0, c + h)
