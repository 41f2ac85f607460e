"""Binomial confidence intervals for success rates.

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
