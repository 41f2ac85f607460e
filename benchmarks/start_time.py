"""How long ``Policy.from_checkpoint`` takes: the first start (export into ``<checkpoint>/export/``) against the
starts after it (the cached export, checked by hash and parity), and the PyTorch policy's for reference.

    .venv/bin/python benchmarks/start_time.py --size metaworld --starts 5

A random-weight checkpoint of the size (``runtime_latency.SIZES``) is written into a temporary folder. The
first start is a ``Policy.from_checkpoint`` call in this process; each later one runs in a new process, as a
``baku serve`` start does, timed from the call to its return (the export's parity check and the session's
first run included; baku's own import timed apart). Writes benchmarks/results/start_time.json with the
machine and the load.
"""

from __future__ import annotations

import argparse
import shlex
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
from machine import load_info, machine_info, quiet_label, write_result  # noqa: E402
from runtime_latency import SIZES  # noqa: E402


def timed(fn) -> tuple[float, object]:
    t = time.perf_counter()
    out = fn()
    return time.perf_counter() - t, out


CHILD = """
import json, sys, time
t0 = time.perf_counter()
from baku.policy import Policy
t1 = time.perf_counter()
p = Policy.from_checkpoint(sys.argv[1], runtime=sys.argv[2], log=lambda s: None)
t2 = time.perf_counter()
print(json.dumps({"import_s": t1 - t0, "load_s": t2 - t1, "runtime": p.runtime,
                  "onnx_imported": "onnx" in sys.modules}))
"""


def fresh_start(ck, runtime: str) -> dict:
    """One start in a new process, as ``baku serve`` makes it: baku's import and the policy's load, timed apart."""
    import json
    import subprocess

    out = subprocess.run([sys.executable, "-c", CHILD, str(ck), runtime], capture_output=True, text=True, check=True)
    return {k: round(v, 3) if isinstance(v, float) else v for k, v in json.loads(out.stdout.splitlines()[-1]).items()}


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--size", default="metaworld", choices=sorted(SIZES))
    ap.add_argument("--starts", type=int, default=5, help="starts after the first (cached)")
    ap.add_argument("--out", default="benchmarks/results/start_time.json")
    args = ap.parse_args()
    from baku.policy import Policy
    from baku.serve.random_checkpoint import random_checkpoint

    before = load_info()
    with tempfile.TemporaryDirectory() as tmp:
        size = dict(SIZES[args.size])
        size.pop("target_p99_ms")
        ck = random_checkpoint(Path(tmp) / "ck", **size)
        quiet = lambda s: None  # noqa: E731
        first, pol = timed(lambda: Policy.from_checkpoint(ck, runtime="auto", log=quiet))
        assert pol.runtime == "onnx", pol.runtime_note
        folder = pol.backend.folder
        mib = sum(f.stat().st_size for f in folder.iterdir()) / 2**20
        cached = [fresh_start(ck, "auto") for _ in range(args.starts)]
        torch_s = [fresh_start(ck, "torch") for _ in range(args.starts)]
    after = load_info()
    record = {"command": shlex.join([".venv/bin/python", "benchmarks/start_time.py", *sys.argv[1:]]),
              "machine": machine_info(), "size": args.size, "export_mib": round(mib, 1),
              "first_start_s": round(first, 3), "cached_starts": cached, "torch_starts": torch_s,
              "load": quiet_label(before, after, own_threads=1),
              "date_utc": time.strftime("%Y-%m-%d %H:%M:%S", time.gmtime())}
    span = lambda rows: f"{min(r['load_s'] for r in rows):.3f}-{max(r['load_s'] for r in rows):.3f} s"  # noqa: E731
    print(f"{args.size}: first start (export, {mib:.1f} MiB) {first:.2f} s; later starts, each in a new process: "
          f"cached export {span(cached)} ({cached[0]['runtime']}), torch {span(torch_s)}; importing baku.policy "
          f"{min(r['import_s'] for r in cached):.2f} s more")
    print(f"# {record['machine']['cpu']}: {record['load']['label']}")
    write_result(Path(args.out), record, indent=1)
    return 0


if __name__ == "__main__":
    sys.exit(main())
