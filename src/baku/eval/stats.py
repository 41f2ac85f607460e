"""Binomial confidence intervals for success rates; t intervals for normalized returns (DMC).

Wilson score interval: for ``k`` successes in ``n`` trials and ``z`` the normal quantile
(1.959964 for 95%),

    center = (p + z^2 / 2n) / (1 + z^2 / n),  half = z / (1 + z^2 / n) * sqrt(p (1 - p) / n + z^2 / 4n^2)

It stays inside [0, 1] and is not degenerate at 0/n or n/n (unlike the normal
approximation), which matters at 10 episodes per task.

The suite mean: every task gets the same number of episodes, so the mean of per-task
rates equals the pooled rate over all episodes; its interval is the Wilson interval of
the pooled count (episodes treated as independent trials; tasks are the same for every
compared policy, so task-to-task variation is not sampling noise here).
"""

from __future__ import annotations

import math

Z95 = 1.959963984540054


def wilson(k: int, n: int, z: float = Z95) -> tuple[float, float]:
    """(low, high) Wilson score interval of ``k`` successes out of ``n``; (0, 1) when n == 0."""
    if n <= 0:
        return 0.0, 1.0
    if not 0 <= k <= n:
        raise ValueError(f"successes {k} must be within [0, {n}]")
    p = k / n
    z2 = z * z
    denom = 1 + z2 / n
    center = (p + z2 / (2 * n)) / denom
    half = z / denom * math.sqrt(p * (1 - p) / n + z2 / (4 * n * n))
    # Exact ends at 0/n and n/n (the formula gives them up to rounding).
    lo = 0.0 if k == 0 else max(0.0, center - half)
    hi = 1.0 if k == n else min(1.0, center + half)
    return lo, hi


def summarize(successes: list[bool]) -> dict:
    """{"successes", "episodes", "rate", "ci95": [low, high]} of a list of episode outcomes."""
    k, n = int(sum(bool(s) for s in successes)), len(successes)
    lo, hi = wilson(k, n)
    return {"successes": k, "episodes": n, "rate": k / n if n else 0.0, "ci95": [lo, hi]}


# Student t 0.975 quantiles for 1..30 degrees of freedom; above 30 the Cornish-Fisher expansion in 1/df
# (error < 1e-4 there) continues them.
_T975 = [12.706, 4.303, 3.182, 2.776, 2.571, 2.447, 2.365, 2.306, 2.262, 2.228, 2.201, 2.179, 2.160, 2.145, 2.131,
         2.120, 2.110, 2.101, 2.093, 2.086, 2.080, 2.074, 2.069, 2.064, 2.060, 2.056, 2.052, 2.048, 2.045, 2.042]


def t975(df: int) -> float:
    """The 0.975 quantile of Student's t with ``df`` degrees of freedom."""
    if df < 1:
        raise ValueError(f"degrees of freedom must be >= 1, got {df}")
    if df <= 30:
        return _T975[df - 1]
    z = Z95
    return z + (z ** 3 + z) / (4 * df) + (5 * z ** 5 + 16 * z ** 3 + 3 * z) / (96 * df * df)


def summarize_returns(returns: list[float], scale: float = 1000.0) -> dict:
    """Normalized-return summary (suites without success, e.g. DMC: return / 1000).

    ``rate`` is the mean normalized return (so reports, charts and means read it like a success rate);
    ``ci95`` is the Student t interval of the mean over episodes (mean +- t975(n-1) s / sqrt(n)), clipped to
    [0, 1]; with one episode it is the whole [0, 1]. ``successes`` is None: there is no success count.
    """
    x = [float(r) / scale for r in returns]
    n = len(x)
    mean = sum(x) / n if n else 0.0
    if n >= 2:
        sd = math.sqrt(sum((v - mean) ** 2 for v in x) / (n - 1))
        half = t975(n - 1) * sd / math.sqrt(n)
        lo, hi = max(0.0, mean - half), min(1.0, mean + half)
    else:
        lo, hi = 0.0, 1.0
    return {"successes": None, "episodes": n, "rate": mean, "ci95": [lo, hi],
            "mean_return": mean * scale, "interval": "student-t"}
