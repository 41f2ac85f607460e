"""Does Python's cyclic garbage collector put pauses into the batch-1 policy step?

    flock /tmp/baku-heavy.lock env OMP_NUM_THREADS=2 .venv/bin/python benchmarks/gc_pauses.py --threads 2

A policy process holds hundreds of thousands of tracked objects once torch is imported, so a full
(generation-2) collection there takes hundreds of milliseconds. If one ran inside a control step, that
step would miss its deadline. This script builds the Meta-World-sized random-weight checkpoint of
``runtime_latency.py``, loads it with ``--runtime`` (default onnx), and times ``Policy.act`` at batch 1 in
whole 100-step episodes that alternate between three collector modes:

- ``default``: the collector as Python configures it;
- ``frozen``: ``gc.freeze()`` before the episode (every object that exists then is left out of collections);
- ``disabled``: ``gc.disable()`` for the episode.

A ``gc.callbacks`` hook records every collection, so each timed step says whether one ran inside it and of
which generation. The first ``--block-warmup`` steps of each episode are not timed. Prints a table and writes
``benchmarks/results/gc_pauses_<runtime>.json`` with the machine and the load (benchmarks/machine.py's rule).
"""

from __future__ import annotations

import argparse
import gc
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from machine import load_info, machine_info, percentiles, quiet_label, write_result  # noqa: E402
from runtime_latency import SIZES, make_policy, observation, run_episode  # noqa: E402

MODES = ("default", "frozen", "disabled")


class CollectionLog:
    """Generations of the collections that started since the last ``clear()`` (a ``gc.callbacks`` hook)."""

    def __init__(self):
        self.started: list[int] = []

    def __call__(self, phase: str, info: dict) -> None:
        if phase == "start":
            self.started.append(int(info["generation"]))

    def clear(self) -> None:
        self.started.clear()


class _Logged:
    """A policy whose act() notes the highest generation collected while it ran (-1: none), so that
    runtime_latency.run_episode's timed loop can be used as it is."""

    def __init__(self, policy, log: CollectionLog):
        self.policy, self.log, self.gens = policy, log, []

    def reset(self, **kw):
        self.policy.reset(**kw)

    def act(self, obs):
        self.log.clear()
        out = self.policy.act(obs)
        self.gens.append(max(self.log.started, default=-1))
        return out


def episode(policy, obs: dict, mode: str, block: int, warmup: int, log: CollectionLog) -> tuple[list, list]:
    """One episode in ``mode``: (ms of each timed step, highest generation collected in it or -1)."""
    if mode == "frozen":
        gc.freeze()
    elif mode == "disabled":
        gc.disable()
    try:
        logged = _Logged(policy, log)
        ms, _ = run_episode(logged, obs, block, warmup)
        return ms, logged.gens[warmup:]
    finally:
        if mode == "frozen":
            gc.unfreeze()
        elif mode == "disabled":
            gc.enable()


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--runtime", choices=["onnx", "torch"], default="onnx")
    ap.add_argument("--steps", type=int, default=1000, help="timed steps per mode (>= 1,000 for a p99)")
    ap.add_argument("--block", type=int, default=100, help="steps per episode")
    ap.add_argument("--block-warmup", type=int, default=5, help="untimed first steps of each episode")
    ap.add_argument("--out", default="")
    args = ap.parse_args()
    if not 0 <= args.block_warmup < args.block:
        ap.error("--block-warmup must be in [0, --block)")
    import torch

    from baku.serve.random_checkpoint import random_checkpoint

    torch.set_num_threads(args.threads)
    out = Path(args.out or f"benchmarks/results/gc_pauses_{args.runtime}.json")
    before = load_info()
    with tempfile.TemporaryDirectory() as tmp:
        size = dict(SIZES["metaworld"])
        size.pop("target_p99_ms")
        ck = random_checkpoint(Path(tmp) / "metaworld", **size)
        export = Path(ck).parents[2] / "onnx"
        torch_policy = make_policy("torch", ck, args.threads, export, {})
        policy = torch_policy if args.runtime == "torch" else make_policy("onnx", ck, args.threads, export, {},
                                                                          torch_policy)
        obs = observation(policy, 0)
        tracked = len(gc.get_objects())
        t = time.perf_counter()
        gc.collect()
        full_ms = (time.perf_counter() - t) * 1e3
        log = CollectionLog()
        gc.callbacks.append(log)
        ms = {m: [] for m in MODES}
        gens = {m: [] for m in MODES}
        r = 0
        try:
            while min(len(v) for v in ms.values()) < args.steps:
                mode = MODES[r % len(MODES)]
                t_ms, t_gen = episode(policy, obs, mode, args.block, args.block_warmup, log)
                ms[mode] += t_ms
                gens[mode] += t_gen
                r += 1
        finally:
            gc.callbacks.remove(log)
    rows = []
    for mode in MODES:
        a, g = np.array(ms[mode]), np.array(gens[mode])
        rows.append({"mode": mode, **percentiles(ms[mode]),
                     "steps_with_collection": {f"gen{k}": int((g == k).sum()) for k in (0, 1, 2)},
                     "mean_ms_steps_without_collection": float(a[g < 0].mean()) if (g < 0).any() else None,
                     "mean_ms_steps_with_collection": float(a[g >= 0].mean()) if (g >= 0).any() else None})
    header = {"command": f".venv/bin/python benchmarks/gc_pauses.py --threads {args.threads} --runtime {args.runtime} "
                         f"--steps {args.steps} --block {args.block} --block-warmup {args.block_warmup}",
              "machine": machine_info(), "threads": args.threads, "runtime": args.runtime, "batch": 1,
              "tracked_objects": tracked, "full_collection_ms": round(full_ms, 1), "gc_threshold": gc.get_threshold(),
              "load": quiet_label(before, load_info(), own_threads=args.threads),
              "interleaving": "whole episodes alternate between the modes (default, frozen, disabled)"}
    print(f"tracked objects {tracked}, one full collection {full_ms:.0f} ms, thresholds {gc.get_threshold()}")
    print(f"{'mode':9s} {'p50':>7s} {'p99':>7s} {'max':>7s}  steps with a collection (gen 0 / 1 / 2)")
    for row in rows:
        c = row["steps_with_collection"]
        p99 = "—" if row["p99_ms"] is None else f"{row['p99_ms']:.2f}"
        print(f"{row['mode']:9s} {row['median_ms']:7.2f} {p99:>7s} {row['max_ms']:7.2f}  "
              f"{c['gen0']} / {c['gen1']} / {c['gen2']}")
    print(f"# {header['machine']['cpu']}, {args.threads} threads, {args.runtime}: {header['load']['label']}")
    write_result(out, {"header": header, "rows": rows}, indent=1)
    return 0


if __name__ == "__main__":
    sys.exit(main())
