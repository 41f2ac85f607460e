"""The first minute of a newcomer: README's Quickstart commands run exactly as written, each timed.

    flock /tmp/baku-heavy.lock .venv/bin/python benchmarks/quickstart.py               # ~1 min
    flock /tmp/baku-heavy.lock .venv/bin/python benchmarks/quickstart.py --busy 1 \
        --out benchmarks/results/quickstart_busy.json                                 # one competing process

What runs: in a fresh folder, with this checkout's ``.venv/bin`` first on PATH (what ``source
.venv/bin/activate`` does), each command of ``QUICKSTART`` below through ``bash -c``, as a shell runs it
(``runs/latest`` is the run ``baku train`` just made). These are the Quickstart's first lines, the ones that need nothing but baku
(tests/test_quickstart_bench.py checks that each stands verbatim in README's Quickstart block); the
later lines need downloaded data (``baku import libero path/to/libero_10/``), a simulator collection
or hours of training and are not a first minute. Start-up rows beside them:
``python -c "import torch"`` (the floor of any command that trains), ``baku --help`` (imports no torch),
``baku info data/toy`` (a dataset: no torch either), and ``baku train tiny ... train.steps=1`` (process
start to the first optimizer step, with the end-of-run validation and checkpoint: the start-up cost).

Passes: ``cold`` runs with empty caches (``XDG_CACHE_HOME`` a new folder: the fused kernels compile and
MiniLM loads, as on a new machine), ``warm`` repeats everything in another fresh folder with the caches
the cold pass filled (every later run). ``--train-overrides "train.threads=2;train.precision=fp32"``
adds, in the warm pass, the Quickstart's train command with each override set appended, to compare.

``--busy N`` starts N CPU-bound processes (``python -c "while True: pass"``, nice 0) for the whole run:
a busy machine as a newcomer's laptop is (a browser, a build), the setting of issue 15's "well under a
minute". Writes a table to stdout and JSON (``--out``, default benchmarks/results/quickstart.json) with
the exact commands, the machine (benchmarks/machine.py) and the load before and after each command.
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
from machine import load_info, machine_info, quiet_label  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
# README's Quickstart, first lines, verbatim (without the comments).
QUICKSTART = [
    "baku synth data/toy",
    "baku train tiny data.path=data/toy",
    "baku info runs/latest",
    "baku act runs/latest --dataset data/toy --episode 0",
]
STARTUP = [
    ("import torch", 'python -c "import torch"'),
    ("--help", "baku --help"),
    ("info (dataset)", "baku info data/toy"),
    ("first train step", "baku train tiny data.path=data/toy train.steps=1 train.progress=false "
                         "train.run_name=first-step"),
]


def run_one(cmd: str, cwd: Path, env: dict, timeout: float) -> dict:
    """Wall seconds, exit status and the last output lines of one shell command."""
    before = load_info()
    t0 = time.perf_counter()
    try:
        p = subprocess.run(["bash", "-c", cmd], cwd=cwd, env=env, capture_output=True, text=True, timeout=timeout)
        rc, out = p.returncode, (p.stdout + p.stderr)
    except subprocess.TimeoutExpired as e:
        rc, out = 124, f"timed out after {timeout} s: {e}"
    wall = time.perf_counter() - t0
    after = load_info()
    tail = [ln for ln in out.replace("\r", "\n").splitlines() if ln.strip()][-3:]
    return {"command": cmd, "wall_s": round(wall, 3), "rc": rc, "load1_before": before["load1"],
            "load1_after": after["load1"], "tail": tail}


def train_rate(folder: Path) -> dict:
    """samples/s and the training clock of the Quickstart's run (its log.jsonl), for the table."""
    runs = sorted(p for p in (folder / "runs").glob("tiny-*") if (p / "log.jsonl").exists())
    if not runs:
        return {}
    rows = [json.loads(ln) for ln in (runs[-1] / "log.jsonl").read_text().splitlines() if ln.strip()]
    cfg = json.loads((runs[-1] / "config.json").read_text())
    rates = [r["samples_per_s"] for r in rows if "samples_per_s" in r]
    return {"train_s": rows[-1].get("train_s") if rows else None,
            "samples_per_s_median": sorted(rates)[len(rates) // 2] if rates else None,
            # train.threads (0 = every core) and the count the thread governor ran the last logged step at
            "threads": cfg["train"]["threads"], "threads_last": next((r["threads"] for r in reversed(rows)
                                                                     if "threads" in r), None),
            "precision": cfg["train"]["precision"],
            "steps": cfg["train"]["steps"]}


def one_pass(name: str, env: dict, timeout: float, overrides: list[str]) -> list[dict]:
    work = Path(tempfile.mkdtemp(prefix=f"baku-quickstart-{name}-"))
    rows = []
    try:
        # The Quickstart in order, as a newcomer types it; then the start-up rows in the same folder.
        for cmd in QUICKSTART:
            r = {"pass": name, "what": "quickstart", **run_one(cmd, work, env, timeout)}
            if cmd.startswith("baku train"):
                r.update(train_rate(work))
            rows.append(r)
        for what, cmd in STARTUP:
            rows.append({"pass": name, "what": what, **run_one(cmd, work, env, timeout)})
        for i, extra in enumerate(overrides if name == "warm" else []):
            sub = work / f"variant{i}"
            sub.mkdir()
            (sub / "data").symlink_to(work / "data")
            cmd = f"{QUICKSTART[1]} {extra.strip()}"
            rows.append({"pass": name, "what": f"variant: {extra.strip()}", **run_one(cmd, sub, env, timeout),
                         **train_rate(sub)})
    finally:
        shutil.rmtree(work, ignore_errors=True)
    return rows


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--passes", default="cold,warm", help="cold (empty kernel/text caches), warm, or both")
    ap.add_argument("--busy", type=int, default=0, help="competing CPU-bound processes during the run")
    ap.add_argument("--train-overrides", default="", help="';'-separated override sets for extra train rows")
    ap.add_argument("--timeout", type=float, default=900, help="seconds per command")
    ap.add_argument("--out", default="benchmarks/results/quickstart.json")
    args = ap.parse_args()
    env = dict(os.environ)
    env["PATH"] = f"{ROOT / '.venv' / 'bin'}{os.pathsep}{env.get('PATH', '')}"
    env["VIRTUAL_ENV"] = str(ROOT / ".venv")
    for k in ("OMP_NUM_THREADS", "MKL_NUM_THREADS", "BAKU_KERNEL_CACHE", "BAKU_TEXT_CACHE"):
        env.pop(k, None)  # a newcomer's shell sets none of these
    busy = [subprocess.Popen([sys.executable, "-c", "while True: pass"]) for _ in range(args.busy)]
    before = load_info()
    rows = []
    cold_cache = Path(tempfile.mkdtemp(prefix="baku-quickstart-cache-"))
    try:
        for name in args.passes.split(","):
            penv = dict(env)
            if name == "cold":
                penv["XDG_CACHE_HOME"] = str(cold_cache)
            elif "cold" in args.passes:  # warm after cold: the caches the cold pass filled
                penv["XDG_CACHE_HOME"] = str(cold_cache)
            overrides = [o for o in args.train_overrides.split(";") if o.strip()]
            rows += one_pass(name, penv, args.timeout, overrides)
    finally:
        for p in busy:
            p.kill()
            p.wait()
        shutil.rmtree(cold_cache, ignore_errors=True)
    after = load_info()
    load = quiet_label(before, after, own_threads=2 + args.busy)
    if args.busy:
        load["quiet"] = False
        load["label"] = f"busy: {args.busy} competing CPU-bound process(es); " + load["label"]
    machine = machine_info()
    print(f"# {machine['cpu']}, {machine['cores']} cores, native bf16 {machine['native_bf16']}; {load['label']}")
    print(f"{'pass':5s} {'what':28s} {'wall s':>7s} {'rc':>3s} {'load':>11s}  command")
    for r in rows:
        threads = r.get("threads_last") or r.get("threads") or "all"
        extra = (f"  [{r['steps']} steps, {threads} thread(s), {r['precision']}, "
                 f"{r['samples_per_s_median']:.0f} samples/s]" if r.get("samples_per_s_median") else "")
        print(f"{r['pass']:5s} {r['what'][:28]:28s} {r['wall_s']:7.2f} {r['rc']:3d} "
              f"{r['load1_before']:5.2f}>{r['load1_after']:<5.2f}  {r['command']}{extra}")
    failed = [r for r in rows if r["rc"] != 0]
    for r in failed:
        print(f"FAILED ({r['rc']}): {r['command']}: {' | '.join(r['tail'])}")
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    header = {"command": " ".join([".venv/bin/python", *sys.argv]), "machine": machine, "load": load,
              "busy_processes": args.busy, "date_utc": time.strftime("%Y-%m-%d %H:%M:%S", time.gmtime()),
              "shell": "bash -c CMD in a fresh folder, .venv/bin first on PATH, OMP_NUM_THREADS unset"}
    out.write_text(json.dumps({"header": header, "rows": rows}, indent=1))
    print(f"wrote {out}")
    return 1 if failed else 0


if __name__ == "__main__":
    sys.exit(main())
