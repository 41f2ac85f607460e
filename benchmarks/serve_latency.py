"""Round-trip latency of ``baku serve`` on this machine: 1, 4 and 16 concurrent robots, each at a robot's pace.

    .venv/bin/python benchmarks/serve_latency.py --pace-hz 10          # full run, ~10 min
    python benchmarks/serve_latency.py --pace-hz 10,0 --clients 1,4    # paced and back to back, in turn
    python benchmarks/serve_latency.py --quick              # 15 requests per robot, no p99
    python benchmarks/serve_latency.py --threads 2 --precision bf16 --out benchmarks/results/serve_latency.json
    .venv/bin/python benchmarks/serve_latency.py --runtimes torch,onnx --images raw \
        --clients 1,16 --out benchmarks/results/serve_latency_runtimes.json   # both runtimes, one run

``--pace-hz`` (alias ``--hz``): each robot sends a request on a fixed grid at that rate (``pacing.Pacer``: an
overrun skips the slots it missed and counts them, as ``FixedRateLoop`` does on a robot), so the server idles
between a robot's requests as it does in deployment; 0 sends them back to back. Several rates are measured in
turn at each setting, on the same server, so a change of the machine's load hits both.
``--runtimes``: the server's ``--runtime`` (torch, onnx; several = one server each, run one after the
other per model, so both appear in one JSON). ``--solo-threads 0,1``: with onnx, one server per value
(``baku serve --solo-threads``; ``auto`` = its default, off), all started together and measured in turn at each
robot count, so the variants are interleaved in one run. ``--inline on,off`` does the same for ``baku serve
--inline`` (a lone request computed on its decode worker) against ``--no-inline`` (always handed to the
inference thread); rows tagged ``/hand`` are the latter.

Two policy sizes, the real BAKU architecture with random weights (latency does not depend on the
weights): Meta-World-sized (1 camera 84x84, no proprio, chunk 10) and xArm-sized (4 cameras
128x128, 8-d proprio, chunk 20). Each client is a ``baku_client.PolicyClient`` running its own
paced loop (``--pace-hz``, 10 Hz by default: the paper's control rate) in a thread of this process; the server is a
separate ``baku serve`` process. Frames are sent raw (uint8) or as JPEG (quality 90).

Reported per setting, from ``--samples`` requests in all (default 1,000, split over the robots;
a p99 from fewer is one or two observations, so it is null below 1,000): the round trip
(client send -> reply decoded) p50/p95/p99 without the client's frame encoding, the same with
it (``call_*``: what a robot's ``infer()`` call costs, JPEG compression included), the encoding
alone, the server's pure inference time (``infer_ms``) and queueing (``queue_ms``, waiting for
the one inference thread), and missed deadlines. The JSON records the machine and the load
before and after, and says "quiet" only by the rule in benchmarks/machine.py. Prints a table and
writes JSON.
"""

from __future__ import annotations

import argparse
import contextlib
import math
import os
import sys
import tempfile
import threading
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from machine import load_info, machine_info, percentiles, quiet_label, write_result  # noqa: E402
from pacing import Pacer  # noqa: E402

MODELS = {
    "metaworld": dict(preset_name="metaworld", cameras=["corner"], image_size=84, proprio_dim=4, action_dim=4,
                      overrides=["data.chunk=10"]),
    "xarm": dict(preset_name="xarm", cameras=["cam0", "cam1", "cam2", "cam3"], image_size=128, proprio_dim=8,
                 action_dim=7, overrides=["data.chunk=20"]),
}


