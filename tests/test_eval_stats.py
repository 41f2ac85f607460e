"""Wilson score intervals against published values and basic properties."""

from __future__ import annotations

import pytest

from baku.eval.stats import summarize, wilson


@pytest.mark.parametrize("k,n,lo,hi", [
    (0, 10, 0.0, 0.2775),      # upper = z^2 / (n + z^2)
    (10, 10, 0.7225, 1.0),
    (5, 10, 0.2366, 0.7634),
    (8, 10, 0.4902, 0.9433),
    (1, 2, 0.0945, 0.9055),
    (81, 263, 0.2553, 0.3662),  # Newcombe (1998), example (a): 81/263
    (15, 148, 0.0624, 0.1605),  # Newcombe (1998), example (b): 15/148
])
def test_wilson_known_values(k, n, lo, hi):
    got = wilson(k, n)
    assert got[0] == pytest.approx(lo, abs=5e-4) and got[1] == pytest.approx(hi, abs=5e-4)


def test_wilson_properties():
    assert wilson(0, 0) == (0.0, 1.0)
    for n in (1, 3, 10, 50):
        for k in range(n + 1):
            lo, hi = wilson(k, n)
            assert 0.0 <= lo <= k / n <= hi <= 1.0
    assert wilson(5, 10)[1] - wilson(5, 10)[0] > wilson(50, 100)[1] - wilson(50, 100)[0]
    with pytest.raises(ValueError):
        wilson(3, 2)


def test_summarize():
    s = summarize([True, False, True, True])
    assert s["successes"] == 3 and s["episodes"] == 4 and s["rate"] == 0.75
    assert s["ci95"] == list(wilson(3, 4))
