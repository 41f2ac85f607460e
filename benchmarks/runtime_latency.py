"""Batch-1 policy step (checks + history + forward + temporal ensembling), PyTorch vs ONNX Runtime.

    flock /tmp/baku-heavy.lock env OMP_NUM_THREADS=2 .venv/bin/python benchmarks/runtime_latency.py --threads 2
    ... --onnx-variants "1t:threads=1;nospin:spin=0;int8:quantize=int8"    # ONNX Runtime options beside

For each size, one random-weight checkpoint of the real BAKU architecture (latency does not depend on
the weights) is loaded twice in this process: ``Policy.from_checkpoint(ck)`` (torch, eager,
inference mode, fp32) and ``Policy.from_checkpoint(ck, runtime="onnx")`` (its export, ONNX Runtime,
fp32), plus one ONNX policy per ``--onnx-variants`` entry (the same export with other session options,
or an int8 copy, ``baku export --quantize int8``), and with ``--local`` the torch-free runner of the client
package (``baku_client.runner.LocalPolicy``: numpy + onnxruntime, its own history and ensembling) on the
same export. Every policy acts on the same observation.

Interleaving (the design): whole episodes alternate, not single steps. A round runs one episode of
``--block`` steps (default 100, the episode length the ensembler is built for) per policy, one policy
after the other, the order rotated each round (torch first, then onnx first, ...), so drift in the
machine's load hits every policy alike; the first ``--block-warmup`` steps of each episode (default 5)
are not timed (they re-enter caches the other runtime evicted, and the ensembler fills up), and rounds
repeat until each policy has ``--steps`` timed steps (default 1,000; p99 needs >= 1,000). Alternating
step by step instead measured the two runtimes' interference, not either one: torch's OpenMP threads
keep spin-waiting after each torch call and take the cores from ONNX Runtime's next call (lead's
measurement, quiet Xeon AMX, 2 threads: the ONNX step's p50 / p99 was 6.25 / 17.4 ms interleaved step
by step against 3.5 / 4.75 ms with ONNX Runtime alone; ``session.run`` alone 3.2-3.4 / 4.2-4.4 ms).
Both runtimes still run in one process, as in ``baku serve``, and an episode of one follows an episode
of the other, so what is left of that interference shows in the episode's first timed steps.
``--processes`` puts each policy in its own process instead (spawned; the parent sends "run one
episode" and gets the times back, so the episodes still alternate and only one process computes at a
time): a robot computer runs one runtime, and this measures each without the other's idle threads.

Sizes: Meta-World (preset metaworld: 1 camera 84x84, no proprio, chunk 10, 4-d actions) and LIBERO
(preset libero: 2 cameras 128x128, 9-d proprio, chunk 10, 7-d actions). Targets (issue 15): p99 <= 4 ms
Meta-World-sized and <= 10 ms LIBERO-sized at 2 threads. Writes benchmarks/results/runtime_latency_<t>t.json
with the design, the machine and the load before and after (benchmarks/machine.py's quiet rule), and
each variant's largest action difference from torch.
"""

from __future__ import annotations

import argparse
import contextlib
import os
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from machine import load_info, machine_info, percentiles, quiet_label, write_result  # noqa: E402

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


def parse_variants(spec: str) -> dict[str, dict]:
    """"name:key=val,key=val;name2:..." -> {name: {key: val}}. Keys: threads (int), spin (0/1), batch (N: a
    fixed-batch export), fuse (0: no baku.export.fuse), quantize (int8), and ONNX Runtime session config
    entries by their dotted names (session.set_denormal_as_zero=1)."""
    out = {}
    for item in filter(None, (x.strip() for x in spec.split(";"))):
        name, _, kv = item.partition(":")
        out[f"onnx_{name.strip()}"] = dict(p.split("=", 1) for p in kv.split(",") if p.strip())
    return out


def onnx_variant(policy, export: Path, threads: int, opts: dict):
    """An OnnxBackend of the export (or of another export of the policy: ``batch=1`` fixed batch,
    ``fuse=0`` without baku.export.fuse; or of its int8 copy) with the variant's options."""
    from baku.export.onnx_export import export_onnx
    from baku.export.runtime import OnnxBackend

    opts = dict(opts)
    folder = export
    batch, fuse = opts.pop("batch", None), opts.pop("fuse", "1") not in ("0", "false")
    if batch or not fuse:
        folder = export.parent / f"onnx_b{batch or 'dyn'}_{'fused' if fuse else 'plain'}"
        if not folder.exists():
            export_onnx(policy.model, policy.meta, folder, batch=int(batch) if batch else None, fuse=fuse,
                        log=lambda s: None)
    q = opts.pop("quantize", None)
    if q:
        from baku.export.quantize import quantize_export

        src, folder = folder, folder.parent / f"{folder.name}_{q}"
        if not folder.exists():
            quantize_export(src, folder, q, log=lambda s: None)
    threads = int(opts.pop("threads", threads))
    spin = opts.pop("spin", "1") not in ("0", "false")
    return OnnxBackend(folder, threads, spin=spin, session_config=opts or None)


