"""Training throughput beside one competing busy process: fixed threads vs ``train.adapt_threads``.

Command (the lock serialises heavy runs on the shared machine; the run records its load):
    flock /tmp/baku-heavy.lock .venv/bin/python benchmarks/contention.py
    flock /tmp/baku-heavy.lock env ONEDNN_MAX_CPU_ISA=AVX512_CORE .venv/bin/python benchmarks/contention.py \
        --precisions fp32 --out benchmarks/results/contention_avx512core.json   # oneDNN without bf16/AMX
Machine it was written for: 2 vCPU Sapphire-Rapids-class Xeon (AVX-512 BF16/AMX), no GPU.

Meta-World-sized training (preset ``metaworld``: 1 camera 84x84, batch 64, channels_last, fused
kernels, the trainer's AdamW) on a synthetic store of those shapes read through the trainer's
prefetching loader. For each load -- ``quiet``, one python busy loop (``while True: pass``, one
thread) at ``nice 10``, the same at normal priority (``nice0``) -- and each precision, it runs, in
one process and interleaved (the order alternates by round):

- ``fixed 2``: 2 threads, as training ran before ``train.adapt_threads``;
- ``adaptive``: starts at 2 threads with a fresh :class:`baku.train.contention.ThreadGovernor`
  reading the real /proc, as the trainer does; its figure includes finding the load (a 1.5 s
  window, then a trial of a few steps), and ``steady`` is the rate after its last change (the whole
  cell's when none);
- ``fixed 1``: 1 thread, the best a fixed choice can do under load.

Each cell runs ``--seconds`` of steps after one untimed warm-up step. The committed JSONs are from
``--seconds 6``: too short for the adaptive cell to finish its trial where stalled steps take 1.5 s
(fp32 beside a normal-priority loop); use 12 or more for the onset-included figure. The table gives samples/s and
the fraction of ``fixed 2`` quiet (the item's target: adaptive keeps >= 40% with one competitor).
"""

from __future__ import annotations

import argparse
import os
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import torch

from baku import kernels
from baku.train.contention import OwnCpu, ThreadGovernor
from baku.train.loader import BatchStream
from baku.train.memory import retain_freed_memory

sys.path.insert(0, str(Path(__file__).resolve().parent))
from machine import load_info, machine_info, quiet_label, write_result  # noqa: E402
from train_throughput import CONFIGS, make_data, setup, step_fn  # noqa: E402

LOADS = {"quiet": None, "nice10": 10, "nice0": 0}
VARIANTS = ("fixed 2", "adaptive", "fixed 1")
BUSY = "while True: pass"


def competitor(nice: int | None):
    """One single-threaded busy process at ``nice`` (None: none)."""
    if nice is None:
        return None
    p = subprocess.Popen(["nice", "-n", str(nice), sys.executable, "-c", BUSY])
    time.sleep(1.0)  # let the scheduler place it
    return p


def cell(run, precision: str, variant: str, seconds: float, first_step: int, threads: int) -> dict:
    """``seconds`` of training steps; samples/s, and the governor's record for ``adaptive``."""
    cfg, built, model, opt = run
    kernels.set_enabled(True)
    torch.set_num_threads(1 if variant == "fixed 1" else threads)
    gov = ThreadGovernor(threads, read_own=OwnCpu()) if variant == "adaptive" else None
    step = step_fn(model, opt, precision)
    stream = BatchStream(built.train_sampler, first_step, first_step + 100_000, 64)
    try:
        step(stream.next())  # warm-up, untimed (the governor does not time its first step either)
        if gov is not None:
            gov.step(0)
        n, t0, steady = 0, time.perf_counter(), None
        while time.perf_counter() - t0 < seconds:
            step(stream.next())
            n += 1
            if gov is not None and (ch := gov.step(n)) is not None:
                steady = (n, time.perf_counter())
    finally:
        stream.close()
    dt = time.perf_counter() - t0
    row = {"samples_per_s": n * 64 / dt, "steps": n}
    if gov is not None:
        row.update(final_threads=gov.threads, trials=gov.trials, others_cores=gov.others,
                   changes=[{"step": c.step, "from": c.previous, "to": c.threads, "others": round(c.others, 2),
                             "step_s": [round(x, 3) for x in c.step_s]} for c in gov.changes])
        if steady is None:  # no change: the whole cell ran at its starting count
            row["steady_samples_per_s"] = row["samples_per_s"]
        elif n > steady[0]:
            row["steady_samples_per_s"] = (n - steady[0]) * 64 / (time.perf_counter() - steady[1])
    return row


