"""The scripted experts under both success rules, as they act and holding still after their first success.

The paper's rule (the authors' ``eval.py``) reads Meta-World's ``info["success"]`` at the last step of the
horizon, not at any step. A policy trained to imitate an expert cannot be expected to keep a success the
expert itself loses: this measures that ceiling per task, on the evaluation seeds a policy meets
(``eval_seed(k)``, the same starts as ``baku eval``), in three columns:

- ``any``: the expert succeeded at some step of the horizon (the rule collection keeps demonstrations by);
- ``last``: the expert, acting to the horizon, is still successful at its last step;
- ``hold last``: the same with the hand held still from the first success on (``hold_action``, what
  ``baku collect --after-success hold`` records in the tail).

State only (no rendering), so it runs in ~2 min for the 36 paper tasks on one core::

    MUJOCO_GL=egl python benchmarks/expert_last_step.py --tasks paper --episodes 10 --out benchmarks/results/expert-last-step
"""

from __future__ import annotations

import argparse
import json
import shlex
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
from machine import load_info, machine_info, quiet_label  # noqa: E402

# This folder would shadow the ``metaworld`` package (see benchmarks/metaworld.py).
sys.path[:] = [p for p in sys.path if Path(p or ".").resolve() != Path(__file__).resolve().parent]


def rollout(env, seed: int, horizon: int, hold: bool) -> tuple[bool, bool, int]:
    """(succeeded at any step, successful at the last step, first success step or -1)."""
    from baku.suites.collect import expert_steps

    first, ok = -1, False
    for t, _, _, ok, _ in expert_steps(env, seed, horizon, hold=hold):
        if ok and first < 0:
            first = t
    return first >= 0, bool(ok), first


def main(argv: list[str] | None = None) -> int:
    from baku.suites.base import eval_seed
    from baku.suites.metaworld import MetaWorldSuite

    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--tasks", default="paper", help="a task set (paper, mt10, mt50) or comma-separated names")
    ap.add_argument("--episodes", type=int, default=10, help="evaluation seeds per task")
    ap.add_argument("--out", default="benchmarks/results/expert-last-step")
    a = ap.parse_args(argv)
    if a.episodes < 1:
        ap.error("--episodes must be >= 1")
    suite = MetaWorldSuite()
    tasks = suite.resolve_tasks(a.tasks)
    before = load_info()
    header = {"command": " ".join(shlex.quote(x) for x in [sys.executable, *sys.argv]),
              "machine": machine_info(), "started": time.strftime("%Y-%m-%d %H:%M:%S %Z")}
    rows, t0 = {}, time.perf_counter()
    print(f"{'task':30s} {'any':>4s} {'last':>5s} {'hold last':>10s}", flush=True)
    for name in tasks:
        env = suite.make_env(name, images=False)
        horizon = suite.task(name).horizon
        try:
            acted = [rollout(env, eval_seed(k), horizon, hold=False) for k in range(a.episodes)]
            held = [rollout(env, eval_seed(k), horizon, hold=True) for k in range(a.episodes)]
        finally:
            env.close()
        rows[name] = {"horizon": horizon, "any": sum(x[0] for x in acted), "last": sum(x[1] for x in acted),
                      "hold_last": sum(x[1] for x in held), "first_success": [x[2] for x in acted]}
        r = rows[name]
        print(f"{name:30s} {r['any']:4d} {r['last']:5d} {r['hold_last']:10d}", flush=True)
    n = a.episodes * len(tasks)
    total = {k: sum(r[k] for r in rows.values()) for k in ("any", "last", "hold_last")}
    print(f"{'all, of ' + str(n):30s} {total['any']:4d} {total['last']:5d} {total['hold_last']:10d}")
    load = quiet_label(before, load_info(), own_threads=1)
    out = Path(a.out)
    out.mkdir(parents=True, exist_ok=True)
    res = {**header, "tasks": tasks, "episodes": a.episodes, "seeds": "eval_seed(0 .. episodes-1) per task",
           "wall_s": time.perf_counter() - t0, "results": rows, "total": total,
           "rates": {k: v / n for k, v in total.items()}, "load": load}
    path = out / f"expert-last-step-{a.tasks.replace(',', '+')}.json"
    path.write_text(json.dumps(res, indent=1))
    print(f"wrote {path} ({load['label']})")
    return 0


if __name__ == "__main__":
    sys.exit(main())