def make_policy(name: str, ck, threads: int, export: Path, variants: dict, torch_policy=None):
    """One of the compared policies: "torch", "onnx" (its export), "local" (the torch-free runner on the
    same export) or an ONNX variant from ``--onnx-variants``."""
    from baku.policy import Policy

    if name == "torch":
        return torch_policy or Policy.from_checkpoint(ck, runtime="torch")
    if name == "onnx":
        return Policy.from_checkpoint(ck, runtime="onnx", threads=threads, export_dir=export)
    if name == "local":  # the runner a robot computer uses (numpy + onnxruntime), on the same export
        from baku_client.runner import LocalPolicy

        return LocalPolicy(export, threads=threads)
    base = torch_policy or Policy.from_checkpoint(ck, runtime="torch")
    return Policy(base.model, base.meta, backend=onnx_variant(base, export, threads, variants[name]))


def run_episode(p, obs: dict, block: int, block_warmup: int) -> tuple[list[float], np.ndarray]:
    """One episode of ``block`` steps from a reset; (times of the steps after the warm-up, ms; actions)."""
    import torch

    p.reset(num_envs=1)
    ms, acts = [], []
    for i in range(block):
        t = time.perf_counter()
        with torch.inference_mode():
            a = p.act(obs)
        dt = (time.perf_counter() - t) * 1e3
        if i >= block_warmup:
            ms.append(dt)
        acts.append(a)
    return ms, np.stack(acts)


def _policy_process(conn, name: str, ck: str, threads: int, export: str, variants: dict) -> None:
    """--processes: one policy in its own interpreter, running the episodes its parent asks for."""
    import torch

    torch.set_num_threads(threads)
    p = make_policy(name, ck, threads, Path(export), variants)
    conn.send(("ready", name))
    while True:
        msg = conn.recv()
        if msg is None:
            return
        obs, block, warm = msg
        conn.send(run_episode(p, obs, block, warm))


def _recv(conn, name: str):
    try:
        return conn.recv()
    except EOFError:
        raise RuntimeError(f"{name}: its policy process died (its traceback is above; a spawned child must be able "
                           "to import this script: run it as `python benchmarks/runtime_latency.py`)") from None


def compare(ck, threads: int, steps: int, block: int = 100, block_warmup: int = 5, variants: dict | None = None,
            no_spin: bool = False, local: bool = False, processes: bool = False) -> dict:
    """Every policy runs whole episodes in turn, the order rotated each round, until each has ``steps`` timed
    steps. ``processes``: each policy lives in its own process (only the one whose episode runs is busy), so
    no runtime's idle threads (torch's spinning OpenMP team) share the process with another's."""
    import torch

    torch.set_num_threads(threads)
    t0 = time.perf_counter()
    export = Path(ck).parents[2] / "onnx"
    variants = dict(variants or {})
    if no_spin:  # the same export with ONNX Runtime's idle threads yielding instead of spinning
        variants.setdefault("onnx_nospin", {"spin": "0"})
    names = ["torch", "onnx", *variants, *(["local"] if local else [])]
    tp = make_policy("torch", ck, threads, export, variants)
    op = make_policy("onnx", ck, threads, export, variants, tp)  # exports once, here, before any child starts
    obs = observation(tp, 0)
    export_bytes = (export / "model.onnx").stat().st_size
    if processes:
        import multiprocessing as mp

        ctx = mp.get_context("spawn")
        del tp, op
        runners, procs, conns = {}, [], []
        for k in names:
            a, b = ctx.Pipe()
            proc = ctx.Process(target=_policy_process, args=(b, k, str(ck), threads, str(export), variants),
                               daemon=True)
            proc.start()
            b.close()  # the child holds its own end: if it dies, recv() here ends with EOFError, not a hang
            procs.append(proc)
            conns.append(a)
            if _recv(a, k)[0] != "ready":
                raise RuntimeError(f"{k}: its process did not start")

            def run(obs, block, warm, conn=a, k=k):
                conn.send((obs, block, warm))
                return _recv(conn, k)
            runners[k] = run
    else:
        pols = {"torch": tp, "onnx": op, **{k: make_policy(k, ck, threads, export, variants, tp) for k in names[2:]}}
        runners = {k: (lambda obs, block, warm, p=pols[k]: run_episode(p, obs, block, warm)) for k in names}
    load_s = time.perf_counter() - t0
    ms = {k: [] for k in names}
    first = {}  # each policy's actions over its first episode: the same observations, the same ensembling
    r = 0
    try:
        while min(len(v) for v in ms.values()) < steps:
            order = names[r % len(names):] + names[:r % len(names)]
            for k in order:
                times, acts = runners[k](obs, block, block_warmup)
                ms[k].extend(times)
                first.setdefault(k, acts)
            r += 1
    finally:
        if processes:
            for conn, proc in zip(conns, procs):
                with contextlib.suppress(OSError):
                    conn.send(None)
                proc.join(timeout=10)
    out = {k: percentiles(v) for k, v in ms.items()}
    diffs = {k: float(np.abs(first["torch"] - first[k]).max()) for k in names if k != "torch"}
    out["max_abs_action_diff"] = diffs["onnx"]
    out["max_abs_action_diff_by_variant"] = diffs
    out["episodes_per_policy"] = r
    out["variants"] = {k: variants.get(k, {}) for k in names if k.startswith("onnx_")}
    out["load_and_export_s"] = round(load_s, 1)
    out["export_mib"] = round(export_bytes / 2**20, 1)
    out["processes"] = "one per policy" if processes else "all policies in one process"
    return out


