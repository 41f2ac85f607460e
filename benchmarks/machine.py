"""What every benchmark records about the machine it ran on, and whether the run may be called quiet.

Every script in ``benchmarks/`` imports this module so that each JSON it writes carries the same
facts: the CPU model and the flags that decide which precision is fast (``avx512_bf16``,
``amx_bf16``; without them bf16 is emulated and slow), torch's version and threads, and the load
average before and after the run. A figure without these cannot be compared with another.

The quiet rule (also in docs/performance.md, "Quiet runs"):

    quiet  <=>  load1(start) < 1.0  and  load1(end) - own_threads < 1.0

``load1`` is the first field of ``/proc/loadavg`` (the kernel's 1-minute average of runnable
tasks). At the start the benchmark has not begun its work, so the start figure is other jobs
alone. At the end the average includes the benchmark's own compute threads (at most
``own_threads`` runnable at once), so those are subtracted. Anything else is labelled "loaded"
with the figures, never "quiet". The rule is deliberately simple: a load spike in the middle of
a long run that has decayed by the end is not seen, which is why long runs should also be
interleaved (the compared variants alternate, so noise hits all alike).

    from machine import machine_info, load_info, quiet_label  # scripts here: their folder is sys.path[0]
    before = load_info()
    ... run ...
    after = load_info()
    record = {"machine": machine_info(), "load": quiet_label(before, after, own_threads=2)}
"""

from __future__ import annotations

import os
import platform
import time

QUIET_LOAD = 1.0  # 1-minute load average below which a 2-core machine counts as otherwise idle
FLAGS = ("avx512f", "avx512_bf16", "amx_bf16", "amx_tile", "avx512_vnni", "avx_vnni")


def _cpuinfo() -> tuple[str, set[str]]:
    """(model name, flag set) from /proc/cpuinfo; ("", set()) where there is none (macOS, Windows)."""
    try:
        with open("/proc/cpuinfo") as f:
            text = f.read()
    except OSError:
        text = ""
    model, flags = "", set()
    for line in text.splitlines():
        key, _, val = line.partition(":")
        key = key.strip()
        if key == "model name" and not model:
            model = val.strip()
        elif key in ("flags", "Features") and not flags:  # "Features" on ARM
            flags = set(val.split())
        if model and flags:
            break
    try:  # with AMD's core generation and family/model: 'AMD EPYC' alone names Zen 1 to Zen 4
        from baku.train.precision import _proc_model

        model = _proc_model(text) or model
    except ImportError:  # the client-only environment has no baku
        pass
    return model or platform.processor() or platform.machine(), flags


def machine_info() -> dict:
    """CPU model, bf16-relevant flags (True/False each), cores, torch version, capability and threads.

    ``native_bf16`` is True when the CPU has AVX-512 BF16 or AMX-BF16 instructions: only then is
    bf16 autocast faster than fp32 on CPU (platform notes: 4.2 vs 1.6-2.0 CPU-s per step without).
    """
    model, flags = _cpuinfo()
    info = {"cpu": model, "cores": os.cpu_count(), "flags": {f: f in flags for f in FLAGS},
            "python": platform.python_version(), "platform": platform.platform()}
    info["native_bf16"] = info["flags"]["avx512_bf16"] or info["flags"]["amx_bf16"]
    try:
        import torch

        info.update(torch=torch.__version__, torch_threads=torch.get_num_threads(),
                    torch_cpu_capability=torch.backends.cpu.get_cpu_capability())
    except ImportError:  # the client-only environment has no torch
        info["torch"] = None
    info["omp_num_threads"] = os.environ.get("OMP_NUM_THREADS")
    # set to AVX512_CORE, oneDNN runs as on an AVX-512 CPU without bf16/AMX (docs/performance.md)
    info["onednn_max_cpu_isa"] = os.environ.get("ONEDNN_MAX_CPU_ISA")
    info["source"] = source_info()
    return info


def source_info() -> dict:
    """The commit the benchmark ran from and the source files that differed from it (uncommitted
    edits change what is measured: a figure from a dirty tree names the files)."""
    import subprocess

    root = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
    try:
        head = subprocess.run(["git", "rev-parse", "--short", "HEAD"], cwd=root, capture_output=True, text=True,
                              timeout=10).stdout.strip()
        dirty = subprocess.run(["git", "status", "--porcelain", "--", "src", "clients", "benchmarks"], cwd=root,
                               capture_output=True, text=True, timeout=10).stdout.split("\n")
    except (OSError, subprocess.SubprocessError):
        return {"commit": None, "modified": None}
    return {"commit": head or None, "modified": [ln[3:] for ln in dirty if ln.strip()]}


def load_info() -> dict:
    """The load average now: 1/5/15-minute figures, runnable/total tasks, and a UTC time stamp."""
    try:
        with open("/proc/loadavg") as f:
            fields = f.read().split()
        avg = [float(x) for x in fields[:3]]
        running, total = (int(x) for x in fields[3].split("/"))
    except (OSError, ValueError, IndexError):
        avg, running, total = list(os.getloadavg()), None, None
    return {"load1": avg[0], "load5": avg[1], "load15": avg[2], "runnable": running, "tasks": total,
            "utc": time.strftime("%Y-%m-%d %H:%M:%S", time.gmtime())}


def is_quiet(before: dict, after: dict, own_threads: int) -> bool:
    """The rule in this module's docstring: other jobs' 1-min load < 1.0 at start and at end."""
    return before["load1"] < QUIET_LOAD and after["load1"] - own_threads < QUIET_LOAD


def quiet_label(before: dict, after: dict, own_threads: int = 1) -> dict:
    """Load record for a JSON: both samples, the verdict, and a label a table may print as is.

    ``own_threads``: how many threads of this benchmark compute at once (torch threads, plus a
    server process's threads where the benchmark starts one).
    """
    quiet = is_quiet(before, after, own_threads)
    label = (f"quiet (load {before['load1']:.2f} at start, {after['load1']:.2f} at end)" if quiet else
             f"loaded: load average {before['load1']:.2f} at start, {after['load1']:.2f} at end "
             f"(own threads {own_threads}); an upper bound on time")
    return {"before": before, "after": after, "own_threads": own_threads, "quiet": quiet,
            "rule": f"load1(start) < {QUIET_LOAD} and load1(end) - own_threads < {QUIET_LOAD}", "label": label}


def percentiles(ms: list[float], min_n_p99: int = 1000) -> dict:
    """median / p90 / p99 / min / max of latencies in ms; p99 only from >= ``min_n_p99`` samples.

    With fewer samples the 99th percentile is one or two observations, not a tail estimate: the
    key is then None so no table can print it by mistake.
    """
    s = sorted(float(x) for x in ms)
    n = len(s)

    def q(p: float) -> float:  # linear interpolation between closest ranks, as numpy's default
        i = p * (n - 1)
        lo = int(i)
        return s[lo] + (s[min(lo + 1, n - 1)] - s[lo]) * (i - lo)

    return {"n": n, "median_ms": q(0.5), "p90_ms": q(0.9), "p95_ms": q(0.95),
            "p99_ms": q(0.99) if n >= min_n_p99 else None, "min_ms": s[0], "max_ms": s[-1]}


if __name__ == "__main__":
    import json

    b = load_info()
    print(json.dumps({"machine": machine_info(), "load": quiet_label(b, load_info(), 0)}, indent=1))


def write_result(out, record: dict, indent: int = 2) -> None:
    """Write a benchmark's JSON record to ``out`` (creating its folder) and say where."""
    import json
    from pathlib import Path

    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps(record, indent=indent))
    print(f"wrote {out}")
