"""LIBERO env steps with both 128 px cameras, per render setting (``baku.suites.libero_render``).

    .venv/bin/python benchmarks/libero_render.py --task libero_10:0 --steps 40 --rounds 2

One env at a time (robosuite keeps one render context per process): for each round and each setting (the order
reversed every other round, so a change of the machine's load hits the settings alike) it builds the env, resets
it twice (init states 0 and 1; the second reset is the one every later episode pays) and times ``--steps`` env
steps of a fixed smooth action sequence. Prints a table (env steps/s, ms per step p50, build and reset seconds) and
writes benchmarks/results/libero-render/<task>.json with the command, machine and load.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from machine import load_info, machine_info, quiet_label, write_result  # noqa: E402

# this folder's libero.py would shadow the libero package
sys.path[:] = [p for p in sys.path if Path(p or ".").resolve() != Path(__file__).resolve().parent]


def actions(n: int) -> np.ndarray:
    t = np.arange(n)[:, None]
    a = 0.5 * np.sin(t / 7.0 + np.arange(7)[None])
    a[:, 6] = np.where(t[:, 0] < n // 2, -1.0, 1.0)
    return a


def measure(suite, task: str, setting: str, size: int, steps: int) -> dict:
    t = time.perf_counter()
    env = suite.make_env(task, image_size=size, render=setting)
    build = time.perf_counter() - t
    try:
        resets = []
        for seed in (0, 1):
            t = time.perf_counter()
            env.reset(seed)
            resets.append(time.perf_counter() - t)
        ms, load = [], []
        for a in actions(steps):
            t = time.perf_counter()
            env.step(a)
            ms.append((time.perf_counter() - t) * 1e3)
        load.append(load_info()["load1"])
        return {"build_s": build, "first_reset_s": resets[0], "reset_s": resets[1], "step_ms": ms,
                "triangles": int(env._render.model.mesh_facenum.sum()), "load1": load[0]}
    finally:
        env.close()


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--task", default="libero_10:0")
    ap.add_argument("--settings", default="benchmark,fast,lowpoly")
    ap.add_argument("--steps", type=int, default=40)
    ap.add_argument("--rounds", type=int, default=2)
    ap.add_argument("--image-size", type=int, default=128)
    ap.add_argument("--out", default=None)
    args = ap.parse_args()
    from baku.suites import get_suite

    suite = get_suite("libero")
    task = suite.task(args.task).name
    settings = [s for s in args.settings.split(",") if s]
    before = load_info()
    runs: dict[str, list[dict]] = {s: [] for s in settings}
    for r in range(args.rounds):
        for s in (settings if r % 2 == 0 else settings[::-1]):
            runs[s].append(measure(suite, task, s, args.image_size, args.steps))
            print(f"round {r} {s:9s} step p50 {np.median(runs[s][-1]['step_ms']):6.1f} ms  "
                  f"(load {runs[s][-1]['load1']:.2f})", flush=True)
    after = load_info()
    rows = []
    for s, rs in runs.items():
        ms = [x for r in rs for x in r["step_ms"]]
        p50 = float(np.median(ms))
        rows.append({"setting": s, "step_p50_ms": round(p50, 1), "env_steps_per_s": round(1e3 / p50, 1),
                     "build_s": round(float(np.median([r["build_s"] for r in rs])), 2),
                     "first_reset_s": round(float(np.median([r["first_reset_s"] for r in rs])), 2),
                     "reset_s": round(float(np.median([r["reset_s"] for r in rs])), 2),
                     "triangles": rs[0]["triangles"], "load1_per_run": [r["load1"] for r in rs]})
    print(f"\n{'setting':9s} {'ms/step':>8s} {'steps/s':>8s} {'build s':>8s} {'reset s':>8s} {'triangles':>9s}")
    for r in rows:
        print(f"{r['setting']:9s} {r['step_p50_ms']:8.1f} {r['env_steps_per_s']:8.1f} {r['build_s']:8.2f} "
              f"{r['reset_s']:8.2f} {r['triangles']:9d}")
    cmd = (f".venv/bin/python benchmarks/libero_render.py --task {args.task} --settings {args.settings} "
           f"--steps {args.steps} --rounds {args.rounds} --image-size {args.image_size}")
    record = {"command": cmd, "machine": machine_info(), "task": task, "image_size": args.image_size,
              "timed": "LiberoEnv.step (physics + both cameras), LiberoEnv.reset (init state + 10 warm-up steps), "
                       "make_env; one process, one env at a time",
              "load": quiet_label(before, after, own_threads=1), "rows": rows}
    print(f"# {record['machine']['cpu']}: {record['load']['label']}")
    out = args.out or f"benchmarks/results/libero-render/{task[:60]}.json"
    write_result(Path(out), record, indent=1)
    return 0


if __name__ == "__main__":
    sys.exit(main())
