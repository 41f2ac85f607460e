"""The paced benchmarks' own logic on a virtual clock: requests on a fixed grid at the asked rate, overruns
skipping (and counting) the slots they missed, back to back when the rate is 0, and percentiles with no p99
below 1,000 requests (benchmarks/pacing.py, benchmarks/paced_act.py)."""

from __future__ import annotations

import pytest


@pytest.fixture
def pacing(import_benchmark):
    return import_benchmark("pacing")


def fake_policy(clock, costs):
    """A request that takes costs[k] seconds of the virtual clock on its k-th call."""
    calls = []

    def request():
        calls.append(clock())
        clock.advance(costs[len(calls) - 1])
        return len(calls)

    return request, calls


def test_requests_follow_the_grid_and_percentiles_come_from_their_latencies(pacing):
    clock = pacing.VirtualClock(100.0)
    costs = [0.004] * 990 + [0.020] * 10  # 1 % of requests take 20 ms
    request, calls = fake_policy(clock, costs)
    run = pacing.Pacer(10, clock=clock, sleep=clock.sleep).run(request, 1000, phase_s=0.05)
    assert calls[0] == pytest.approx(100.05) and calls[-1] == pytest.approx(100.05 + 99.9)
    assert all(b - a == pytest.approx(0.1) for a, b in zip(calls, calls[1:]))
    s = run.summary()
    assert s["n"] == 1000 and s["rate_hz"] == pytest.approx(10.0)
    assert s["p50_ms"] == pytest.approx(4.0) and s["p99_ms"] == pytest.approx(4.16, abs=0.01)  # interpolated
    assert s["max_ms"] == pytest.approx(20.0) and s["missed"] == 0 and s["late_starts"] == 0
    assert clock.slept[0] == pytest.approx(0.05) and clock.slept[1] == pytest.approx(0.096)  # the idle gap


def test_an_overrun_skips_the_slots_it_missed_and_never_bursts(pacing):
    clock = pacing.VirtualClock()
    request, calls = fake_policy(clock, [0.01, 0.25, 0.01, 0.01])  # the 2nd overruns two more slots
    run = pacing.Pacer(10, clock=clock, sleep=clock.sleep).run(request, 4)
    assert [round(t, 3) for t in calls] == [0.0, 0.1, 0.4, 0.5]
    assert run.missed == 2 and run.summary()["p99_ms"] is None  # 4 requests: no p99


def test_rate_zero_is_back_to_back(pacing):
    clock = pacing.VirtualClock()
    request, calls = fake_policy(clock, [0.003] * 5)
    run = pacing.Pacer(0, clock=clock, sleep=clock.sleep).run(request, 5)
    assert clock.slept == [] and calls[-1] == pytest.approx(0.012) and run.missed == 0
    assert run.summary()["rate_hz"] == pytest.approx(1 / 0.003)
    with pytest.raises(ValueError, match="give a rate > 0"):
        pacing.Pacer(-1)


def test_paced_act_variants_parse(import_benchmark):
    pa = import_benchmark("paced_act")
    assert pa.parse_variants("onnx;onnx:threads=1,spin=0;onnx:prewarm_ms=8;torch") == [
        ("onnx", "onnx", {}), ("onnx:threads=1,spin=0", "onnx", {"threads": 1, "spin": 0}),
        ("onnx:prewarm_ms=8", "onnx", {"prewarm_ms": 8.0}), ("torch", "torch", {})]
    assert pa.parse_variants("onnx:stop_spin=1")[0][2] == {"stop_spin": 1}
    with pytest.raises(ValueError, match="unknown key .spinning."):
        pa.parse_variants("onnx:spinning=0")