def run(args) -> dict:
    retain_freed_memory()  # as `baku train` (train.retain_memory=true)
    torch.set_num_threads(args.threads)
    before = load_info()
    c = CONFIGS["metaworld"]
    results = {"command": " ".join([f"ONEDNN_MAX_CPU_ISA={os.environ.get('ONEDNN_MAX_CPU_ISA', '')}",
                                    Path(sys.executable).name, *sys.argv]),
               "machine": {**machine_info(), "threads": args.threads}, "seconds_per_cell": args.seconds,
               "rounds": args.rounds, "competitor": f"{sys.executable} -c '{BUSY}' under nice -n N", "cells": []}
    with tempfile.TemporaryDirectory() as tmp:
        data, _, _ = make_data(Path(tmp), c)
        runs = {p: setup(data, c, p, True, True) for p in args.precisions}
        for r in range(args.rounds):
            for load in args.loads:
                proc = competitor(LOADS[load])
                try:
                    for p in args.precisions:
                        order = VARIANTS if r % 2 == 0 else VARIANTS[::-1]
                        for i, v in enumerate(order):
                            row = cell(runs[p], p, v, args.seconds, 1000 * (r * 10 + i), args.threads)
                            row.update(round=r, load=load, precision=p, variant=v)
                            results["cells"].append(row)
                            print(f"round {r} {load:6s} {p} {v:8s}: {row['samples_per_s']:6.1f} samples/s"
                                  + (f" (threads {row['final_threads']}, steady "
                                     f"{row.get('steady_samples_per_s', float('nan')):.1f})" if v == "adaptive"
                                     else ""), flush=True)
                finally:
                    if proc is not None:
                        proc.kill()
                        proc.wait()
    # own threads: 2 compute threads and the competitor the benchmark itself starts
    results["load"] = quiet_label(before, load_info(), own_threads=args.threads + 1)
    results["summary"] = summarize(results["cells"], args)
    return results


def summarize(cells: list[dict], args) -> list[dict]:
    """Median samples/s over rounds per (precision, load, variant), and the fraction of fixed-2 quiet."""
    out = []
    for p in args.precisions:
        def med(load, v, key="samples_per_s"):
            xs = [x[key] for x in cells if x["precision"] == p and x["load"] == load and x["variant"] == v
                  and key in x]
            return statistics.median(xs) if xs else None
        quiet = med("quiet", "fixed 2")
        for load in args.loads:
            for v in VARIANTS:
                s = med(load, v)
                row = {"precision": p, "load": load, "variant": v, "samples_per_s": round(s, 1),
                       "of_fixed2_quiet": round(s / quiet, 3) if quiet else None}
                if v == "adaptive":
                    st = med(load, v, "steady_samples_per_s")
                    row["steady_samples_per_s"] = round(st, 1) if st else None
                    row["final_threads"] = [x["final_threads"] for x in cells if x["precision"] == p
                                            and x["load"] == load and x["variant"] == v]
                out.append(row)
    return out


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--precisions", nargs="+", default=["bf16", "fp32"], choices=["bf16", "fp32"])
    ap.add_argument("--loads", nargs="+", default=list(LOADS), choices=list(LOADS))
    ap.add_argument("--seconds", type=float, default=8.0, help="timed seconds per cell")
    ap.add_argument("--rounds", type=int, default=2)
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--out", default="benchmarks/results/contention.json")
    args = ap.parse_args()
    res = run(args)
    m = res["machine"]
    print(f"machine: {m['cpu']}, native bf16 {m['native_bf16']}, {args.threads} threads; {res['load']['label']}")
    print("| precision | competitor | variant | samples/s | of fixed-2 quiet | adaptive: steady samples/s, "
          "final threads |")
    print("|---|---|---|---|---|---|")
    for s in res["summary"]:
        extra = (f"{s['steady_samples_per_s']}, {s['final_threads']}" if s["variant"] == "adaptive" else "")
        print(f"| {s['precision']} | {s['load']} | {s['variant']} | {s['samples_per_s']} | "
              f"{100 * s['of_fixed2_quiet']:.0f}% | {extra} |")
    write_result(args.out, res)


if __name__ == "__main__":
    main()
