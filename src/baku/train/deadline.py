"""When a run under ``train.time_limit_min`` stops, and how much of its budget is left.

A time-limited run (``baku demo`` plans one from its whole-command budget) is usually followed by work that
the same budget covers: ``baku demo`` keeps ``train.time_reserve_s`` seconds for its final evaluation,
estimated from how fast the machine collected the demonstrations. When the machine becomes slower during
training (another job starts, the host is shared), that evaluation will be slower by about as much, and a
reserve planned at the former speed overruns. So the deadline watches the steps' rate: over the first
``BASELINE_S`` seconds of clock after ``WARMUP_STEPS`` steps it measures a baseline rate, then, over the
last ``RECENT_S`` seconds, the recent one; their ratio (the slowdown, between 1 and ``MAX_SLOWDOWN``)
scales the reserve, and training stops early by the reserve's growth:

    stop when  train_s >= time_limit_min * 60 - time_reserve_s * (slowdown - 1)

A machine that keeps its speed (or becomes faster) trains to the planned limit. The clock is the trainer's
training clock (``train_s``, continued across resumes); a resumed run measures its baseline anew and keeps
the limit its last invocation had reached.
"""

from __future__ import annotations

from collections import deque
from typing import Callable

WARMUP_STEPS = 10
"""Steps not measured at the start of an invocation (first-call allocations, kernel builds)."""
BASELINE_S = 120.0
"""Clock seconds over which the baseline rate is measured."""
RECENT_S = 120.0
"""Clock seconds of the sliding window for the recent rate. On a shared host the rate of one minute swings
widely (a Zen 1 demo's 100-step rows: 61-108 samples/s with nothing else running), and the evaluation the
reserve is for takes minutes, so two minutes' average predicts it better than one."""
MAX_SLOWDOWN = 4.0
"""Upper bound of the slowdown factor (a machine that stalls entirely stops training at once otherwise)."""


class Deadline:
    """limit_min: train.time_limit_min (0 = never out of time); reserve_s: train.time_reserve_s; clock0: the
    training clock already spent by earlier invocations (seconds); clock: a monotonic clock (seconds) and t0
    its reading when this invocation's training clock started."""

    def __init__(self, limit_min: float, reserve_s: float, clock0: float, clock: Callable[[], float], t0: float,
                 earlier_limit_s: float | None = None):
        self.limit_s, self.reserve_s, self.clock0, self._clock, self.t0 = limit_min * 60.0, reserve_s, clock0, clock, t0
        # A resumed run keeps the limit its last invocation had reached (its log's deadline_limit_s): a run that
        # stopped early because the machine slowed down does not train on to the planned limit when re-run.
        self.earlier_limit_s = earlier_limit_s if reserve_s > 0 else None
        self.baseline: float | None = None  # steps per second
        self._base_start: tuple[float, int] | None = None
        self._recent: deque[tuple[float, int]] = deque()
        self._steps = 0

    @property
    def enabled(self) -> bool:
        return self.limit_s > 0

    def train_s(self) -> float:
        """The training clock now: earlier invocations' seconds plus this one's."""
        return self.clock0 + self._clock() - self.t0

    def slowdown(self) -> float:
        """Baseline rate over the recent rate, in [1, MAX_SLOWDOWN]; 1 until both are measured."""
        if self.baseline is None or len(self._recent) < 2:
            return 1.0
        (t_a, s_a), (t_b, s_b) = self._recent[0], self._recent[-1]
        if t_b - t_a < RECENT_S / 2 or s_b <= s_a:
            return 1.0
        recent = (s_b - s_a) / (t_b - t_a)
        return min(MAX_SLOWDOWN, max(1.0, self.baseline / recent))

    def effective_limit_s(self) -> float:
        """The training clock at which this run stops, given the slowdown seen so far."""
        limit = self.limit_s - self.reserve_s * (self.slowdown() - 1.0)
        return limit if self.earlier_limit_s is None else min(limit, self.earlier_limit_s)

    def out_of_time(self, steps_done: int) -> bool:
        """Record that this invocation has run ``steps_done`` steps; True once the clock reached the limit."""
        if not self.enabled:
            return False
        now = self.train_s()
        if self.reserve_s > 0:
            self._observe(now, steps_done)
        return now >= self.effective_limit_s()

    def left_s(self, train_s: float) -> float:
        """Clock seconds left at training clock ``train_s`` before the stop (for the progress line)."""
        return max(0.0, self.effective_limit_s() - train_s)

    def _observe(self, now: float, steps: int) -> None:
        if steps < WARMUP_STEPS:
            return
        if self.baseline is None:
            if self._base_start is None:
                self._base_start = (now, steps)
            elif now - self._base_start[0] >= BASELINE_S and steps > self._base_start[1]:
                self.baseline = (steps - self._base_start[1]) / (now - self._base_start[0])
            return
        self._recent.append((now, steps))
        while len(self._recent) > 2 and now - self._recent[1][0] >= RECENT_S:
            self._recent.popleft()

    def describe(self) -> dict:
        """What the log records: the slowdown and the limit it gives (seconds of training clock)."""
        return {"slowdown": round(self.slowdown(), 3), "limit_s": round(self.effective_limit_s(), 1)}
