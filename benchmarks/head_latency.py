"""Inference latency of every action head inside the paper-sized Meta-World BAKU model (batch 1, CPU).

Commands (as run for the committed results; each JSON records the machine, the load before and
after, and says "quiet" only by the rule in benchmarks/machine.py; on a busy 2-core machine the
medians are several times worse, and worse with 2 threads than with 1):
    flock /tmp/baku-heavy.lock env OMP_NUM_THREADS=2 .venv/bin/python benchmarks/head_latency.py --threads 2
    flock /tmp/baku-heavy.lock env OMP_NUM_THREADS=1 .venv/bin/python benchmarks/head_latency.py --threads 1

Model: ``preset("metaworld")`` (1 camera 84x84, no proprio, chunk 10, 4-d actions, GPT trunk
8 layers x 256, FiLM ResNet-18 encoder) with ``model.head=<head>``, randomly initialized
(latency does not depend on the weights or on the fitted k-means/VQ-VAE). For each head it
times ``BakuModel.predict`` (encoder + trunk + head, fp32, inference mode) and the head alone
on a [1, 1, 256] feature, and reports median / p90 / p99 in ms against the 100 ms control budget
(10 Hz), from ``--reps`` calls (default 1,000: a p99 from fewer samples is one or two
observations, so the JSON has ``p99_ms: null`` below 1,000). The diffusion head is timed for
several denoising settings (DDIM 10 is the default; DDPM 100 is the reference's, which takes
~0.2 s a call, so it gets ``--slow-reps`` calls and no p99). Prints a table and writes
benchmarks/results/head_latency_<threads>t.json.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from pathlib import Path

import torch

from baku.config import apply_overrides, preset
from baku.models.baku import BakuModel, ModelSpec, param_counts
from baku.models.text import TEXT_DIM

sys.path.insert(0, str(Path(__file__).resolve().parent))
from machine import load_info, machine_info, percentiles, quiet_label  # noqa: E402

BUDGET_MS = 100.0
DIFFUSION = [("ddim", 10), ("ddim", 5), ("ddim", 25), ("ddpm", 100)]


def build(head: str) -> BakuModel:
    cfg = apply_overrides(preset("metaworld"), [f"model.head={head}"])
    spec = ModelSpec(cameras=["corner"], action_dim=4, image_size=84, instructions=["reach the goal"], fps=10.0)
    stats = {"actions": {"min": [-1.0] * 4, "max": [1.0] * 4, "mean": [0.0] * 4, "std": [1.0] * 4}}
    return BakuModel(cfg, spec, stats).eval()


def timed(fn, reps: int, warmup: int = 5) -> dict:
    for _ in range(warmup):
        fn()
    ms = []
    for _ in range(reps):
        t0 = time.perf_counter()
        fn()
        ms.append((time.perf_counter() - t0) * 1e3)
    return percentiles(ms)  # p99 None below 1,000 calls


def fmt(x) -> str:
    return "—" if x is None else f"{x:.1f}"


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--reps", type=int, default=1000, help="calls per setting (>= 1,000 for a p99)")
    ap.add_argument("--slow-reps", type=int, default=100, help="calls for DDPM 100 (~0.2 s each; no p99)")
    ap.add_argument("--heads", default="mlp,gmm,bet,vqbet,diffusion")
    ap.add_argument("--out", default="", help="JSON path (default benchmarks/results/head_latency_<threads>t.json)")
    args = ap.parse_args()
    args.out = args.out or f"benchmarks/results/head_latency_{args.threads}t.json"
    torch.set_num_threads(args.threads)
    torch.manual_seed(0)
    before = load_info()
    batch = {"images": torch.randint(0, 256, (1, 1, 1, 84, 84, 3), dtype=torch.uint8),
             "lang": torch.randn(1, TEXT_DIM)}
    rows = []
    for name in args.heads.split(","):
        model = build(name)
        feat = torch.randn(1, 1, model.cfg.model.hidden_dim)
        settings = DIFFUSION if name == "diffusion" else [(None, None)]
        for sampler, steps in settings:
            if sampler is not None:
                model.head.sampler, model.head.inference_steps = sampler, steps
            reps = args.reps if (steps or 0) <= 25 else min(args.reps, args.slow_reps)
            with torch.inference_mode():
                full = timed(lambda: model.predict(batch), reps)
                head = timed(lambda: model.head.predict(feat), reps)
            label = name if sampler is None else f"diffusion ({sampler} {steps} steps)"
            rows.append({"head": name, "setting": label, "denoising_steps": steps, "sampler": sampler,
                         "head_params": param_counts(model)["head"], "total_params": param_counts(model)["total"],
                         "reps": reps, "model": full, "head_only": head, "within_budget": full["p90_ms"] < BUDGET_MS})
            print(f"{label:32s} model {full['median_ms']:7.1f} ms (p90 {full['p90_ms']:7.1f}, p99 {fmt(full['p99_ms'])})   "
                  f"head {head['median_ms']:7.2f} ms   head params {rows[-1]['head_params']:>9,}", flush=True)
    header = {"command": f"OMP_NUM_THREADS={os.environ.get('OMP_NUM_THREADS', '')} .venv/bin/python "
                         f"benchmarks/head_latency.py --threads {args.threads} --reps {args.reps} "
                         f"--slow-reps {args.slow_reps}",
              "machine": machine_info(), "threads": args.threads,
              "load": quiet_label(before, load_info(), own_threads=args.threads), "batch": 1, "budget_ms": BUDGET_MS,
              "model": "preset metaworld: 1 camera 84x84, chunk 10, action_dim 4, GPT 8x256, fp32"}
    print(f"\n{header['machine']['cpu']}, {args.threads} threads: {header['load']['label']}")
    print(f"\n| head | calls | model median ms | p90 ms | p99 ms | head only median ms | p90 within {BUDGET_MS:.0f} ms |")
    print("|---|---|---|---|---|---|---|")
    for r in rows:
        print(f"| {r['setting']} | {r['reps']} | {r['model']['median_ms']:.1f} | {r['model']['p90_ms']:.1f} | "
              f"{fmt(r['model']['p99_ms'])} | {r['head_only']['median_ms']:.2f} | "
              f"{'yes' if r['within_budget'] else 'no'} |")
    Path(args.out).parent.mkdir(parents=True, exist_ok=True)
    Path(args.out).write_text(json.dumps({"header": header, "rows": rows}, indent=2))
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
