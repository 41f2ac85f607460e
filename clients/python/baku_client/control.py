"""A fixed-rate control loop that measures itself and never drifts.

Ticks are laid on a fixed grid anchored at the first tick: tick k is due at
``t0 + k / hz``. When a step overruns its period the missed grid slots are *skipped*
and counted (``stats.missed``), instead of starting the next step late (drift) or
running several steps back-to-back to catch up (a burst of stale actions on a robot).

Per step it records:
- ``latency``: how long the body of the step took (observe -> infer -> act);
- ``jitter``: how late the step started relative to its slot (scheduler noise);
- missed deadlines: steps whose body did not finish within one period.

Usage::

    loop = FixedRateLoop(hz=10)
    for k in loop.ticks(max_steps=100):
        ...                               # one control step
    print(loop.stats.summary())
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, field
from typing import Callable, Iterator

import numpy as np


def _pct(x: list[float], q: float) -> float:
    return float(np.percentile(np.asarray(x), q)) if x else float("nan")


@dataclass
class LoopStats:
    """Timing of one run of a FixedRateLoop; all times in milliseconds."""

    hz: float
    latency_ms: list[float] = field(default_factory=list)
    jitter_ms: list[float] = field(default_factory=list)
    overruns: int = 0
    """Steps whose body took longer than one period."""
    missed: int = 0
    """Grid slots skipped because a step overran (each one is a control step that never happened)."""
    wall_s: float = 0.0
    span_s: float = 0.0
    """Time from the first step's start to the last step's start (the rate is measured over it)."""

    @property
    def steps(self) -> int:
        return len(self.latency_ms)

    def summary(self) -> dict:
        return {
            "hz": self.hz, "steps": self.steps,
            "achieved_hz": (self.steps - 1) / self.span_s if self.span_s > 0 else 0.0,
            "latency_p50_ms": _pct(self.latency_ms, 50), "latency_p95_ms": _pct(self.latency_ms, 95),
            "latency_p99_ms": _pct(self.latency_ms, 99), "latency_max_ms": max(self.latency_ms, default=0.0),
            "jitter_mean_ms": float(np.mean(self.jitter_ms)) if self.jitter_ms else 0.0,
            "jitter_p99_ms": _pct(self.jitter_ms, 99), "jitter_max_ms": max(self.jitter_ms, default=0.0),
            "overruns": self.overruns, "missed_deadlines": self.missed,
        }

    def line(self) -> str:
        s = self.summary()
        return (f"{s['steps']} steps at {s['achieved_hz']:.2f}/{self.hz:g} Hz; step latency p50 "
                f"{s['latency_p50_ms']:.1f} p95 {s['latency_p95_ms']:.1f} p99 {s['latency_p99_ms']:.1f} ms; "
                f"jitter p99 {s['jitter_p99_ms']:.2f} ms; {s['overruns']} overruns, "
                f"{s['missed_deadlines']} missed slots")


class FixedRateLoop:
    """hz: control rate (the paper's policy runs at 10 Hz).

    on_overrun(step, late_ms) is called when a step overran its period (log it, slow the robot...).
    clock/sleep are injectable for tests.
    """

    def __init__(self, hz: float = 10.0, on_overrun: Callable[[int, float], None] | None = None,
                 clock: Callable[[], float] = time.perf_counter, sleep: Callable[[float], None] = time.sleep):
        if not (hz > 0 and math.isfinite(hz)):
            raise ValueError(f"hz must be a positive number, got {hz!r}")
        self.hz, self.period = float(hz), 1.0 / float(hz)
        self.on_overrun, self.clock, self.sleep = on_overrun, clock, sleep
        self.stats = LoopStats(self.hz)

    def ticks(self, max_steps: int | None = None, duration_s: float | None = None) -> Iterator[int]:
        """Yield step indices 0, 1, ... at the loop rate until max_steps or duration_s (or the caller breaks)."""
        self.stats = st = LoopStats(self.hz)
        t0 = self.clock()
        slot = 0  # grid index of the current step
        k = 0
        try:
            while (max_steps is None or k < max_steps) and (duration_s is None or self.clock() - t0 < duration_s):
                due = t0 + slot * self.period
                now = self.clock()
                if due > now:
                    self.sleep(due - now)
                    now = self.clock()
                st.jitter_ms.append(max(0.0, now - due) * 1e3)
                start = now
                if k == 0:
                    first = start
                st.span_s = start - first
                yield k
                end = self.clock()
                st.latency_ms.append((end - start) * 1e3)
                k += 1
                # Next slot: the first grid point not yet passed. Slots passed while the step ran are missed.
                next_slot = max(slot + 1, math.floor((end - t0) / self.period + 1e-9) + 1)
                if end - start > self.period:
                    st.overruns += 1
                    if self.on_overrun is not None:
                        self.on_overrun(k - 1, (end - start - self.period) * 1e3)
                st.missed += next_slot - slot - 1
                slot = next_slot
        finally:
            st.wall_s = self.clock() - t0

    def run(self, step: Callable[[int], bool | None], max_steps: int | None = None,
            duration_s: float | None = None) -> LoopStats:
        """Call step(k) at the loop rate; stop early when it returns False."""
        for k in self.ticks(max_steps, duration_s):
            if step(k) is False:
                break
        return self.stats
