"""Training step speed of model variants (override sets) on one config, interleaved in one process.

    flock /tmp/baku-heavy.lock env OMP_NUM_THREADS=2 .venv/bin/python benchmarks/model_step.py --config metaworld \
        --variant "w32=model.encoder_width=32" --variant "w32 mlp trunk=model.encoder_width=32 model.trunk=mlp" \
        --out benchmarks/results/model_step_trunk_epyc_zen3.json

A lever that changes the model (encoder width, trunk, layers) changes the steps a time budget buys, so
its success per training minute is its success at a fixed number of steps times this ratio. Each
``--variant NAME=OVERRIDES`` (space-separated dotted keys) is built on the config of
``train_throughput.py`` (the preset, the synthetic store read through the trainer's loader, batch 64) with the
precision path ``train.precision=auto`` picks here; the variants take turns, ``--steps`` steps each per
round, so machine noise hits all alike. Reports the median samples/s over ``--rounds``, each round's, and
the FLOPs per sample (``torch.utils.flop_counter``, forward + backward). Prints a table, writes JSON with
the exact command, the machine and the load.
"""

from __future__ import annotations

import argparse
import os
import statistics
import sys
import tempfile
import time
from pathlib import Path

import torch

from baku import kernels
from baku.train.loader import BatchStream
from baku.train.memory import retain_freed_memory

sys.path.insert(0, str(Path(__file__).resolve().parent))
from machine import load_info, machine_info, quiet_label, write_result  # noqa: E402
from train_throughput import CONFIGS, VARIANTS, default_variant, flops_per_sample, make_data, setup, step_fn  # noqa: E402


def parse_variant(text: str) -> tuple[str, list[str]]:
    """'NAME=key=value key=value' -> (NAME, [overrides])."""
    name, sep, rest = text.partition("=")
    if not sep or not name.strip():
        raise SystemExit(f"--variant {text!r}: expected NAME=OVERRIDES (e.g. 'w32=model.encoder_width=32')")
    return name.strip(), rest.split()


def run(args) -> dict:
    torch.set_num_threads(args.threads)
    retain_freed_memory()  # as `baku train` does
    path_name, why = default_variant()
    precision, channels_last, fused = VARIANTS[path_name]
    if fused and kernels.load() is None:
        fused = False
    variants = dict(parse_variant(v) for v in args.variant)
    before = load_info()
    out = {"command": " ".join([f"OMP_NUM_THREADS={os.environ.get('OMP_NUM_THREADS', '')}",
                                Path(sys.executable).name, *sys.argv]),
           "machine": {**machine_info(), "threads": args.threads}, "config": args.config,
           "path": {"name": path_name, "reason": why, "fused_kernels": fused},
           "batch": args.batch, "steps_per_round": args.steps, "rounds": args.rounds, "rows": []}
    with tempfile.TemporaryDirectory() as tmp:
        base = CONFIGS[args.config]
        data, _, _ = make_data(Path(tmp), base)
        runs, fps, times = {}, {}, {v: [] for v in variants}
        for v, over in variants.items():
            c = {**base, "overrides": list(base.get("overrides", [])) + over}
            runs[v] = setup(data, c, precision, channels_last, fused)
        for r in range(args.rounds):
            for v, (cfg, built, model, opt) in runs.items():
                kernels.set_enabled(cfg.train.fused_kernels)
                stream = BatchStream(built.train_sampler, r * 1000, r * 1000 + args.steps + 3, args.batch)
                step = step_fn(model, opt, precision)
                step(stream.next())  # warm-up
                if v not in fps:
                    fps[v] = flops_per_sample(lambda b: model.loss(b)["loss"], stream.next(), args.batch)
                    model.zero_grad(set_to_none=True)
                else:
                    stream.next()
                t0 = time.perf_counter()
                for _ in range(args.steps):
                    step(stream.next())
                times[v].append(time.perf_counter() - t0)
                stream.close()
    first = next(iter(variants))
    sps = {v: args.steps * args.batch / statistics.median(t) for v, t in times.items()}
    for v, over in variants.items():
        out["rows"].append({"variant": v, "overrides": over, "samples_per_s": round(sps[v], 1),
                            "per_round_samples_per_s": [round(args.steps * args.batch / t, 1) for t in times[v]],
                            "gflop_per_sample": round(fps[v] / 1e9, 3),
                            f"speed_vs_{first}": round(sps[v] / sps[first], 3)})
    out["load"] = quiet_label(before, load_info(), own_threads=args.threads)
    return out


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--config", default="metaworld", choices=list(CONFIGS))
    ap.add_argument("--variant", action="append", required=True, metavar="NAME=OVERRIDES",
                    help="a model variant: its name, '=', space-separated dotted overrides (repeat; the first is "
                         "the reference of the speed ratio)")
    ap.add_argument("--steps", type=int, default=10, help="timed steps per variant per round")
    ap.add_argument("--rounds", type=int, default=3)
    ap.add_argument("--batch", type=int, default=64, help="batch size (the presets': 64)")
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--out", default="benchmarks/results/model_step.json")
    args = ap.parse_args()
    res = run(args)
    print(f"# {res['command']}\n# {res['machine']['cpu']}, {args.threads} threads, {res['path']['name']}; "
          f"{res['load']['label']}")
    print(f"{'variant':30s} {'samples/s':>10s} {'GFLOP/sample':>13s} {'speed':>6s}  per round")
    for row in res["rows"]:
        ratio = [v for k, v in row.items() if k.startswith("speed_vs_")][0]
        print(f"{row['variant']:30s} {row['samples_per_s']:10.1f} {row['gflop_per_sample']:13.3f} {ratio:6.2f}  "
              f"{row['per_round_samples_per_s']}")
    write_result(Path(args.out), res, indent=1)
    return 0


if __name__ == "__main__":
    sys.exit(main())
