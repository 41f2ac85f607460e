"""Meta-World multi-task benchmark: the paper's protocol, and CPU-budget variants that run here.

Variants (``--variant``):

- ``paper``: the paper's protocol as far as it can be reproduced: the 36 task names of its
  appendix table (v3 ids), 35 demonstrations per task (here from Meta-World's scripted
  experts, not the paper's RL experts), 84x84 pixels from the per-task corner camera,
  batch 64, ``--steps`` (the paper: 600k; a GPU job), 10 evaluation episodes per task.
- ``cpu-state``: every paper task, 35 demos, **state** observations (the 39-d Meta-World
  state instead of pixels; no rendering), ``--steps`` (default 20k).
- ``cpu-pixels``: pixels on a subset (default: MT10), ``--steps`` sized for a CPU budget
  (default 15k: measured 73 min of training + 3 min of evaluation with ``--workers 2`` on our
  2-core machine, 0.71 mean success).

Prints per-task and mean success with 95% Wilson intervals and the training time, and
writes everything to ``--out``/<variant>.json. Datasets are collected once under
``--work`` and reused; runs resume.

    python benchmarks/metaworld.py --variant cpu-state --steps 20000 --out benchmarks/results
"""

from __future__ import annotations

import argparse
import json
import os
import shlex
import sys
import time
from pathlib import Path

# Run as ``python benchmarks/metaworld.py``, this folder is sys.path[0] and this file would
# shadow the ``metaworld`` package: import the shared machine record first, then drop the folder.
sys.path.insert(0, str(Path(__file__).resolve().parent))
from machine import load_info, machine_info, quiet_label  # noqa: E402

sys.path[:] = [p for p in sys.path if Path(p or ".").resolve() != Path(__file__).resolve().parent]

VARIANTS = {
    "paper": {"tasks": "paper", "obs": "pixels", "steps": 600_000},
    "cpu-state": {"tasks": "paper", "obs": "state", "steps": 20_000},
    "cpu-pixels": {"tasks": "mt10", "obs": "pixels", "steps": 15_000},
}


