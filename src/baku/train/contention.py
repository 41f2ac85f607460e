"""Training threads that follow a busy machine (``train.adapt_threads``, on by default on CPU).

Why. torch's OpenMP team synchronises at a barrier after every parallel op, and its threads spin
there. When another busy process takes one of the cores a team thread runs on, every op waits for
the descheduled thread: on our 2-core Xeon (AMX), Meta-World training at 2 threads fell from 368 to
66 samples/s (bf16) and from 208 to 61 (fp32) beside ONE python busy loop at normal priority, and to
199 / 130 beside one at ``nice 10``; at 1 thread (no barrier) the same step kept 254-277 (bf16) and
115 (fp32) samples/s under either competitor. ``OMP_WAIT_POLICY=PASSIVE`` is read once when libgomp
starts (it cannot be switched for a phase) and cost 45% (bf16) / 41% (fp32) here when quiet. The
number of threads, though, can be changed between steps: ``torch.set_num_threads`` sets the OpenMP
team of the next parallel region (ATen, oneDNN and baku's fused kernels, which share torch's
libgomp), checked here by the process's CPU time per wall second (2.0 -> 1.0 -> 2.0 in one process).

How. :class:`ThreadGovernor` is told about every finished step. Every ``interval`` seconds it reads
the CPU time of the whole machine (``/proc/stat``, the CPUs this process may run on) and of this
process plus its DataLoader workers (``/proc/<pid>/stat``), and derives how many cores OTHER
processes used meanwhile (an evaluation child of ours counts as other: it competes like any job).
It proposes ``cores - reserved - ceil(others - slack)`` threads (``reserved``: the data workers'
cores, already planned by ``train.threads``), never above the configured count, never below 1.
It then *measures* instead of trusting the rule: a trial runs at least ``trial_steps`` steps and
``interval`` seconds at the proposed count (the first step after a switch is not timed) and keeps it
only if its mean step time beats the mean at the current count over the last window by ``margin``.
Means, not medians: beside a ``nice 10`` loop the 2-thread team stalls on some steps only, so the
median step looked fast while the throughput was not (two trials were wrongly rejected that way);
otherwise it goes back and holds (``hold_s``, doubling after each rejected trial up to
``hold_max_s``) unless others' load changes by ``release`` cores. Going down needs
``down_windows`` (2) consecutive readings that ask for it, and the baseline is the last of them:
the window in which a competitor starts mixes fast quiet steps with stalled ones, and a trial
measured against it was rejected in a real run. Going up needs ``up_windows`` (3), so a competitor
that pauses for a few seconds does not make it flap. The fp32 case beside a ``nice 10`` loop is why the trial exists: there 2 threads stayed
faster (130 vs 116 samples/s) although the rule proposed 1.

Readers and the clock are injectable (tests drive the decisions with synthetic /proc readings).
Where /proc is missing (macOS, Windows) the governor does nothing and says so once.
"""

from __future__ import annotations

import math
import os
import statistics
import time
from collections import deque
from dataclasses import dataclass
from typing import Callable, Iterable

_TICK = os.sysconf("SC_CLK_TCK") if hasattr(os, "sysconf") else 100


def allowed_cpus() -> frozenset[int]:
    """The CPUs this process may run on (its affinity mask; all CPUs where there is none)."""
    try:
        return frozenset(os.sched_getaffinity(0))
    except (AttributeError, OSError):
        return frozenset(range(os.cpu_count() or 1))


def read_busy_seconds(cpus: Iterable[int], text: str | None = None) -> float | None:
    """Busy CPU-seconds since boot summed over ``cpus`` from /proc/stat's ``cpuN`` lines:
    user + nice + system + irq + softirq + steal (guest time is already inside user and nice;
    idle and iowait are not busy). Steal counts: a vCPU the hypervisor took stalls the team too."""
    if text is None:
        try:
            with open("/proc/stat") as f:
                text = f.read()
        except OSError:
            return None
    cpus = set(cpus)
    total, seen = 0, False
    for line in text.splitlines():
        name, *vals = line.split() or [""]
        if not (name.startswith("cpu") and name[3:].isdigit()):
            continue  # the aggregate "cpu" line and every non-CPU line
        if int(name[3:]) not in cpus:
            continue
        v = [int(x) for x in vals] + [0] * 8
        total += v[0] + v[1] + v[2] + v[5] + v[6] + v[7]
        seen = True
    return total / _TICK if seen else None


