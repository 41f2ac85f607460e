"""Why one robot at 10 Hz is served slower than sixteen: the forward pass after an idle gap.

    flock /tmp/baku-heavy.lock .venv/bin/python benchmarks/idle_gap.py --threads 2

``baku serve``'s ONNX inference took 6.2 ms per request at one robot (10 Hz: the server idles ~95 ms
between requests) against 3.9 ms at sixteen robots and 3.3 ms back to back in ``Policy.act``
(issue 15, README). This script times the same exported forward (``ExportedNetwork.run``, Meta-World
size by default, batch 1) after gaps of different lengths spent in one of two ways:

- ``sleep``: ``time.sleep`` (the process blocks; its vCPUs may halt, the hypervisor may run others
  on them and their caches may be refilled by other work): what a server waiting on a socket does;
- ``spin``: a busy loop on the clock for the same time (this thread keeps its core awake and does
  not touch memory, so only what other processes do can evict the weights).

If ``spin`` keeps the back-to-back time while ``sleep`` does not, the cost is the idle core's wake-up
(and what ran on it meanwhile), not the network; if both are slow, the weights left the caches.
Cells alternate sample by sample (gap, mode), so a change of the machine's load hits all alike.
Writes benchmarks/results/idle_gap.json (machine, load before/after, each cell's percentiles).
"""

from __future__ import annotations

import argparse
import os
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
from machine import load_info, machine_info, percentiles, quiet_label, write_result  # noqa: E402
from runtime_latency import SIZES  # noqa: E402


def spin_for(seconds: float) -> None:
    end = time.perf_counter() + seconds
    while time.perf_counter() < end:
        pass


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--threads", type=int, default=2, help="ONNX Runtime intra-op threads")
    ap.add_argument("--size", default="metaworld", choices=sorted(SIZES))
    ap.add_argument("--gaps-ms", default="0,5,20,50,95")
    ap.add_argument("--modes", default="sleep,spin")
    ap.add_argument("--quantize", default="", choices=["", "int8"],
                    help="time the export's int8 copy (baku export --quantize int8): about a third of the bytes")
    ap.add_argument("--samples", type=int, default=1000, help="timed forwards per cell (>= 1,000 for a p99)")
    ap.add_argument("--out", default="benchmarks/results/idle_gap.json")
    args = ap.parse_args()
    gaps = [float(g) for g in args.gaps_ms.split(",")]
    modes = [m for m in args.modes.split(",") if m]
    for m in modes:
        if m not in ("sleep", "spin"):
            ap.error(f"--modes: {m!r} is not sleep or spin")
    from baku.export.onnx_export import example_inputs, export_onnx
    from baku.policy import Policy
    from baku.serve.random_checkpoint import random_checkpoint
    from baku_client.exported import ExportedNetwork

    before = load_info()
    with tempfile.TemporaryDirectory() as tmp:
        size = dict(SIZES[args.size])
        size.pop("target_p99_ms")
        ck = random_checkpoint(Path(tmp) / "ck", **size)
        pol = Policy.from_checkpoint(ck, runtime="torch")
        export_onnx(pol.model, pol.meta, Path(tmp) / "onnx", log=lambda s: None)
        folder = Path(tmp) / "onnx"
        if args.quantize:
            from baku.export.quantize import quantize_export

            quantize_export(folder, Path(tmp) / args.quantize, args.quantize, log=lambda s: None)
            folder = Path(tmp) / args.quantize
        net = ExportedNetwork(folder, threads=args.threads)
        feeds = example_inputs(net.meta["inputs"], 1, len(net.meta["instructions"]))
        for _ in range(50):
            net.session.run(None, feeds)
        # a zero gap is one cell, back to back (sleeping or spinning for 0 ms is the same thing)
        cells = [(0.0, "none")] * (0.0 in gaps) + [(g, m) for g in gaps if g > 0 for m in modes]
        ms: dict[tuple[float, str], list[float]] = {c: [] for c in cells}
        t_start = time.perf_counter()
        for i in range(args.samples):
            for gap, mode in (cells if i % 2 == 0 else cells[::-1]):
                if mode == "sleep":
                    time.sleep(gap / 1e3)
                elif mode == "spin":
                    spin_for(gap / 1e3)
                else:
                    net.session.run(None, feeds)  # back to back: one untimed forward right before
                t = time.perf_counter()
                net.session.run(None, feeds)
                ms[(gap, mode)].append((time.perf_counter() - t) * 1e3)
            if (i + 1) % 100 == 0:
                print(f"{i + 1}/{args.samples} rounds, {time.perf_counter() - t_start:.0f} s", flush=True)
    rows = [{"gap_ms": g, "mode": m, **percentiles(v)} for (g, m), v in ms.items()]
    print(f"{'gap ms':>7s} {'mode':6s} {'p50':>6s} {'p90':>6s} {'p99':>6s}")
    for r in rows:
        p99 = "—" if r["p99_ms"] is None else f"{r['p99_ms']:.2f}"
        print(f"{r['gap_ms']:7.0f} {r['mode']:6s} {r['median_ms']:6.2f} {r['p90_ms']:6.2f} {p99:>6s}")
    after = load_info()
    cmd = (f".venv/bin/python benchmarks/idle_gap.py --threads {args.threads} --size {args.size} "
           f"--gaps-ms {args.gaps_ms} --modes {args.modes} --samples {args.samples}"
           + (f" --quantize {args.quantize}" if args.quantize else ""))
    record = {"command": cmd, "machine": machine_info(), "threads": args.threads, "size": args.size,
              "model_mib": round(net.model_bytes / 2**20, 1), "quantize": args.quantize or None,
              "timed": "ExportedNetwork.session.run, batch 1, after a gap spent sleeping or spinning",
              "order": "cells alternate sample by sample, reversed every other round",
              "load": quiet_label(before, after, own_threads=args.threads),
              "omp_num_threads": os.environ.get("OMP_NUM_THREADS"), "rows": rows}
    print(f"# {record['machine']['cpu']}: {record['load']['label']}")
    write_result(Path(args.out), record, indent=1)
    return 0


if __name__ == "__main__":
    sys.exit(main())
