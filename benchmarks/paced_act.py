"""``Policy.act`` at a robot's pace, in one process: where a request that follows a 95-ms idle gap loses time.

    .venv/bin/python benchmarks/paced_act.py --pace-hz 10 --requests 1000 \
        --variants "onnx;onnx:threads=1;onnx:spin=0;onnx:prewarm_ms=8;torch"

Each variant is one ``Policy`` of the same random-weight checkpoint (``--size``: the Meta-World-sized network
of ``make demo`` or the LIBERO-sized one, two 128 px cameras + proprio), timed at batch 1 over ``--requests``
calls of ``act`` paced at ``--pace-hz`` (``pacing.Pacer``: a fixed grid; 0 = back to back). Variants take turns in blocks of ``--block`` requests (the order rotating each round), so a change of
the machine's load hits all alike while each request still follows its own variant's idle gap;
``--back-to-back`` adds each variant's unpaced series for the comparison.

Variant keys (``name:key=val,key=val``; the name before ``:`` is ``torch`` or ``onnx``):

- ``threads=N``: ONNX Runtime intra-op threads (0 = its default, one per core);
- ``spin=0``: ONNX Runtime's idle workers block at once instead of spinning (``session.intra_op.allow_spinning``);
- ``stop_spin=1`` / ``stop_spin=0``: the workers stop spinning when a run returns and spin again in the next one
  (``session.force_spinning_stop``, baku's default since it measured this), or keep spinning after it for a
  while (ONNX Runtime's own default);
- ``prewarm_ms=L``: a helper thread runs one untimed batch-1 forward of the graph L ms before each request is
  due (it knows the schedule, as a server could learn a robot's period), so the request finds the thread
  pool awake and the weights in cache. Its CPU time is measured (``keep_warm_core_pct``: percent of one core).

Writes benchmarks/results/paced_act.json: per variant p50/p90/p99 (p99 from >= 1,000 requests), the achieved
rate, the process's CPU time per request, the machine and the load before and after.
"""

from __future__ import annotations

import argparse
import os
import shlex
import sys
import tempfile
import threading
import time
from dataclasses import dataclass
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
from machine import load_info, machine_info, quiet_label, write_result  # noqa: E402
from pacing import PacedRun, Pacer  # noqa: E402
from runtime_latency import SIZES, observation  # noqa: E402


def parse_variants(spec: str) -> list[tuple[str, str, dict]]:
    """"onnx:threads=1,spin=0;torch" -> [(label, runtime, {key: int})]; the label is the spec itself."""
    out = []
    for part in (p.strip() for p in spec.split(";") if p.strip()):
        runtime, _, rest = part.partition(":")
        if runtime not in ("torch", "onnx"):
            raise ValueError(f"variant {part!r}: starts with torch or onnx")
        keys = {}
        for kv in (x for x in rest.split(",") if x):
            k, _, v = kv.partition("=")
            if k not in ("threads", "spin", "stop_spin", "prewarm_ms"):
                raise ValueError(f"variant {part!r}: unknown key {k!r} (threads, spin, stop_spin, prewarm_ms)")
            keys[k] = float(v) if k == "prewarm_ms" else int(v)
        out.append((part, runtime, keys))
    return out


def build(ck, runtime: str, keys: dict):
    from baku_client.exported import SESSION_DEFAULTS, ExportedNetwork
    from baku.policy import Policy

    pol = Policy.from_checkpoint(ck, runtime=runtime, threads=keys.get("threads", 0), log=lambda s: None)
    if runtime == "onnx" and ("spin" in keys or "stop_spin" in keys):
        config = dict(SESSION_DEFAULTS)
        if "stop_spin" in keys:
            config["session.force_spinning_stop"] = str(keys["stop_spin"])
        pol.backend.net = ExportedNetwork(pol.backend.folder, threads=keys.get("threads", 0),
                                          spin=bool(keys.get("spin", 1)), session_config=config)
    return pol


class Prewarm:
    """Runs one forward of ``net`` ``lead_s`` before each due time of a ``hz`` grid starting at ``start``;
    ``cpu_s`` is its thread's CPU time."""

    def __init__(self, net, feeds: dict, hz: float, lead_s: float, start: float, lock: threading.Lock):
        self.net, self.feeds, self.period, self.lead = net, feeds, 1.0 / hz, lead_s
        self.start, self.lock, self.stop, self.cpu_s, self.runs = start, lock, threading.Event(), 0.0, 0
        self.thread = threading.Thread(target=self._run, daemon=True)

    def _run(self) -> None:
        c0 = time.thread_time()
        k = 1
        while not self.stop.is_set():
            at = self.start + k * self.period - self.lead
            wait = at - time.perf_counter()
            if wait > 0:
                self.stop.wait(wait)
            if wait < -self.period / 2:  # fell behind (a long request): aim at the next slot
                k += 1
                continue
            with self.lock:  # never at the same time as the request itself
                self.net.session.run(None, self.feeds)
            self.runs += 1
            k += 1
        self.cpu_s = time.thread_time() - c0


@dataclass
class Series:
    """One variant's timed requests at one pace, accumulated over its blocks."""

    run: PacedRun
    cpu_s: float = 0.0
    wall_s: float = 0.0
    keep_warm_cpu_s: float = 0.0
    keep_warm_runs: int = 0

    def summary(self) -> dict:
        out = self.run.summary()
        out["process_cpu_ms_per_request"] = self.cpu_s / max(1, out["n"]) * 1e3
        out["process_core_pct"] = 100 * self.cpu_s / max(self.wall_s, 1e-9)
        if self.keep_warm_runs:
            out["keep_warm_core_pct"] = 100 * self.keep_warm_cpu_s / self.wall_s
            out["keep_warm_runs"] = self.keep_warm_runs
        return out


