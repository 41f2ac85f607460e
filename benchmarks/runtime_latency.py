"""Batch-1 policy step (checks + history + forward + temporal ensembling), PyTorch vs ONNX Runtime.

    flock /tmp/baku-heavy.lock env OMP_NUM_THREADS=2 .venv/bin/python benchmarks/runtime_latency.py --threads 2

For each size, one random-weight checkpoint of the real BAKU architecture (latency does not depend on
the weights) is loaded twice in this process: ``Policy.from_checkpoint(ck)`` (torch, eager,
inference mode, fp32) and ``Policy.from_checkpoint(ck, runtime="onnx")`` (its export, ONNX Runtime,
fp32). Each step times ``policy.act(obs)`` of both, in alternating order (so drift in the machine's
load hits both alike), on the same observation, ``--steps`` times (default 1,000; p99 needs >= 1,000),
after 20 warm-up steps. Episodes restart every 100 steps (the ensembler then holds its full q chunks).

Sizes: Meta-World (preset metaworld: 1 camera 84x84, no proprio, chunk 10, 4-d actions) and LIBERO
(preset libero: 2 cameras 128x128, 9-d proprio, chunk 10, 7-d actions). Targets (issue 15): p99 <= 4 ms
Meta-World-sized and <= 10 ms LIBERO-sized at 2 threads. Writes benchmarks/results/runtime_latency_<t>t.json
with the machine and the load before and after (benchmarks/machine.py's quiet rule).
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from machine import load_info, machine_info, percentiles, quiet_label  # noqa: E402

SIZES = {
    "metaworld": dict(preset_name="metaworld", cameras=["corner"], image_size=84, proprio_dim=4, action_dim=4,
                      overrides=["data.chunk=10"], target_p99_ms=4.0),
    "libero": dict(preset_name="libero", cameras=["agentview", "eye_in_hand"], image_size=128, proprio_dim=9,
                   action_dim=7, overrides=["data.chunk=10"], target_p99_ms=10.0),
}


def observation(policy, seed: int) -> dict:
    d = policy.describe()
    rng = np.random.default_rng(seed)
    obs = {"images": {c: rng.integers(0, 256, (1, d["image_size"], d["image_size"], 3), dtype=np.uint8)
                      for c in d["cameras"]}, "instruction": d["instructions"][0]}
    if d["proprio_dim"]:
        obs["proprio"] = rng.normal(size=(1, d["proprio_dim"])).astype(np.float32)
    return obs


def compare(ck, threads: int, steps: int, warmup: int = 20, no_spin: bool = False) -> dict:
    import torch

    from baku.export.runtime import OnnxBackend
    from baku.policy import Policy

    torch.set_num_threads(threads)
    t0 = time.perf_counter()
    export = Path(ck).parents[2] / "onnx"
    pols = {"torch": Policy.from_checkpoint(ck),
            "onnx": Policy.from_checkpoint(ck, runtime="onnx", threads=threads, export_dir=export)}
    load_s = time.perf_counter() - t0
    if no_spin:  # the same export with ONNX Runtime's idle threads yielding instead of spinning
        pols["onnx_nospin"] = Policy(pols["torch"].model, pols["torch"].meta,
                                     backend=OnnxBackend(export, threads, spin=False))
    obs = observation(pols["torch"], 0)
    ms = {k: [] for k in pols}
    diff = 0.0
    for p in pols.values():
        p.reset(num_envs=1)
    for i in range(warmup + steps):
        if i % 100 == 0:
            for p in pols.values():
                p.reset()
        order = list(pols) if i % 2 == 0 else list(pols)[::-1]
        acts = {}
        for k in order:
            t = time.perf_counter()
            with torch.inference_mode():
                acts[k] = pols[k].act(obs)
            if i >= warmup:
                ms[k].append((time.perf_counter() - t) * 1e3)
        diff = max(diff, *(float(np.abs(acts["torch"] - a).max()) for a in acts.values()))
    out = {k: percentiles(v) for k, v in ms.items()}
    out["max_abs_action_diff"] = diff
    out["load_and_export_s"] = round(load_s, 1)
    out["export_mib"] = round(pols["onnx"].backend.net.model_bytes / 2**20, 1)
    return out


def fmt(x) -> str:
    return "—" if x is None else f"{x:.2f}"


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--steps", type=int, default=1000, help="timed steps per runtime (>= 1,000 for a p99)")
    ap.add_argument("--sizes", default="metaworld,libero")
    ap.add_argument("--no-spin", action="store_true",
                    help="also time the export with ONNX Runtime's spin-waiting off (session.intra_op.allow_spinning=0)")
    ap.add_argument("--out", default="", help="JSON (default benchmarks/results/runtime_latency_<threads>t.json)")
    args = ap.parse_args()
    out = Path(args.out or f"benchmarks/results/runtime_latency_{args.threads}t.json")
    from baku.serve.random_checkpoint import random_checkpoint

    before = load_info()
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        for name in args.sizes.split(","):
            size = dict(SIZES[name])
            target = size.pop("target_p99_ms")
            ck = random_checkpoint(Path(tmp) / name, **size)
            r = {"size": name, "target_p99_ms": target, **compare(ck, args.threads, args.steps, no_spin=args.no_spin)}
            r["onnx_meets_target"] = r["onnx"]["p99_ms"] is not None and r["onnx"]["p99_ms"] <= target
            rows.append(r)
            print(f"{name:9s} torch p50 {r['torch']['median_ms']:6.2f} p99 {fmt(r['torch']['p99_ms']):>6s} ms | "
                  f"onnx p50 {r['onnx']['median_ms']:6.2f} p99 {fmt(r['onnx']['p99_ms']):>6s} ms "
                  f"(target p99 <= {target} ms: {'met' if r['onnx_meets_target'] else 'MISSED'}); "
                  + (f"onnx no-spin p50 {r['onnx_nospin']['median_ms']:6.2f} p99 {fmt(r['onnx_nospin']['p99_ms'])}; "
                     if "onnx_nospin" in r else "") +
                  f"max |action diff| {r['max_abs_action_diff']:.1e}", flush=True)
    header = {"command": f"OMP_NUM_THREADS={os.environ.get('OMP_NUM_THREADS', '')} .venv/bin/python "
                         f"benchmarks/runtime_latency.py --threads {args.threads} --steps {args.steps}"
                         + (" --no-spin" if args.no_spin else ""),
              "machine": machine_info(), "threads": args.threads, "batch": 1,
              "load": quiet_label(before, load_info(), own_threads=args.threads),
              "timed": "Policy.act(obs) of one env: observation checks, history, forward, temporal ensembling"}
    print(f"# {header['machine']['cpu']}, {args.threads} threads: {header['load']['label']}")
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps({"header": header, "rows": rows}, indent=1))
    print(f"wrote {out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
