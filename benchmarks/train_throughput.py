"""Training throughput of the paper's BAKU configs, data pipeline included, beside the authors' step.

Command (2 threads; the run records its load and says "quiet" only by the rule in machine.py):
    flock /tmp/baku-heavy.lock env OMP_NUM_THREADS=2 .venv/bin/python benchmarks/train_throughput.py \
        --steps 12 --rounds 3
Machine it was written for: 2 vCPU Sapphire-Rapids-class Xeon (AVX-512 BF16/AMX), 24 GiB, no GPU.

For each config (Meta-World: 1 camera 84x84, no proprio; LIBERO: 2 cameras 128x128 + 9-d
proprio; batch 64) it writes a dataset to the baku store, then alternates, in one process:

- ``authors' step (fp32)``: ``authors_step.py``, a re-creation of the authors' training step
  (per-view encoder calls, one AdamW per module, explicit attention, 65 positions, fp32, NCHW)
  fed by their batch assembly (PIL round trip per frame, float64 chunks, ``default_collate``).
  Their 2 DataLoader worker processes would share the 2 cores with the compute threads, so the
  assembly runs in the main thread and is timed apart: rows give samples/s for the step alone
  and with the assembly added.
- baku's own paths, each reading real batches through the trainer's prefetching loader (uint8
  store, SDPA, the reordered stem, one encoder call for all views, the config's own block size):
  ``baku fp32, NCHW`` (per-tensor AdamW), ``baku fp32 + channels_last`` (fused AdamW) without and with
  the fused kernels of baku.kernels (what `baku train` runs on a CPU without native bf16), ``baku bf16
  + channels_last`` with PyTorch layers and with the fused kernels (what it runs on a CPU with native
  bf16). Precision is set explicitly for every variant; the JSON names the one `baku train` picks here.

All variants run with the retained heap of ``baku.train.memory`` (process-wide; the authors'
code does not set it, and it helps their step too: ``--release-memory`` for glibc's default).
Reports samples/s, the fraction of step time spent waiting for data, the fraction of the
machine's measured matmul peak (FLOPs counted with torch's FlopCounterMode), and, from this one
run, the ratios of each variant to the authors' step. Prints a table, writes JSON with the
machine (CPU model, bf16/AMX flags) and the load before and after.
"""

from __future__ import annotations

import argparse
import os
import statistics
import sys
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
from baku.train.precision import cpu_info, cpu_native_bf16

sys.path.insert(0, str(Path(__file__).resolve().parent))
import authors_step  # noqa: E402
from machine import load_info, machine_info, quiet_label, write_result  # noqa: E402

CONFIGS = {
    "metaworld": dict(preset="metaworld", cams=1, size=84, proprio=0, action=4),
    "libero": dict(preset="libero", cams=2, size=128, proprio=9, action=7),
}
"""The configs compared with the authors' step (their encoder is the paper's width). A config may add
``overrides`` (dotted keys) on top of its preset."""
AUTHORS = "authors' step (fp32)"
AUTHORS_CAMS = ["pixels", "pixels_egocentric"]  # their pixel keys, in order
VARIANTS = {  # baku's paths: name: (precision, channels_last, fused kernels)
    "baku fp32, NCHW": ("fp32", False, False),
    "baku fp32 + channels_last": ("fp32", True, False),
    "baku fp32 + channels_last + fused kernels": ("fp32", True, True),
    "baku bf16 + channels_last, PyTorch layers": ("bf16", True, False),
    "baku bf16 + channels_last + fused kernels": ("bf16", True, True),
}
DEFAULT_BF16 = "baku bf16 + channels_last + fused kernels"
DEFAULT_FP32 = "baku fp32 + channels_last + fused kernels"


