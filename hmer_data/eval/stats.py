"""Confidence intervals and the paired (McNemar) test used by the evaluation."""

from __future__ import annotations

import math
from collections.abc import Hashable, Mapping, Sequence

Z95 = 1.959963984540054


def wilson_interval(successes: int, n: int, z: float = Z95) -> tuple[float, float]:
    """95% Wilson score interval of a binomial proportion."""
    if n == 0:
        return (math.nan, math.nan)
    p = successes / n
    denom = 1 + z * z / n
    centre = (p + z * z / (2 * n)) / denom
    half = z * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n)) / denom
    return (max(0.0, centre - half), min(1.0, centre + half))


def mean_interval(values: Sequence[float], z: float = Z95) -> tuple[float, float, float]:
    """Mean and its normal-approximation 95% interval (mean, low, high); NaNs when empty."""
    n = len(values)
    if n == 0:
        return (math.nan, math.nan, math.nan)
    m = sum(values) / n
    if n == 1:
        return (m, math.nan, math.nan)
    sd = math.sqrt(sum((v - m) ** 2 for v in values) / (n - 1))
    half = z * sd / math.sqrt(n)
    return (m, m - half, m + half)


def mcnemar_exact(a_only: int, b_only: int) -> float:
    """Two-sided exact McNemar p-value from the discordant pair counts."""
    n = a_only + b_only
    if n == 0:
        return 1.0
    k = min(a_only, b_only)
    tail = sum(math.comb(n, i) for i in range(k + 1)) / 2**n
    return min(1.0, 2 * tail)


def paired_successes(a: Mapping[Hashable, bool], b: Mapping[Hashable, bool]) -> dict[str, float | int]:
    """Success of two methods paired over the scenarios both ran (seeds, or (sub-task, seed)), with the exact McNemar p."""
    common = sorted(set(a) & set(b))
    only_first = sum(a[s] and not b[s] for s in common)
    only_second = sum(b[s] and not a[s] for s in common)
    return {
        "scenarios": len(common),
        "both_succeed": sum(a[s] and b[s] for s in common),
        "neither": sum(not a[s] and not b[s] for s in common),
        "only_first": only_first,
        "only_second": only_second,
        "mcnemar_p": mcnemar_exact(only_first, only_second),
    }