def fmt(x) -> str:
    return "—" if x is None else f"{x:.2f}"


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--steps", type=int, default=1000, help="timed steps per policy (>= 1,000 for a p99)")
    ap.add_argument("--block", type=int, default=100, help="steps per episode; episodes of the policies alternate")
    ap.add_argument("--block-warmup", type=int, default=5, help="untimed first steps of each episode")
    ap.add_argument("--sizes", default="metaworld,libero")
    ap.add_argument("--onnx-variants", default="",
                    help="extra ONNX policies, 'name:key=val,...;...' (threads=N, spin=0, batch=1, fuse=0, quantize=int8, "
                         "session.<entry>=V)")
    ap.add_argument("--no-spin", action="store_true",
                    help="also time the export with ONNX Runtime's spin-waiting off (session.intra_op.allow_spinning=0)")
    ap.add_argument("--local", action="store_true",
                    help="also time baku_client.runner.LocalPolicy (torch-free, numpy + onnxruntime) on the same export")
    ap.add_argument("--processes", action="store_true",
                    help="each policy in its own process (episodes still alternate; one process busy at a time)")
    ap.add_argument("--out", default="", help="JSON (default benchmarks/results/runtime_latency_<threads>t.json)")
    args = ap.parse_args()
    if not 0 <= args.block_warmup < args.block:
        ap.error("--block-warmup must be in [0, --block)")
    out = Path(args.out or f"benchmarks/results/runtime_latency_{args.threads}t.json")
    variants = parse_variants(args.onnx_variants)
    from baku.serve.random_checkpoint import random_checkpoint

    before = load_info()
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        for name in args.sizes.split(","):
            size = dict(SIZES[name])
            target = size.pop("target_p99_ms")
            ck = random_checkpoint(Path(tmp) / name, **size)
            r = {"size": name, "target_p99_ms": target,
                 **compare(ck, args.threads, args.steps, args.block, args.block_warmup, variants, args.no_spin,
                         args.local, args.processes)}
            r["onnx_meets_target"] = r["onnx"]["p99_ms"] is not None and r["onnx"]["p99_ms"] <= target
            rows.append(r)
            print(f"{name:9s} torch p50 {r['torch']['median_ms']:6.2f} p99 {fmt(r['torch']['p99_ms']):>6s} ms | "
                  f"onnx p50 {r['onnx']['median_ms']:6.2f} p99 {fmt(r['onnx']['p99_ms']):>6s} ms "
                  f"(target p99 <= {target} ms: {'met' if r['onnx_meets_target'] else 'MISSED'}); "
                  f"max |action diff| {r['max_abs_action_diff']:.1e}", flush=True)
            for k in [*r["variants"], *(["local"] if args.local else [])]:
                print(f"{'':9s} {k:16s} p50 {r[k]['median_ms']:6.2f} p99 {fmt(r[k]['p99_ms']):>6s} ms "
                      f"({'no p99' if r[k]['p99_ms'] is None else 'meets' if r[k]['p99_ms'] <= target else 'misses'} the "
                      f"target); max |action diff| "
                      f"from torch {r['max_abs_action_diff_by_variant'][k]:.1e}", flush=True)
    header = {"command": f"OMP_NUM_THREADS={os.environ.get('OMP_NUM_THREADS', '')} .venv/bin/python "
                         f"benchmarks/runtime_latency.py --threads {args.threads} --steps {args.steps} "
                         f"--block {args.block} --block-warmup {args.block_warmup}"
                         + (f" --onnx-variants '{args.onnx_variants}'" if args.onnx_variants else "")
                         + (" --no-spin" if args.no_spin else "") + (" --local" if args.local else "")
                         + (" --processes" if args.processes else ""),
              "machine": machine_info(), "threads": args.threads, "batch": 1,
              "load": quiet_label(before, load_info(), own_threads=args.threads),
              "timed": "Policy.act(obs) of one env: observation checks, history, forward, temporal ensembling",
              "interleaving": {"unit": "episode", "block_steps": args.block, "untimed_first_steps": args.block_warmup,
                               "order": "rotated every round (torch, onnx, ... then onnx, ..., torch)",
                               "process": "one per policy" if args.processes else "all policies in one process",
                               "why": "step-by-step alternation measured torch's spinning OpenMP threads taking the "
                                      "cores from ONNX Runtime's next call, not either runtime"}}
    print(f"# {header['machine']['cpu']}, {args.threads} threads: {header['load']['label']}")
    write_result(out, {"header": header, "rows": rows}, indent=1)
    return 0


if __name__ == "__main__":
    sys.exit(main())