def main(argv: list[str] | None = None) -> int:
    from baku.suites.metaworld_tasks import START_PROTOCOLS

    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--variant", choices=sorted(VARIANTS), default="cpu-state")
    ap.add_argument("--tasks", default=None, help="override the variant's task set")
    ap.add_argument("--steps", type=int, default=None, help="training steps (default per variant)")
    ap.add_argument("--demos", type=int, default=35)
    ap.add_argument("--batch-size", type=int, default=64)
    ap.add_argument("--episodes", type=int, default=10)
    ap.add_argument("--workers", type=int, default=1, help="collection/evaluation worker processes")
    ap.add_argument("--success", choices=["any", "last"], default="any",
                    help="success rule; 'last' runs every episode to its horizon and reports both rules")
    ap.add_argument("--work", default="benchmarks/.work/metaworld", help="datasets and runs")
    ap.add_argument("--out", default="benchmarks/results")
    ap.add_argument("--name", default=None,
                    help="result file benchmarks/results/metaworld-<name>.json (default: the variant)")
    ap.add_argument("--minutes", type=float, default=0.0,
                    help="training-clock budget (train.time_limit_min): training stops there, --steps is the cap")
    ap.add_argument("--starts", choices=START_PROTOCOLS, default="random",
                    help="Meta-World start states (baku.suites.metaworld): random, or benchmark = Meta-World's MT "
                         "protocol (50 fixed variations per task, as the authors' env)")
    ap.add_argument("--tail", type=int, default=None,
                    help="steps recorded after the expert's first success (baku collect --tail; default: the "
                         "suite's, 25; 1000 = to the horizon). Results from before 2026-12-24 without --tail ran "
                         "5 of the expert's: their JSON records tail and after_success")
    ap.add_argument("--after-success", choices=["expert", "hold"], default=None,
                    help="what the --tail steps record (baku collect --after-success; default: the suite's, hold)")
    ap.add_argument("--render", default="fast", choices=["fast", "default", "lowpoly"],
                    help="render setting of collection, hence of evaluation (baku.suites.render: fast, lowpoly, ...)")
    ap.add_argument("overrides", nargs="*", help="extra training overrides (section.key=value)")
    a = ap.parse_args(argv)

    from baku.config import apply_overrides, preset
    from baku.data.store import EpisodeStore
    from baku.eval.runner import EvalConfig, evaluate_policy
    from baku.policy import Policy
    from baku.suites.collect import CollectConfig, collect
    from baku.suites.metaworld import seen_starts
    from baku.train.checkpoint import trained_steps
    from baku.train.logger import last_logged
    from baku.train.loop import train

    v = VARIANTS[a.variant]
    from baku.suites import get_suite

    suite = get_suite("metaworld")
    a.tail = suite.collect_tail if a.tail is None else a.tail
    a.after_success = a.after_success or suite.collect_after_success
    tasks, steps, obs = a.tasks or v["tasks"], a.steps or v["steps"], v["obs"]
    work = Path(a.work)
    before = load_info()
    header = {"command": " ".join(shlex.quote(x) for x in [sys.executable, *sys.argv]), "variant": a.variant,
              "machine": machine_info(), "started": time.strftime("%Y-%m-%d %H:%M:%S %Z")}
    print(f"# {header['command']}\n# {header['machine']}", flush=True)
    suffix = ("" if a.starts == "random" else f"-{a.starts}") + ("" if a.tail == 5 else f"-tail{a.tail}") + \
        ("" if a.after_success == "expert" else f"-{a.after_success}") + \
        ("" if a.render == "fast" else f"-{a.render}")
    data = work / f"data-{tasks.replace(',', '+')}-{a.demos}-{obs}{suffix}"
    t0 = time.perf_counter()
    col = collect(CollectConfig(tasks=tasks, demos=a.demos, image_size=84, out=str(data), workers=a.workers,
                                images=obs == "pixels", starts=a.starts, tail=a.tail, render=a.render,
                                after_success=a.after_success))
    t_collect = time.perf_counter() - t0
    run_name = f"{a.variant}-{tasks.replace(',', '+')}-{steps}{suffix}"
    over = [f"data.path={data}", f"train.steps={steps}", f"train.batch_size={a.batch_size}",
            f"train.out_dir={work / 'runs'}", f"train.run_name={run_name}", f"train.save_every={max(1000, steps // 5)}"]
    if obs == "state":
        over += ["data.obs=state"]
    if a.minutes:
        over += [f"train.time_limit_min={a.minutes:g}"]
    cfg = apply_overrides(preset("metaworld"), over + list(a.overrides))
    run_dir = work / "runs" / run_name
    done = trained_steps(run_dir)
    t0 = time.perf_counter()
    if done < steps:
        train(cfg, resume=str(run_dir) if done else None)
    t_train = time.perf_counter() - t0
    reached, clock_s = trained_steps(run_dir), float(last_logged(run_dir / "log.jsonl", "train_s"))
    policy = Policy.from_checkpoint(run_dir)
    res = evaluate_policy(policy, EvalConfig(episodes=a.episodes, workers=a.workers, videos=0, success=a.success))
    out = {**header, "tasks": list(res["tasks"]), "demos_per_task": a.demos, "observation": obs, "steps": reached,
           "steps_requested": steps, "time_limit_min": a.minutes, "starts": a.starts, "tail": a.tail, "after_success": a.after_success, "render": a.render,
           "seen_starts": seen_starts(EpisodeStore(data).episodes, res),
           "batch_size": a.batch_size, "collect_s": t_collect, "train_s": t_train,
           "train_clock_s": clock_s, "eval_s": res["timing"]["wall_s"],
           "expert_success": {t: s["success_rate"] for t, s in col["expert"].items()},
           "results": {t: {k: r[k] for k in ("successes", "episodes", "rate", "ci95")} for t, r in res["tasks"].items()},
           "mean": res["mean"], "success_rule": a.success,
           "by_rule": {k: {"rate": r["rate"], "ci95": r["ci95"]} for k, r in res["by_rule"].items()},
           "results_by_rule": {t: {k: r["successes"] for k, r in res["tasks"][t]["by_rule"].items()}
                               for t in res["tasks"]},
           "eval_timing": res["timing"], "paper_mean": 0.79,
           # own threads: the trainer's compute threads, or the evaluation workers, whichever is more
           "load": quiet_label(before, load_info(),
                               own_threads=max(cfg.train.threads or os.cpu_count() or 1, a.workers))}
    Path(a.out).mkdir(parents=True, exist_ok=True)
    path = Path(a.out) / f"metaworld-{a.name or a.variant}.json"
    path.write_text(json.dumps(out, indent=1))
    print(table(out))
    print(f"wrote {path}")
    return 0


def table(out: dict) -> str:
    lines = [f"| task | success | 95% CI |", "|---|---|---|"]
    for t, r in out["results"].items():
        lines.append(f"| {t} | {r['successes']}/{r['episodes']} | {r['ci95'][0]:.2f}-{r['ci95'][1]:.2f} |")
    m = out["mean"]
    lines.append(f"| **mean** | **{m['rate']:.3f}** | {m['ci95'][0]:.2f}-{m['ci95'][1]:.2f} |")
    lines.append(f"\n{out['variant']}: {out['observation']}, {len(out['tasks'])} tasks, {out['demos_per_task']} demos, "
                 f"{out['steps']} steps x batch {out['batch_size']}; collect {out['collect_s']:.0f} s, train "
                 f"{out.get('train_clock_s') or out['train_s']:.0f} s, eval {out['eval_s']:.0f} s (paper, pixels, 600k steps: 0.79)")
    return "\n".join(lines)


if __name__ == "__main__":
    sys.exit(main())