def one_setting(url: str, meta: dict, clients: int, jpeg: bool, requests: int, hz: float) -> dict:
    from baku_client import PolicyClient
    from baku_client import protocol as P

    rng = np.random.default_rng(0)
    size = meta["image_size"]
    frames = {c: rng.integers(0, 255, (size, size, 3), dtype=np.uint8) for c in meta["cameras"]}
    obs = {"images": frames, "proprio": np.zeros(meta["proprio_dim"] or 1, np.float32),
           "instruction": meta["instructions"][0]}
    if not meta["proprio_dim"]:
        obs.pop("proprio")
    results: list[dict] = []
    lock = threading.Lock()
    barrier = threading.Barrier(clients)

    def robot(i: int):
        c = PolicyClient(url, timeout=30, jpeg_quality=90 if jpeg else None)
        for _ in range(3):  # warm-up (first-call allocations, JIT-free but caches)
            c.infer(obs)
        c.reset()
        barrier.wait()
        rtt, call, infer, queue, enc = [], [], [], [], []

        def record(out: dict, ms: float) -> None:
            call.append(ms)  # encode + round trip, what the robot waits
            enc.append(ms - out["rtt_ms"])
            rtt.append(out["rtt_ms"])
            infer.append(out["timing"]["infer_ms"])
            queue.append(out["timing"]["queue_ms"])

        # the robots' phases spread over one period, as real robots' would be
        run = Pacer(hz).run(lambda: c.infer(obs), requests, phase_s=i / (hz * clients) if hz else 0.0,
                            on_result=record)
        c.close()
        with lock:
            results.append({"rtt": rtt, "call": call, "infer": infer, "queue": queue, "encode": enc,
                            "missed": run.missed, "overruns": run.late_starts})

    threads = [threading.Thread(target=robot, args=(i,)) for i in range(clients)]
    [t.start() for t in threads]
    [t.join() for t in threads]
    cat = lambda k: np.concatenate([r[k] for r in results])  # noqa: E731
    rtt, call = percentiles(cat("rtt")), percentiles(cat("call"))  # p99: None below 1,000 samples
    infer = percentiles(cat("infer"))
    outside_p99 = percentiles(cat("rtt") - cat("infer"))["p99_ms"]
    wire = len(P.pack({"obs": P.encode_obs(obs, 90 if jpeg else None)}))
    return {"clients": clients, "images": "jpeg" if jpeg else "raw", "request_bytes": wire, "n": rtt["n"],
            "rtt_p50_ms": rtt["median_ms"], "rtt_p95_ms": rtt["p95_ms"], "rtt_p99_ms": rtt["p99_ms"],
            "call_p50_ms": call["median_ms"], "call_p95_ms": call["p95_ms"], "call_p99_ms": call["p99_ms"],
            "infer_p50_ms": infer["median_ms"],
            # where a slow request's time went: the server's forward, or the rest (transport, decode, queue)
            "infer_p95_ms": infer["p95_ms"], "infer_p99_ms": infer["p99_ms"],
            "outside_infer_p99_ms": outside_p99,
            "queue_p50_ms": float(np.percentile(cat("queue"), 50)),
            "client_encode_p50_ms": float(np.percentile(cat("encode"), 50)),
            "missed_deadlines": int(sum(r["missed"] for r in results)),
            "overruns": int(sum(r["overruns"] for r in results))}