def measure(pol, hz: float, n: int, warmup: int, into: Series, prewarm_ms: float = 0.0) -> None:
    """``n`` timed requests of ``pol`` at ``hz`` after ``warmup`` untimed ones, added to ``into``."""
    from baku.export.onnx_export import example_inputs

    obs = [observation(pol, s) for s in range(16)]
    pol.reset(num_envs=1)
    lock = threading.Lock()
    i = [0]

    def request():
        with lock:
            out = pol.act(obs[i[0] % 16])
        i[0] += 1
        return out

    for _ in range(warmup):
        request()
    warm = None
    phase = 1.0 / hz if hz else 0.0  # the first timed request follows a whole idle period, as the others
    if prewarm_ms and hz and pol.backend is not None:
        net = pol.backend.net
        feeds = example_inputs(net.meta["inputs"], 1, len(net.instructions))
        warm = Prewarm(net, feeds, hz, prewarm_ms / 1e3, time.perf_counter() + phase, lock)
        warm.thread.start()
    c0, t0 = time.process_time(), time.perf_counter()
    run = Pacer(hz).run(request, n, phase_s=phase)
    into.cpu_s += time.process_time() - c0
    into.wall_s += time.perf_counter() - t0
    into.run.latency_ms += run.latency_ms
    into.run.started_s += run.started_s
    into.run.missed += run.missed
    into.run.late_starts += run.late_starts
    if warm is not None:
        warm.stop.set()
        warm.thread.join()
        into.keep_warm_cpu_s += warm.cpu_s
        into.keep_warm_runs += warm.runs


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--size", default="metaworld", choices=sorted(SIZES))
    ap.add_argument("--variants", default="onnx;onnx:threads=1;onnx:spin=0;torch")
    ap.add_argument("--pace-hz", type=float, default=10.0, help="requests per second (0 = back to back)")
    ap.add_argument("--requests", type=int, default=1000, help="timed requests per variant (>= 1,000 for a p99)")
    ap.add_argument("--block", type=int, default=100,
                    help="requests per variant in turn (the order rotating each round), so a change of the "
                         "machine's load hits every variant alike; each block starts with 2 untimed requests")
    ap.add_argument("--back-to-back", action="store_true", help="also each variant's unpaced series")
    ap.add_argument("--out", default="benchmarks/results/paced_act.json")
    args = ap.parse_args()
    variants = parse_variants(args.variants)
    from baku.serve.random_checkpoint import random_checkpoint

    before = load_info()
    paces = [args.pace_hz] + ([0.0] if args.back_to_back and args.pace_hz else [])
    with tempfile.TemporaryDirectory() as tmp:
        size = dict(SIZES[args.size])
        size.pop("target_p99_ms")
        ck = random_checkpoint(Path(tmp) / "ck", **size)
        pols = [build(ck, runtime, keys) for _, runtime, keys in variants]
        series = {(v[0], hz): Series(PacedRun(hz)) for v in variants for hz in paces}
        rounds = -(-args.requests // args.block)
        t_start = time.perf_counter()
        for r in range(rounds):
            k = r % len(variants)
            for (label, _, keys), pol in list(zip(variants, pols))[k:] + list(zip(variants, pols))[:k]:
                for hz in paces:
                    n = min(args.block, args.requests - r * args.block)
                    measure(pol, hz, n, 2, series[label, hz], keys.get("prewarm_ms", 0.0) if hz else 0.0)
            print(f"round {r + 1}/{rounds}, {time.perf_counter() - t_start:.0f} s", flush=True)
        rows = []
        for (label, runtime, keys), pol in zip(variants, pols):
            for hz in paces:
                rows.append({"variant": label, "runtime": pol.runtime, **keys, **series[label, hz].summary()})
    for row in rows:
        p99 = "—" if row["p99_ms"] is None else f"{row['p99_ms']:.2f}"
        extra = f"  keep-warm {row['keep_warm_core_pct']:.1f}% of a core" if "keep_warm_core_pct" in row else ""
        pace = f"paced {row['pace_hz']:g} Hz" if row["pace_hz"] else "back to back"
        print(f"{row['variant']:28s} {pace:14s} n {row['n']:5d}  p50 {row['p50_ms']:6.2f}  p90 {row['p90_ms']:6.2f}  "
              f"p99 {p99:>6s} ms  cpu/request {row['process_cpu_ms_per_request']:.2f} ms{extra}", flush=True)
    after = load_info()
    cmd = shlex.join([".venv/bin/python", "benchmarks/paced_act.py", *sys.argv[1:]])
    record = {"command": cmd, "machine": machine_info(), "size": args.size, "pace_hz": args.pace_hz,
              "block": args.block, "order": "blocks of --block requests per variant, the order rotating each round",
              "omp_num_threads": os.environ.get("OMP_NUM_THREADS"),
              "load": quiet_label(before, after, own_threads=os.cpu_count() or 1), "rows": rows,
              "date_utc": time.strftime("%Y-%m-%d %H:%M:%S", time.gmtime())}
    print(f"# {record['machine']['cpu']}: {record['load']['label']}")
    write_result(Path(args.out), record, indent=1)
    return 0


if __name__ == "__main__":
    sys.exit(main())
