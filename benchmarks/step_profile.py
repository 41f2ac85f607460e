"""Where a training step goes: torch.profiler over the step `baku train` runs here, by category.

    flock /tmp/baku-heavy.lock env OMP_NUM_THREADS=2 .venv/bin/python benchmarks/step_profile.py
    ... env ONEDNN_MAX_CPU_ISA=AVX512_CORE ... --out benchmarks/results/step_profile_avx512core.json  # no-bf16 CPU

For each config (Meta-World: 1 camera 84x84; ``metaworld-w32``: the same at ``baku demo``'s fp32 encoder
width 32; LIBERO: 2 cameras 128x128 + proprio; batch 64, the
synthetic store of ``train_throughput.py`` read through the trainer's loader) it builds the variant
that ``train.precision=auto`` picks on this machine (bf16 + fused kernels with native bf16, fp32 +
fused kernels without), times ``--steps`` steps unprofiled, then the same number under
torch.profiler, and sums each op's *self* time (no double counting of nested ops) into categories:

- conv forward / conv backward: oneDNN convolutions (``mkldnn_convolution``, ``convolution_backward``);
- fused kernels forward / backward: baku.kernels' GroupNorm + activation (+ pool) and spatial softmax
  (the forward calls are wrapped in ``record_function("baku::<kernel>")`` here, since a ctypes call is
  not an op the profiler sees; the backwards are their autograd nodes);
- matmul / attention: linear layers, ``bmm``, ``scaled_dot_product_attention``;
- optimizer: AdamW's step; elementwise and copies; everything else.

"unattributed" is the profiled step's wall time minus the ops' self times: Python, autograd's own
bookkeeping and waits. The profiler's overhead shows as the gap between the profiled and unprofiled
step; shares are of the profiled step. Prints a table, writes JSON with the machine and the load.
"""

from __future__ import annotations

import argparse
import os
import re
import sys
import tempfile
import time
from pathlib import Path

import torch

from baku import kernels
from baku.demo import FP32_ENCODER_WIDTH
from baku.train.loader import BatchStream
from baku.train.memory import retain_freed_memory

sys.path.insert(0, str(Path(__file__).resolve().parent))
from machine import load_info, machine_info, quiet_label, write_result  # noqa: E402
from train_throughput import CONFIGS, VARIANTS, default_variant, make_data, setup, step_fn  # noqa: E402

PROFILE_CONFIGS = {
    **CONFIGS,
    # baku demo's model where training runs in fp32: its encoder width, read from the demo so the two agree
    "metaworld-w32": {**CONFIGS["metaworld"], "overrides": [f"model.encoder_width={FP32_ENCODER_WIDTH}"]},
}
FUSED = ("_NormAct", "_NormPoolReLU", "_SpatialExpectation", "_GroupNormCL")  # baku's autograd Functions
CATEGORIES = [  # (category, regex on the op name), first match wins
    ("conv backward", r"convolution_backward|mkldnn_convolution_backward"),
    ("conv forward", r"mkldnn_convolution|_convolution|aten::convolution|conv2d"),
    ("fused kernels backward", rf"^({'|'.join(FUSED)})Backward"),
    # a custom autograd Function's forward shows under its class name; the wrapper adds baku::<name>
    ("fused kernels forward", rf"^baku::|^({'|'.join(FUSED)})$"),
    ("optimizer", r"Optimizer\.step|_fused_adamw|adamw"),
    ("matmul / attention", r"addmm|aten::mm|bmm|matmul|linear|scaled_dot_product|_flash_attention|baddbmm"),
    ("elementwise / copies", r"aten::(add|mul|div|sub|copy_|clone|to|_to_copy|contiguous|fill_|zero_|cat|stack|"
                             r"index|gather|where|relu|gelu|silu|exp|sum|mean|pow|sqrt|neg|native_layer_norm|"
                             r"layer_norm|native_dropout|dropout|bernoulli_|empty|view|reshape|permute|transpose)"),
]


def wrap_fused_forwards() -> None:
    """Name the fused kernels' forward calls for the profiler (their C work runs under ctypes)."""
    from baku.models import fused_layers, group_norm

    for name in FUSED:
        cls = getattr(fused_layers, name, None) or getattr(group_norm, name, None)
        if cls is None or getattr(cls, "_profiled", False):
            continue
        apply = cls.apply

        def named(*args, _apply=apply, _label=f"baku::{name}"):
            with torch.profiler.record_function(_label):
                return _apply(*args)

        cls.apply, cls._profiled = staticmethod(named), True


