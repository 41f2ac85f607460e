"""Training speed by precision, on this CPU and on an emulated CPU without native bf16.

Command (under the machine lock, quiet machine, 2 threads):
    flock /tmp/baku-heavy.lock .venv/bin/python benchmarks/precision.py --steps 6 --rounds 3

Two child processes, one per CPU mode, each alternating four variants in one process (fp32 / bf16,
PyTorch layers / fused kernels; channels-last, fused AdamW, the trainer's loader, batch 64) on the
Meta-World config (1 camera 84x84). Reports samples/s, CPU-seconds per step, and what
``train.precision=auto`` picks in that mode. Writes benchmarks/results/precision.json with the exact
command, CPU model and flags, and the load average before and after (``benchmarks/machine.py``: quiet
only under its rule, else labelled "loaded" with both figures).

The emulated mode ("no native bf16") sets ``ONEDNN_MAX_CPU_ISA=AVX512_CORE``: oneDNN (convolutions,
matmuls) then uses no avx512_bf16/AMX instruction and converts bf16 in software (checked below with
``ONEDNN_VERBOSE`` and a bf16/fp32 matmul timing), and it builds the kernels with
``-mno-avx512bf16 -mno-amx-bf16 -mno-amx-tile``. It does not reproduce everything a CPU without
bf16 does: torch's own cpuinfo still sees avx512_bf16, so ATen's dispatch (which bf16 GEMMs go to
oneDNN at all, e.g. ``mkldnn_bf16_device_check``) is that of this CPU, and the caches, clocks and
memory are this machine's. It is a stand-in for an AVX-512 CPU without bf16, not for AVX2 laptops.
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from machine import load_info, machine_info, quiet_label  # this folder is sys.path[0]

EMULATION = {"ONEDNN_MAX_CPU_ISA": "AVX512_CORE", "BAKU_KERNEL_CFLAGS": "-mno-avx512bf16 -mno-amx-bf16 -mno-amx-tile"}
VARIANTS = {  # name: (precision, fused kernels)
    "fp32, PyTorch layers": ("fp32", False),
    "fp32 + fused kernels": ("fp32", True),
    "bf16, PyTorch layers": ("bf16", False),
    "bf16 + fused kernels": ("bf16", True),
}
ISA_PROBE = ("import torch; a = torch.randn(64, 64).bfloat16(); torch.nn.functional.linear(a, a); "
             "torch.nn.functional.conv2d(a[None, None], a[None, None, :3, :3])")


def _onednn_isa(env: dict) -> str:
    """oneDNN's own report of the ISA it dispatches to (ONEDNN_VERBOSE's 'cpu,runtime:...,isa:' line)."""
    out = subprocess.run([sys.executable, "-c", ISA_PROBE], env={**env, "ONEDNN_VERBOSE": "1"},
                         capture_output=True, text=True).stdout
    line = next((ln for ln in out.splitlines() if ",isa:" in ln), "")
    return line.split(",isa:", 1)[1].strip() if line else "(no oneDNN verbose output)"


def child(args) -> dict:
    import torch

    from baku import kernels
    from baku.config import apply_overrides, preset
    from baku.train.build import build
    from baku.train.loader import BatchStream
    from baku.train.loop import make_optimizer
    from baku.train.memory import retain_freed_memory
    from baku.train.precision import resolve_precision

    from train_throughput import CONFIGS, make_data  # the same synthetic Meta-World data

    torch.set_num_threads(args.threads)
    retain_freed_memory()
    if kernels.load() is None:
        raise SystemExit(f"fused kernels unavailable: {kernels.unavailable_reason()}")
    gflops = {}
    for dt in (torch.float32, torch.bfloat16):  # bf16 matmul speed says whether bf16 is native
        a = torch.randn(1024, 1024, dtype=dt)
        a @ a
        t = time.perf_counter()
        for _ in range(8):
            a @ a
        gflops[str(dt).split(".")[1]] = round(2 * 1024 ** 3 * 8 / (time.perf_counter() - t) / 1e9, 1)
    auto = resolve_precision("auto", "cpu", True)
    res = {"auto": {"precision": auto.precision, "fused_kernels": auto.fused_kernels, "reason": auto.reason},
           "matmul_gflops_1024": gflops, "rows": []}
    with tempfile.TemporaryDirectory() as tmp:
        c = CONFIGS[args.config]
        data = make_data(Path(tmp), c)
        data = data[0] if isinstance(data, tuple) else data  # (store path, the authors' layout, ...)
        runs = {}
        for v, (prec, fused) in VARIANTS.items():
            cfg = apply_overrides(preset(c["preset"]), [f"data.path={data}", f"train.precision={prec}",
                                                         f"train.fused_kernels={fused}"])
            torch.manual_seed(0)
            built = build(cfg, embed_text=False)
            model = built.model.to(memory_format=torch.channels_last)
            runs[v] = (built, model, make_optimizer(model.parameters(), cfg))
        wall = {v: [] for v in VARIANTS}
        cpu = {v: [] for v in VARIANTS}
        for r in range(args.rounds):  # interleaved: machine noise hits every variant alike
            for v, (built, model, opt) in runs.items():
                prec, fused = VARIANTS[v]
                kernels.set_enabled(fused)
                stream = BatchStream(built.train_sampler, r * 1000, r * 1000 + args.steps + 2, 64)

                def step(batch):
                    with torch.autocast("cpu", dtype=torch.bfloat16, enabled=prec == "bf16"):
                        loss = model.loss(batch)["loss"]
                    opt.zero_grad(set_to_none=True)
                    loss.backward()
                    opt.step()

                step(stream.next())  # warm-up
                step(stream.next())
                t, c0 = time.perf_counter(), time.process_time()
                for _ in range(args.steps):
                    step(stream.next())
                wall[v].append((time.perf_counter() - t) / args.steps)
                cpu[v].append((time.process_time() - c0) / args.steps)
                stream.close()
        for v in VARIANTS:
            dt = statistics.median(wall[v])
            res["rows"].append({"variant": v, "samples_per_s": round(64 / dt, 1), "s_per_step": round(dt, 3),
                                "cpu_s_per_step": round(statistics.median(cpu[v]), 3),
                                "s_per_step_all_rounds": [round(x, 3) for x in wall[v]]})
    return res


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--config", default="metaworld", choices=["metaworld", "libero"])
    ap.add_argument("--steps", type=int, default=6, help="timed steps per variant per round")
    ap.add_argument("--rounds", type=int, default=3)
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--modes", nargs="+", default=["native", "emulated"], choices=["native", "emulated"])
    ap.add_argument("--child", action="store_true", help=argparse.SUPPRESS)
    ap.add_argument("--out", default="benchmarks/results/precision.json")
    args = ap.parse_args()
    if args.child:
        print(json.dumps(child(args)))
        return
    before = load_info()
    base = {k: v for k, v in os.environ.items() if k not in EMULATION}
    base["OMP_NUM_THREADS"] = str(args.threads)
    out = {"command": " ".join([os.path.basename(sys.executable), *sys.argv]), "machine": machine_info(),
           "threads": args.threads, "batch": 64, "config": args.config, "modes": {}}
    for mode in args.modes:
        env = {**base, **(EMULATION if mode == "emulated" else {})}
        cmd = [sys.executable, __file__, "--child", "--config", args.config, "--steps", str(args.steps),
               "--rounds", str(args.rounds), "--threads", str(args.threads)]
        proc = subprocess.run(cmd, env=env, capture_output=True, text=True)
        if proc.returncode != 0:
            raise SystemExit(f"{mode} run failed:\n{proc.stderr[-3000:]}")
        out["modes"][mode] = {"env": {k: env[k] for k in EMULATION if k in env}, "onednn_isa": _onednn_isa(env),
                              **json.loads(proc.stdout.strip().splitlines()[-1])}
    out["load"] = quiet_label(before, load_info(), own_threads=args.threads)
    m = out["machine"]
    print(f"CPU: {m['cpu']}, flags {m['flags']}; {args.config}, batch 64, {args.threads} threads; "
          f"{out['load']['label']}")
    print("| CPU mode | oneDNN ISA | auto picks | variant | samples/s | s/step | CPU-s/step | vs fp32 PyTorch layers |")
    print("|---|---|---|---|---|---|---|---|")
    for mode, m in out["modes"].items():
        ref = m["rows"][0]["s_per_step"]
        for r in m["rows"]:
            print(f"| {mode} | {m['onednn_isa']} | {m['auto']['precision']} | {r['variant']} | {r['samples_per_s']} | "
                  f"{r['s_per_step']} | {r['cpu_s_per_step']} | {ref / r['s_per_step']:.2f}x |")
        print(f"|  | matmul 1024 GFLOP/s: {m['matmul_gflops_1024']} |  |  |  |  |  |  |")
    path = Path(args.out)
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(out, indent=1))


if __name__ == "__main__":
    main()