def default_variant() -> tuple[str, str]:
    """The variant ``baku train`` runs here (train.precision=auto) and why: bf16 + fused kernels on a CPU
    that multiplies bf16 natively, fp32 + fused kernels elsewhere (an ONEDNN_MAX_CPU_ISA below
    AVX512_CORE_BF16 counts as none: the emulated no-bf16 mode)."""
    from baku.train.precision import resolve_precision

    p = resolve_precision("auto")
    return (DEFAULT_BF16 if p.precision == "bf16" else DEFAULT_FP32), p.reason


def make_data(root: Path, c: dict, episodes: int = 24, T: int = 120) -> tuple[Path, dict, dict]:
    """Write the synthetic dataset to a baku store; return it and the same episodes in the authors'
    in-RAM layout (task -> list of dicts of arrays; task -> 384-d embedding). The arrays are shared."""
    rng = np.random.default_rng(0)
    path = root / c["preset"]
    theirs: dict[int, list[dict]] = {}
    with DatasetWriter(path, meta={"suite": "benchmark"}) as w:
        for i in range(episodes):
            imgs = {f"cam{j}": rng.integers(0, 255, (T, c["size"], c["size"], 3), dtype=np.uint8)
                    for j in range(c["cams"])}
            acts = rng.uniform(-1, 1, (T, c["action"])).astype(np.float32)
            prop = rng.normal(size=(T, c["proprio"])).astype(np.float32) if c["proprio"] else None
            w.add(Episode(actions=acts, images=imgs, instruction=f"task number {i % 6}", task=str(i % 6),
                          proprio=prop))
            ep = {AUTHORS_CAMS[j]: imgs[f"cam{j}"] for j in range(c["cams"])}
            ep["actions"] = acts.astype(np.float64)  # their pickles hold float64 actions
            if prop is not None:  # LIBERO: 7 joint positions + 2 gripper positions, float64
                ep["joint_states"], ep["gripper_states"] = prop[:, :7].astype(np.float64), prop[:, 7:].astype(np.float64)
            theirs.setdefault(i % 6, []).append(ep)
    emb = {t: rng.normal(size=authors_step.LANG_DIM).astype(np.float32) for t in theirs}
    return path, theirs, emb


def peak_gflops(dtype: torch.dtype, n: int = 2048, reps: int = 10, trials: int = 5) -> float:
    """Best of ``trials`` timings of ``reps`` square matmuls: a peak, so a disturbed trial must not count.
    Where one 2048 matmul takes over 0.5 s (bf16 on an AVX2 CPU: ATen's scalar fallback, ~1.3 GFLOP/s on an
    AMD EPYC, 13 s a matmul) the size drops to 512: a peak of the same kernel in seconds, not a quarter hour."""
    a, b = torch.randn(n, n, dtype=dtype), torch.randn(n, n, dtype=dtype)
    t = time.perf_counter()
    a[:256] @ b  # an eighth of a matmul, to see whether the full size is affordable
    if (time.perf_counter() - t) * 8 > 0.5:
        n, reps = 512, 2
        a, b = a[:n, :n].contiguous(), b[:n, :n].contiguous()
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
    over = [f"data.path={data}", f"train.precision={precision}", f"train.channels_last={channels_last}",
            f"train.fused_kernels={fused}"]
    base = preset(c["preset"])
    if hasattr(base.data, "val_fraction"):  # every demonstration trains (no hold-out to read)
        over.append("data.val_fraction=0")
    cfg = apply_overrides(base, over + list(c.get("overrides", [])))
    torch.manual_seed(0)
    built = build(cfg, embed_text=False)
    model = built.model
    if channels_last:
        model = model.to(memory_format=torch.channels_last)
    # The NCHW path steps the per-tensor AdamW; the others the trainer's (fused) one.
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


def flops_per_sample(loss_fn, batch, n: int) -> float:
    from torch.utils.flop_counter import FlopCounterMode

    with FlopCounterMode(display=False) as fc:
        loss_fn(batch).backward()
    return fc.get_total_flops() / n