def categorize(name: str) -> str:
    for cat, rx in CATEGORIES:
        if re.search(rx, name):
            return cat
    return "other ops"


def profile_config(name: str, tmp: Path, steps: int) -> dict:
    c = PROFILE_CONFIGS[name]
    variant, why = default_variant()
    data, _, _ = make_data(tmp, c)
    cfg, built, model, opt = setup(data, c, *VARIANTS[variant])
    kernels.set_enabled(cfg.train.fused_kernels)
    step = step_fn(model, opt, VARIANTS[variant][0])
    stream = BatchStream(built.train_sampler, 0, 3 * steps + 10, 64)
    for _ in range(3):
        step(stream.next())
    batches = [stream.next() for _ in range(2 * steps)]  # fetched up front: the step alone is timed
    stream.close()
    t0 = time.perf_counter()
    for b in batches[:steps]:
        step(b)
    plain_ms = 1e3 * (time.perf_counter() - t0) / steps
    with torch.profiler.profile(activities=[torch.profiler.ProfilerActivity.CPU]) as prof:
        t0 = time.perf_counter()
        for b in batches[steps:]:
            step(b)
        profiled_ms = 1e3 * (time.perf_counter() - t0) / steps
    cats: dict[str, float] = {}
    ops = []
    for e in prof.key_averages():
        ms = e.self_cpu_time_total / 1e3 / steps
        if ms <= 0:
            continue
        cat = categorize(e.key)
        cats[cat] = cats.get(cat, 0.0) + ms
        ops.append({"op": e.key, "category": cat, "self_ms_per_step": round(ms, 2), "calls_per_step": e.count / steps})
    cats["unattributed"] = max(0.0, profiled_ms - sum(cats.values()))
    ops.sort(key=lambda o: -o["self_ms_per_step"])
    return {"config": name, "variant": variant, "variant_reason": why, "steps": steps, "batch": 64,
            "step_ms": round(plain_ms, 1), "samples_per_s": round(64e3 / plain_ms, 1),
            "profiled_step_ms": round(profiled_ms, 1),
            "categories_ms": {k: round(v, 1) for k, v in sorted(cats.items(), key=lambda kv: -kv[1])},
            "top_ops": ops[:25]}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--configs", nargs="+", default=["metaworld"], choices=list(PROFILE_CONFIGS))
    ap.add_argument("--steps", type=int, default=8, help="steps timed unprofiled, then as many profiled")
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--out", default="benchmarks/results/step_profile.json")
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    retain_freed_memory()
    wrap_fused_forwards()
    before = load_info()
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        for name in args.configs:
            rows.append(profile_config(name, Path(tmp), args.steps))
    res = {"command": " ".join([f"OMP_NUM_THREADS={os.environ.get('OMP_NUM_THREADS', '')}",
                                f"ONEDNN_MAX_CPU_ISA={os.environ.get('ONEDNN_MAX_CPU_ISA', '')}",
                                Path(sys.executable).name, *sys.argv]),
           "machine": {**machine_info(), "threads": args.threads}, "rows": rows,
           "load": quiet_label(before, load_info(), own_threads=args.threads)}
    print(f"machine: {res['machine']['cpu']}, native bf16 {res['machine']['native_bf16']}, "
          f"ONEDNN_MAX_CPU_ISA={os.environ.get('ONEDNN_MAX_CPU_ISA') or '-'}; {res['load']['label']}")
    for r in rows:
        print(f"\n{r['config']}: {r['variant']} ({r['variant_reason']}); step {r['step_ms']} ms "
              f"({r['samples_per_s']} samples/s), profiled {r['profiled_step_ms']} ms")
        print("| category | ms / step | share of the profiled step |\n|---|---|---|")
        for k, v in r["categories_ms"].items():
            print(f"| {k} | {v} | {100 * v / r['profiled_step_ms']:.0f}% |")
        print("| top ops | self ms / step | category |\n|---|---|---|")
        for o in r["top_ops"][:12]:
            print(f"| {o['op']} | {o['self_ms_per_step']} | {o['category']} |")
    write_result(args.out, res)


if __name__ == "__main__":
    main()