def read_process_seconds(pid: int | str = "self", text: str | None = None) -> float | None:
    """utime + stime of one process (all its threads) in seconds, from /proc/<pid>/stat."""
    if text is None:
        try:
            with open(f"/proc/{pid}/stat") as f:
                text = f.read()
        except OSError:
            return None
    fields = text[text.rindex(")") + 2:].split()  # the command name may hold spaces and parentheses
    return (int(fields[11]) + int(fields[12])) / _TICK


def loader_worker_pids(stream) -> list[int]:
    """PIDs of a BatchStream's DataLoader worker processes (none with the default prefetch thread).
    Their CPU is ours: ``train.threads`` already leaves them their cores."""
    workers = getattr(getattr(stream, "_it", None), "_workers", None) or []
    return [w.pid for w in workers if getattr(w, "pid", None)]


@dataclass(frozen=True)
class Change:
    """A kept change of the thread count (what the trainer prints and logs)."""

    step: int
    previous: int
    threads: int
    others: float
    """Cores other processes used in the window that prompted the trial."""
    step_s: tuple[float, float]
    """Mean step time (s) at ``previous`` and at ``threads``."""

    def log_line(self, cores: int) -> str:
        why = (f"other processes use {self.others:.1f} of {cores} cores" if self.threads < self.previous
               else f"other processes now use {self.others:.1f} of {cores} cores")
        return (f"threads: {self.previous} -> {self.threads} at step {self.step} ({why}; step "
                f"{self.step_s[0]:.2f} s at {self.previous}, {self.step_s[1]:.2f} s at {self.threads}); "
                f"train.adapt_threads=false keeps them fixed")


