"""How often baku's scripted LIBERO expert solves each task, without rendering (physics only).

    python benchmarks/libero_experts.py --tasks libero_spatial,libero_object,libero_goal --attempts 50 \
        --out benchmarks/results/libero-experts

Each attempt starts, as ``baku collect libero`` does, from a fresh placement sampled from the task's BDDL
regions with demonstration seed k (``baku.suites.libero_demos.sample_start``: never one of the benchmark's
50 evaluation states), runs the expert until the task's goal holds or the suite's evaluation horizon ends,
and records success, length and, for a failure, the expert's own reason and its decision log. Collection
ends a kept demo 11 steps after its first success (``libero_demos``); a success here is the first success
within the horizon, the condition collection needs.

Prints a per-task table (success over attempts with a Wilson 95% interval, mean length of the successes) and
writes ``experts.json`` with the exact command, machine and load, and ``experts.md``.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from pathlib import Path

import numpy as np

_HERE = Path(__file__).resolve().parent
sys.path[:] = [p for p in sys.path if Path(p or ".").resolve() != _HERE]  # benchmarks/libero.py would shadow libero


def _machine():
    import importlib.util

    spec = importlib.util.spec_from_file_location("baku_bench_machine", _HERE / "machine.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def attempt(env, expert, seed: int, horizon: int) -> dict:
    """One attempt from demonstration seed ``seed``: success, steps, and why it failed."""
    from baku.suites.base import demo_seed
    from baku.suites.libero_demos import sample_start

    sample_start(env, demo_seed(seed))
    expert.reset()
    inner = env._env
    for t in range(horizon):
        inner.step(expert.act())
        if inner.env._check_success():
            return {"seed": seed, "success": True, "steps": t + 1}
        if expert.failure:
            break
    return {"seed": seed, "success": False, "steps": t + 1,
            "reason": expert.failure or f"goal not reached within the horizon ({horizon} steps)",
            "log": expert.log[-8:]}


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0],
                                formatter_class=argparse.ArgumentDefaultsHelpFormatter)
    p.add_argument("--tasks", default="libero_spatial,libero_object,libero_goal",
                   help="LIBERO task sets, task names or SUITE:INDEX, comma-separated")
    p.add_argument("--attempts", type=int, default=50, help="attempts per task (demonstration seeds 0..N-1)")
    p.add_argument("--out", default="benchmarks/results/libero-experts", help="folder for experts.json / .md")
    args = p.parse_args(argv)
    os.environ.setdefault("MUJOCO_GL", "egl")
    m = _machine()
    from baku.eval.stats import wilson
    from baku.experts.libero_planner import LiberoExpert, plan_support
    from baku.suites import get_suite

    suite = get_suite("libero")
    tasks = suite.resolve_tasks(args.tasks)
    before = m.load_info()
    rows, t_start = {}, time.perf_counter()
    for i, name in enumerate(tasks):
        info = suite.task(name)
        why = plan_support(name)
        if why:
            rows[name] = {"suite": suite.suite_of(name), "unsupported": why, "attempts": []}
            print(f"[{i + 1}/{len(tasks)}] {name}: not supported ({why})", flush=True)
            continue
        env = suite.make_env(name, images=False)
        expert = LiberoExpert(env)
        t0 = time.perf_counter()
        runs = [attempt(env, expert, k, info.horizon) for k in range(args.attempts)]
        env.close()
        ok = [r for r in runs if r["success"]]
        rows[name] = {"suite": suite.suite_of(name), "horizon": info.horizon, "attempts": runs,
                      "successes": len(ok), "rate": len(ok) / len(runs), "wilson": wilson(len(ok), len(runs)),
                      "mean_steps": float(np.mean([r["steps"] for r in ok])) if ok else None,
                      "seconds": time.perf_counter() - t0}
        print(f"[{i + 1}/{len(tasks)}] {name[:60]:60s} {len(ok):3d}/{len(runs)}  "
              f"{time.perf_counter() - t0:5.0f} s", flush=True)
    after = m.load_info()
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    record = {"command": " ".join(["python", *sys.argv]), "machine": m.machine_info(),
              "load": m.quiet_label(before, after, own_threads=1), "attempts_per_task": args.attempts,
              "wall_s": time.perf_counter() - t_start, "tasks": rows}
    (out / "experts.json").write_text(json.dumps(record, indent=1, default=str))
    lines = [f"LIBERO scripted expert, {args.attempts} attempts per task from fresh placements "
             f"({record['machine'].get('cpu', '?')}, {record['load']['label']})", "",
             "| suite | task | success | 95% interval | mean steps (successes) | horizon |", "|---|---|---|---|---|---|"]
    for name, r in rows.items():
        if "unsupported" in r:
            lines.append(f"| {r['suite']} | {name} | not supported: {r['unsupported']} | | | |")
            continue
        lo, hi = r["wilson"]
        steps = f"{r['mean_steps']:.0f}" if r["mean_steps"] else "-"
        lines.append(f"| {r['suite']} | {name} | {r['successes']}/{len(r['attempts'])} | {lo:.2f}-{hi:.2f} | "
                     f"{steps} | {r['horizon']} |")
    (out / "experts.md").write_text("\n".join(lines) + "\n")
    print("\n".join(lines))
    return 0


if __name__ == "__main__":
    sys.exit(main())