def print_row(r: dict, tag: str, inline: str) -> None:
    p99 = "—" if r["rtt_p99_ms"] is None else f"{r['rtt_p99_ms']:.1f}"
    cp99 = "—" if r["call_p99_ms"] is None else f"{r['call_p99_ms']:.1f}"
    tag += "" if inline == "on" else "/hand"
    pace = f"{r['pace_hz']:g} Hz" if r["pace_hz"] else "b2b"
    print(f"{r['model']:9s} {tag:10s} {pace:6s} {r['clients']:3d} clients {r['images']:4s} "
          f"{r['request_bytes'] / 1024:7.1f} KiB  n {r['n']:5d}  rtt p50 "
          f"{r['rtt_p50_ms']:6.1f} p95 {r['rtt_p95_ms']:6.1f} p99 {p99:>6s} ms | with "
          f"encoding p50 {r['call_p50_ms']:6.1f} p99 {cp99:>6s}  (infer p50 "
          f"{r['infer_p50_ms']:6.1f} p95 {r['infer_p95_ms']:6.1f}, queue "
          f"{r['queue_p50_ms']:6.1f}) missed {r['missed_deadlines']}", flush=True)


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--models", default="metaworld,xarm")
    ap.add_argument("--clients", default="1,4,16")
    ap.add_argument("--samples", type=int, default=1000,
                    help="requests per setting, split over the robots (>= 1,000 for a p99)")
    ap.add_argument("--requests", type=int, default=0, help="requests per robot per setting (overrides --samples)")
    ap.add_argument("--quick", action="store_true", help="15 requests per robot (no p99)")
    ap.add_argument("--threads", type=int, default=1,
                    help="torch threads of the server (1: on a shared machine more threads spin and contend)")
    ap.add_argument("--precision", choices=["fp32", "bf16"], default="fp32", help="server inference precision")
    ap.add_argument("--max-batch", type=int, default=32, help="server micro-batching (1 = off)")
    ap.add_argument("--pace-hz", "--hz", dest="hz", default="10",
                    help="each robot's request rate on a fixed grid (default 10, the paper's; 0 = back to back); "
                         "several (10,0) are measured in turn at each setting, on the same server")
    ap.add_argument("--runtimes", default="auto",
                    help="server --runtime values to run in turn (auto, torch, onnx; default auto, baku serve's)")
    ap.add_argument("--images", default="raw,jpeg", help="frame encodings to run (raw, jpeg)")
    ap.add_argument("--solo-threads", default="auto",
                    help="onnx: the server's --solo-threads values, comma-separated (auto = its default)")
    ap.add_argument("--inline", default="off",
                    help="the server's --inline / --no-inline, comma-separated (on,off: one server each, interleaved)")
    ap.add_argument("--out", default="benchmarks/results/serve_latency.json")
    args = ap.parse_args()
    os.environ.setdefault("OMP_NUM_THREADS", "1")  # this process only runs clients
    from baku.serve.process import ServerProcess
    from baku.serve.random_checkpoint import random_checkpoint
    from baku_client import PolicyClient

    def per_robot(n: int) -> int:
        return 15 if args.quick else args.requests or math.ceil(args.samples / n)

    paces = [float(x) for x in args.hz.split(",")]
    before = load_info()
    info = {"command": " ".join([Path(sys.executable).name, *sys.argv]), "machine": machine_info(),
            "server_threads": args.threads, "precision": args.precision, "max_batch": args.max_batch,
            "pace_hz": paces, "runtimes": args.runtimes.split(","), "solo_threads": args.solo_threads.split(","),
            "inline": args.inline.split(","), "requests_per_robot": {n: per_robot(int(n)) for n in args.clients.split(",")},
            "date_utc": time.strftime("%Y-%m-%d %H:%M:%S", time.gmtime())}
    print(f"# {info['command']}\n# {info['machine']['cpu']}, {info['machine']['cores']} cores, torch "
          f"{info['machine']['torch']}, server threads {args.threads}, {args.precision}, max batch "
          f"{args.max_batch}; load average at start {before['load1']:.2f}")
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        for name in args.models.split(","):
            ck = random_checkpoint(Path(tmp) / name, **MODELS[name])
            for rt in args.runtimes.split(","):
                extra = ["--runtime", rt]  # the export is cached beside the checkpoint: made once per model
                solos = args.solo_threads.split(",") if rt != "torch" else ["auto"]
                variants = [(solo, inl) for solo in solos for inl in args.inline.split(",")]
                with contextlib.ExitStack() as stack:
                    servers = {}
                    for solo, inl in variants:
                        flag = ([] if solo == "auto" else ["--solo-threads", solo]) + \
                            (["--inline"] if inl == "on" else ["--no-inline"])
                        servers[solo, inl] = stack.enter_context(ServerProcess(
                            ck, "--quiet", "--no-new-instructions", "--precision", args.precision,
                            "--max-batch", str(args.max_batch), *extra, *flag, threads=args.threads,
                            start_timeout=300))
                    meta = PolicyClient(servers[variants[0]].url).metadata
                    for n in (int(x) for x in args.clients.split(",")):
                        for jpeg in (enc == "jpeg" for enc in args.images.split(",")):
                            for hz, ((solo, inl), srv) in ((hz, v) for hz in paces for v in servers.items()):
                                r = {"model": name, "runtime": rt, "served_runtime": meta.get("runtime"),
                                     "solo_threads": solo, "inline": inl, "pace_hz": hz,
                                     **one_setting(srv.url, meta, n, jpeg, per_robot(n), hz)}
                                rows.append(r)
                                print_row(r, f"{rt}/{solo}" if rt != "torch" else rt, inl)
    info["load"] = quiet_label(before, load_info(), own_threads=args.threads + 1)  # server + this client process
    print(f"# {info['load']['label']}")
    out = Path(args.out)
    write_result(out, {**info, "results": rows}, indent=1)
    return 0


if __name__ == "__main__":
    sys.exit(main())
