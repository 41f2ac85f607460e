"""Training throughput of the paper's BAKU configs, data pipeline included.

Command (quiet machine, 2 threads):
    OMP_NUM_THREADS=2 .venv/bin/python benchmarks/train_throughput.py --steps 12 --rounds 3
Machine it was written for: 2 vCPU Sapphire-Rapids-class Xeon (AVX-512 BF16/AMX), 24 GiB, no GPU.

For each config (Meta-World: 1 camera 84x84, no proprio; LIBERO: 2 cameras 128x128 + 9-d
proprio; batch 64) it writes a dataset to the baku store, then alternates, in one process,
the reference-equivalent path (fp32, NCHW, per-tensor AdamW) and our paths (fp32/bf16,
channels-last, fused AdamW; bf16 with PyTorch layers and with the fused kernels of baku.kernels,
which is what `baku train` runs), each reading real batches through the trainer's prefetching
loader. Reports samples/s, the fraction of step time spent waiting for data, and the fraction of
the machine's measured matmul peak (FLOPs counted with torch's FlopCounterMode). Prints a table,
writes JSON.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import statistics
import tempfile
import time
from pathlib import Path

import numpy as np
import torch

from baku import kernels
from baku.config import apply_overrides, preset
from baku.data import DatasetWriter, Episode
from baku.train.build import build
from baku.train.loader import BatchStream
from baku.train.loop import make_optimizer
from baku.train.memory import retain_freed_memory

CONFIGS = {
    "metaworld": dict(preset="metaworld", cams=1, size=84, proprio=0, action=4),
    "libero": dict(preset="libero", cams=2, size=128, proprio=9, action=7),
}
VARIANTS = {  # name: (precision, channels_last, fused kernels)
    "reference-equivalent fp32": ("fp32", False, False),
    "fp32 + channels_last": ("fp32", True, False),
    "bf16 + channels_last, PyTorch layers": ("bf16", True, False),
    "bf16 + channels_last + fused kernels": ("bf16", True, True),
}


def make_data(root: Path, c: dict, episodes: int = 24, T: int = 120) -> Path:
    rng = np.random.default_rng(0)
    path = root / c["preset"]
    with DatasetWriter(path, meta={"suite": "benchmark"}) as w:
        for i in range(episodes):
            imgs = {f"cam{j}": rng.integers(0, 255, (T, c["size"], c["size"], 3), dtype=np.uint8)
                    for j in range(c["cams"])}
            w.add(Episode(actions=rng.uniform(-1, 1, (T, c["action"])).astype(np.float32), images=imgs,
                          instruction=f"task number {i % 6}", task=str(i % 6),
                          proprio=rng.normal(size=(T, c["proprio"])).astype(np.float32) if c["proprio"] else None))
    return path


def peak_gflops(dtype: torch.dtype, n: int = 2048, reps: int = 10, trials: int = 5) -> float:
    """Best of ``trials`` timings of ``reps`` square matmuls: a peak, so a disturbed trial must not count."""
    a, b = torch.randn(n, n, dtype=dtype), torch.randn(n, n, dtype=dtype)
    for _ in range(2):
        a @ b
    best = 0.0
    for _ in range(trials):
        t = time.perf_counter()
        for _ in range(reps):
            a @ b
        best = max(best, 2 * n ** 3 * reps / (time.perf_counter() - t) / 1e9)
    return best


def setup(data: Path, c: dict, precision: str, channels_last: bool, fused: bool):
    cfg = apply_overrides(preset(c["preset"]), [f"data.path={data}", f"train.precision={precision}",
                                                 f"train.channels_last={channels_last}", "data.val_fraction=0",
                                                 f"train.fused_kernels={fused}"])
    torch.manual_seed(0)
    built = build(cfg, embed_text=False)
    model = built.model
    if channels_last:
        model = model.to(memory_format=torch.channels_last)
    # The authors' code steps the per-tensor AdamW; ours steps the trainer's (fused) one.
    opt = (torch.optim.AdamW(model.parameters(), lr=1e-4, weight_decay=1e-4) if not channels_last
           else make_optimizer(model.parameters(), cfg))
    return cfg, built, model, opt


def step_fn(model, opt, precision):
    def step(batch):
        ctx = torch.autocast("cpu", dtype=torch.bfloat16) if precision == "bf16" else torch.autocast("cpu",
                                                                                                   enabled=False)
        with ctx:
            loss = model.loss(batch)["loss"]
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()
    return step


def flops_per_sample(model, batch) -> float:
    from torch.utils.flop_counter import FlopCounterMode

    with FlopCounterMode(display=False) as fc:
        model.loss(batch)["loss"].backward()
    model.zero_grad(set_to_none=True)
    return fc.get_total_flops() / len(batch["actions"])


def run(args) -> dict:
    torch.set_num_threads(args.threads)
    # All variants run as `baku train` does (train.retain_memory=true): the comparison is of compute
    # paths, and the reference-equivalent path gains from it too (--release-memory: glibc default).
    if not args.release_memory:
        retain_freed_memory()
    if kernels.load() is None:
        raise SystemExit(f"fused kernels unavailable: {kernels.unavailable_reason()}")
    peaks = {"fp32": peak_gflops(torch.float32), "bf16": peak_gflops(torch.bfloat16)}
    results = {"machine": {"cpu": platform.processor() or platform.machine(), "threads": args.threads,
                           "cores": os.cpu_count(), "torch": torch.__version__,
                           "peak_gflops": {k: round(v, 1) for k, v in peaks.items()}}, "rows": []}
    with tempfile.TemporaryDirectory() as tmp:
        for name in args.configs:
            c = CONFIGS[name]
            data = make_data(Path(tmp), c)
            runs = {v: setup(data, c, *VARIANTS[v]) for v in VARIANTS}
            fps = None
            times = {v: [] for v in VARIANTS}
            waits = {v: [] for v in VARIANTS}
            for r in range(args.rounds):  # interleave the variants so machine noise hits all alike
                for v, (cfg, built, model, opt) in runs.items():
                    kernels.set_enabled(cfg.train.fused_kernels)
                    stream = BatchStream(built.train_sampler, r * 1000, r * 1000 + args.steps + 2, 64)
                    step = step_fn(model, opt, VARIANTS[v][0])
                    step(stream.next())  # warm-up
                    step(stream.next())
                    if fps is None:
                        fps = flops_per_sample(model, stream.next())
                        stream = BatchStream(built.train_sampler, r * 1000 + 5, r * 1000 + args.steps + 5, 64)
                    w0, t0 = stream.wait_s, time.perf_counter()
                    for _ in range(args.steps):
                        step(stream.next())
                    times[v].append(time.perf_counter() - t0)
                    waits[v].append(stream.wait_s - w0)
                    stream.close()
            for v in VARIANTS:
                dt = statistics.median(times[v])
                sps = args.steps * 64 / dt
                peak = peaks[VARIANTS[v][0]]
                results["rows"].append({
                    "config": name, "variant": v, "samples_per_s": round(sps, 1),
                    "data_wait_frac": round(statistics.median(w / t for w, t in zip(waits[v], times[v])), 4),
                    "gflop_per_sample": round(fps / 1e9, 3), "frac_of_peak": round(sps * fps / 1e9 / peak, 3)})
    return results


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--configs", nargs="+", default=list(CONFIGS), choices=list(CONFIGS))
    ap.add_argument("--steps", type=int, default=12, help="timed steps per variant per round")
    ap.add_argument("--rounds", type=int, default=3)
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--release-memory", action="store_true",
                    help="leave glibc's default (return freed blocks to the OS), as train.retain_memory=false")
    ap.add_argument("--out", default="benchmarks/results/train_throughput.json")
    args = ap.parse_args()
    res = run(args)
    print(f"machine: {res['machine']}")
    print("| config | variant | samples/s | data wait | GFLOP/sample | of peak |")
    print("|---|---|---|---|---|---|")
    for r in res["rows"]:
        print(f"| {r['config']} | {r['variant']} | {r['samples_per_s']} | {100 * r['data_wait_frac']:.1f}% | "
              f"{r['gflop_per_sample']} | {100 * r['frac_of_peak']:.0f}% |")
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps(res, indent=2))
    print(f"wrote {out}")


if __name__ == "__main__":
    main()