def run_authors_round(agent, data, steps: int) -> tuple[float, float]:
    """Two warm-up steps, then ``steps`` steps each on a freshly assembled batch.
    Returns (seconds in the steps, seconds assembling their batches)."""
    for _ in range(2):
        agent.update(data.batch(64))
    t_step = t_asm = 0.0
    for _ in range(steps):
        t0 = time.perf_counter()
        b = data.batch(64)
        t1 = time.perf_counter()
        agent.update(b)
        t_step += time.perf_counter() - t1
        t_asm += t1 - t0
    return t_step, t_asm


def run(args) -> dict:
    torch.set_num_threads(args.threads)
    # All variants run as `baku train` does (train.retain_memory=true): the comparison is of compute
    # paths, and the authors' step gains from it too (--release-memory: glibc default).
    if not args.release_memory:
        retain_freed_memory()
    variants = dict(VARIANTS)
    native, _ = cpu_native_bf16(cpu_info())
    if args.variants == "auto" and not native:
        # bf16 without hardware support is 2.5x (AVX-512, emulated) to 20-100x (AVX2) slower than fp32: its
        # rows would take the whole run and say what the matmul peaks below say already
        print("no native bf16 on this CPU: the bf16 rows are skipped (--variants all times them)", file=sys.stderr)
        variants = {v: x for v, x in variants.items() if x[0] != "bf16"}
    if kernels.load() is None:  # no compiler (or a broken build): measure the rest, say so
        print(f"fused kernels unavailable, their row is skipped: {kernels.unavailable_reason()}", file=sys.stderr)
        variants = {v: x for v, x in variants.items() if not x[2]}
    before = load_info()
    peaks = {"fp32": peak_gflops(torch.float32), "bf16": peak_gflops(torch.bfloat16)}
    default, why = default_variant()
    results = {"command": " ".join([f"OMP_NUM_THREADS={os.environ.get('OMP_NUM_THREADS', '')}",
                                    Path(sys.executable).name, *sys.argv]),
               "machine": {**machine_info(), "threads": args.threads,
                           "peak_gflops": {k: round(v, 1) for k, v in peaks.items()}},
               "steps_per_round": args.steps, "rounds": args.rounds, "variants": list(variants),
               "retained_heap": not args.release_memory,
               "fused_kernels_unavailable": None if kernels.load() is not None else kernels.unavailable_reason(),
               "default_variant": default, "default_reason": why, "rows": [], "ratios": {}}
    names = [AUTHORS, *variants]
    with tempfile.TemporaryDirectory() as tmp:
        for name in args.configs:
            c = CONFIGS[name]
            data, episodes, emb = make_data(Path(tmp), c)
            runs = {v: setup(data, c, *VARIANTS[v]) for v in variants}
            torch.manual_seed(0)
            agent = authors_step.AuthorsAgent(AUTHORS_CAMS[:c["cams"]], c["size"], c["action"], c["proprio"])
            n_params = authors_step.check_params(agent, name)
            theirs = authors_step.AuthorsData(episodes, emb, AUTHORS_CAMS[:c["cams"]], proprio=bool(c["proprio"]),
                                              intermediate_frame=name == "libero")
            fps = {AUTHORS: flops_per_sample(agent.loss, theirs.batch(64), 64)}
            times = {v: [] for v in names}
            waits = {v: [] for v in names}
            for r in range(args.rounds):  # interleave the variants so machine noise hits all alike
                t, a = run_authors_round(agent, theirs, args.steps)
                times[AUTHORS].append(t)
                waits[AUTHORS].append(a)
                for v, (cfg, built, model, opt) in runs.items():
                    kernels.set_enabled(cfg.train.fused_kernels)
                    stream = BatchStream(built.train_sampler, r * 1000, r * 1000 + args.steps + 2, 64)
                    step = step_fn(model, opt, VARIANTS[v][0])
                    step(stream.next())  # warm-up
                    step(stream.next())
                    if "baku" not in fps:  # one model for all of baku's variants: count once
                        fps["baku"] = flops_per_sample(lambda b: model.loss(b)["loss"], stream.next(), 64)
                        model.zero_grad(set_to_none=True)
                        stream.close()
                        stream = BatchStream(built.train_sampler, r * 1000 + 5, r * 1000 + args.steps + 5, 64)
                    w0, t0 = stream.wait_s, time.perf_counter()
                    for _ in range(args.steps):
                        step(stream.next())
                    times[v].append(time.perf_counter() - t0)
                    waits[v].append(stream.wait_s - w0)
                    stream.close()
            sps = {}
            for v in names:
                fps.setdefault(v, fps["baku"])
                dt = statistics.median(times[v])
                sps[v] = args.steps * 64 / dt
                precision = "fp32" if v == AUTHORS else VARIANTS[v][0]
                row = {"config": name, "variant": v, "samples_per_s": round(sps[v], 1),
                       "per_round_samples_per_s": [round(args.steps * 64 / t, 1) for t in times[v]],
                       "gflop_per_sample": round(fps[v] / 1e9, 3),
                       "frac_of_peak": round(sps[v] * fps[v] / 1e9 / peaks[precision], 3)}
                if v == AUTHORS:  # the assembly ran between steps, timed apart (see the docstring)
                    both = statistics.median(t + a for t, a in zip(times[v], waits[v]))
                    sps[v + " + batch assembly"] = args.steps * 64 / both
                    row.update(params=n_params, samples_per_s_with_assembly=round(args.steps * 64 / both, 1),
                               assembly_ms_per_batch=round(1e3 * statistics.median(waits[v]) / args.steps, 1),
                               data_wait_frac=round(statistics.median(a / (t + a) for t, a in
                                                                      zip(times[v], waits[v])), 4))
                else:
                    row["data_wait_frac"] = round(statistics.median(w / t for w, t in zip(waits[v], times[v])), 4)
                results["rows"].append(row)
            results["ratios"][name] = {
                f"{v} / {ref}": round(sps[v] / sps[ref], 2)
                for ref in (AUTHORS, AUTHORS + " + batch assembly", "baku fp32, NCHW") for v in variants if v != ref}
    results["load"] = quiet_label(before, load_info(), own_threads=args.threads)
    return results


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--configs", nargs="+", default=list(CONFIGS), choices=list(CONFIGS))
    ap.add_argument("--steps", type=int, default=12, help="timed steps per variant per round")
    ap.add_argument("--rounds", type=int, default=3)
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--variants", choices=["auto", "all"], default="auto",
                    help="auto: leave out the bf16 rows on a CPU without native bf16; all: every row")
    ap.add_argument("--release-memory", action="store_true",
                    help="leave glibc's default (return freed blocks to the OS), as train.retain_memory=false")
    ap.add_argument("--out", default="benchmarks/results/train_throughput.json")
    args = ap.parse_args()
    res = run(args)
    print(f"machine: {res['machine']['cpu']}, native bf16 {res['machine']['native_bf16']}, "
          f"{args.threads} threads; {res['load']['label']}")
    print(f"default here (baku train, train.precision=auto): {res['default_variant']} ({res['default_reason']})")
    print("| config | variant | samples/s | data wait | GFLOP/sample | of peak |")
    print("|---|---|---|---|---|---|")
    for r in res["rows"]:
        extra = (f" ({r['samples_per_s_with_assembly']} with their batch assembly, "
                 f"{r['assembly_ms_per_batch']} ms/batch)" if "samples_per_s_with_assembly" in r else "")
        print(f"| {r['config']} | {r['variant']} | {r['samples_per_s']}{extra} | {100 * r['data_wait_frac']:.1f}% | "
              f"{r['gflop_per_sample']} | {100 * r['frac_of_peak']:.0f}% |")
    for name, ratios in res["ratios"].items():
        for k, x in ratios.items():
            print(f"{name}: {k} = {x}x")
    write_result(args.out, res)


if __name__ == "__main__":
    main()