class ThreadGovernor:
    """Adapts torch's thread count to the other processes' load; call :meth:`step` after each step."""

    def __init__(self, max_threads: int, *, cores: int | None = None, reserved: int = 0, interval: float = 1.5,
                 slack: float = 0.25, margin: float = 0.05, down_windows: int = 2, up_windows: int = 3,
                 trial_steps: int = 4, hold_s: float = 10.0, hold_max_s: float = 300.0, release: float = 0.3,
                 read_busy: Callable[[], float | None] | None = None,
                 read_own: Callable[[], float | None] | None = None,
                 clock: Callable[[], float] = time.monotonic,
                 set_threads: Callable[[int], None] | None = None):
        cpus = allowed_cpus()
        self.cores = cores or len(cpus)
        self.max_threads, self.reserved = max(1, max_threads), reserved
        self.interval, self.slack, self.margin = interval, slack, margin
        self.down_windows, self.up_windows, self.trial_steps = down_windows, up_windows, trial_steps
        self.release = release
        self.hold_base, self.hold_max = hold_s, hold_max_s
        self._read_busy = read_busy or (lambda: read_busy_seconds(cpus))
        self._read_own = read_own or read_process_seconds
        self._clock = clock
        if set_threads is None:
            import torch

            set_threads = torch.set_num_threads
        self._set = set_threads
        self.threads = self.max_threads
        self.others: float | None = None  # cores used by other processes in the last window
        self.changes: list[Change] = []
        self.trials = 0
        self.available = True
        self._last_step: float | None = None
        self._window: tuple[float, float, float] | None = None  # (clock, busy, own) at the window start
        self._times: list[float] = []  # step times at self.threads in the current window
        self._trial: dict | None = None
        self._votes = 0  # consecutive readings that asked for the same direction (+ up, - down)
        self._hold_until, self._hold_others, self._hold = -math.inf, 0.0, hold_s

    # -- readings ------------------------------------------------------------------------------
    def _reading(self) -> tuple[float, float, float] | None:
        busy, own = self._read_busy(), self._read_own()
        if busy is None or own is None:
            return None
        return self._clock(), busy, own

    def _restart_window(self) -> None:
        self._window, self._times = self._reading(), []

    def proposal(self, others: float) -> int:
        """Threads for a window in which other processes used ``others`` cores."""
        free = self.cores - self.reserved - math.ceil(others - self.slack - 1e-9)
        return max(1, min(self.max_threads, free))

    # -- the per-step call ---------------------------------------------------------------------
    def step(self, step: int) -> Change | None:
        """Record the step that just finished (``step`` = steps done); returns a kept change or None."""
        if not self.available:
            return None
        now = self._clock()
        if self._last_step is None:  # the first step (warm-up) is not timed
            self._last_step = now
            self._restart_window()
            if self._window is None:
                self.available = False
                print(f"threads: /proc is not readable here; train.adapt_threads leaves {self.threads} threads",
                      flush=True)
            return None
        dt, self._last_step = now - self._last_step, now
        if self._trial is not None:
            return self._trial_step(step, dt)
        self._times.append(dt)
        if now - self._window[0] < self.interval:
            return None
        end = self._reading()
        if end is None:
            return None
        t0, busy0, own0 = self._window
        elapsed = end[0] - t0
        self.others = max(0.0, ((end[1] - busy0) - (end[2] - own0)) / elapsed) if elapsed > 0 else 0.0
        base = list(self._times)
        self._window, self._times = end, []
        want = self.proposal(self.others)
        held = now < self._hold_until and abs(self.others - self._hold_others) < self.release
        if want == self.threads:
            self._votes = 0
            return None
        up = want > self.threads
        self._votes = (max(self._votes, 0) + 1) if up else (min(self._votes, 0) - 1)
        if abs(self._votes) < (self.up_windows if up else self.down_windows) or held:
            return None
        self._trial = {"from": self.threads, "to": want, "base": base, "times": [], "skip": 1,
                       "others": self.others}
        self.trials += 1
        self._set(want)
        self.threads = want
        return None

    def _trial_step(self, step: int, dt: float) -> Change | None:
        tr = self._trial
        if tr["skip"]:
            tr["skip"] -= 1
            return None
        tr["times"].append(dt)
        if len(tr["times"]) < self.trial_steps or sum(tr["times"]) < self.interval:
            return None
        self._trial, self._votes = None, 0
        before, after = statistics.fmean(tr["base"]), statistics.fmean(tr["times"])
        if after < before * (1 - self.margin):  # faster: keep it
            self._hold = self.hold_base
            change = Change(step, tr["from"], tr["to"], tr["others"], (before, after))
            self.changes.append(change)
            self._restart_window()
            return change
        self._set(tr["from"])  # not faster: go back, and leave it for a while
        self.threads = tr["from"]
        self._hold_until, self._hold_others = self._clock() + self._hold, tr["others"]
        self._hold = min(self.hold_max, 2 * self._hold)
        self._restart_window()
        return None

    def metrics(self) -> dict:
        """What the trainer adds to each log row."""
        row = {"threads": self.threads, "thread_changes": len(self.changes), "thread_trials": self.trials}
        if self.others is not None:
            row["others_cores"] = round(self.others, 2)
        return row


class OwnCpu:
    """CPU-seconds of this process plus its worker processes, accumulated so that a worker which
    exits (its time leaves the sum) or starts (its time since its start enters it) does not make a
    window's own CPU jump: each pid contributes only what it used between two readings."""

    def __init__(self, worker_pids: Callable[[], list[int]] = list,
                 read: Callable[[int | str], float | None] = read_process_seconds):
        self._pids, self._read = worker_pids, read
        self._last: dict[int | str, float] = {}
        self.total = 0.0

    def __call__(self) -> float | None:
        now = {}
        for pid in ["self", *self._pids()]:
            v = self._read(pid)
            if v is not None:
                now[pid] = v
        if "self" not in now:
            return None
        self.total += sum(v - self._last[p] for p, v in now.items() if p in self._last)
        self._last = now
        return self.total


def governor_for(enabled: bool, threads: int, workers: int, worker_pids: Callable[[], list[int]] = list
                 ) -> ThreadGovernor | None:
    """The trainer's governor (None when off); own CPU: this process and its DataLoader workers."""
    return ThreadGovernor(threads, reserved=workers, read_own=OwnCpu(worker_pids)) if enabled else None
