"""Requests at a robot's pace: a fixed-rate schedule and what each request cost, for the latency benchmarks.

    pacer = Pacer(hz=10)                        # or Pacer(0): back to back
    run = pacer.run(lambda: policy.act(obs), n=1000)
    run.summary()                               # p50 / p99 (p99 only from >= 1,000 requests), rate, misses

Request k is due at ``start + k / hz``. A request that ends after the next one was due makes the schedule
skip the slots it overran (counted in ``missed``), never burst to catch up: what ``FixedRateLoop`` does on
a robot. The clock and the sleep are parameters, so the schedule and the statistics are tested on a
virtual clock (tests/test_pacing_bench.py) without waiting.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, field
from typing import Callable

from machine import percentiles


@dataclass
class PacedRun:
    """One paced series: per request its latency (ms) and its start (s, on the pacer's clock)."""

    hz: float
    latency_ms: list[float] = field(default_factory=list)
    started_s: list[float] = field(default_factory=list)
    missed: int = 0       # schedule slots skipped because a request overran them
    late_starts: int = 0  # requests that began more than 1 ms after they were due

    def rate_hz(self) -> float | None:
        """The achieved request rate (None with fewer than two requests)."""
        if len(self.started_s) < 2 or self.started_s[-1] == self.started_s[0]:
            return None
        return (len(self.started_s) - 1) / (self.started_s[-1] - self.started_s[0])

    def summary(self) -> dict:
        p = percentiles(self.latency_ms)
        return {"pace_hz": self.hz, "n": p["n"], "p50_ms": p["median_ms"], "p90_ms": p["p90_ms"],
                "p95_ms": p["p95_ms"], "p99_ms": p["p99_ms"], "max_ms": p["max_ms"],
                "rate_hz": self.rate_hz(), "missed": self.missed, "late_starts": self.late_starts}


class Pacer:
    """hz > 0: one request every 1/hz s on a fixed grid; hz = 0: back to back.
    clock: seconds (monotonic); sleep: waits that many seconds (virtual ones advance the clock)."""

    def __init__(self, hz: float, clock: Callable[[], float] = time.perf_counter,
                 sleep: Callable[[float], None] = time.sleep):
        if hz < 0:
            raise ValueError(f"pace {hz} Hz: give a rate > 0, or 0 for back to back")
        self.hz, self.clock, self.sleep = float(hz), clock, sleep

    def run(self, request: Callable[[], object], n: int, phase_s: float = 0.0,
            on_result: Callable[[object, float], None] | None = None) -> PacedRun:
        """Call ``request()`` n times on the schedule (first one ``phase_s`` after now); on_result(reply,
        latency_ms) after each, outside the timed part."""
        out = PacedRun(self.hz)
        period = 1.0 / self.hz if self.hz else 0.0
        start = self.clock() + phase_s
        slot = 0
        for _ in range(n):
            due = start + slot * period
            now = self.clock()
            if due > now:
                self.sleep(due - now)
            t0 = self.clock()
            if t0 - due > 1e-3 and period:
                out.late_starts += 1
            reply = request()
            t1 = self.clock()
            out.latency_ms.append((t1 - t0) * 1e3)
            out.started_s.append(t0)
            if on_result is not None:
                on_result(reply, out.latency_ms[-1])
            if period:
                nxt = slot + 1
                # the first slot still ahead of now: those in between were overrun
                ahead = max(nxt, math.floor((self.clock() - start) / period) + 1)
                out.missed += ahead - nxt
                slot = ahead
        return out


class VirtualClock:
    """A clock that only moves when slept on or told to (``advance``): for testing the schedule."""

    def __init__(self, t: float = 0.0):
        self.t = t
        self.slept: list[float] = []

    def __call__(self) -> float:
        return self.t

    def sleep(self, s: float) -> None:
        self.slept.append(s)
        self.t += max(0.0, s)

    def advance(self, s: float) -> None:
        self.t += s
