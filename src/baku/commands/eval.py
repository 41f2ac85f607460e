"""``baku eval CHECKPOINT``: closed-loop evaluation in the checkpoint's simulated suite."""

from __future__ import annotations

import argparse
import json


def add_parser(sub) -> None:
    p = sub.add_parser("eval", help="evaluate a checkpoint in its simulated suite (Meta-World)",
                       description="Evaluate a checkpoint (run folder, checkpoint folder or model.safetensors) in "
                                   "the suite it was trained on; writes a report folder.")
    p.add_argument("checkpoint")
    p.add_argument("--episodes", type=int, default=10, help="episodes per task (default 10, as the paper)")
    p.add_argument("--tasks", default=None,
                   help="task set or comma-separated tasks (default: every task the checkpoint was trained on)")
    p.add_argument("--out", default=None, help="report folder (default: <checkpoint>/eval)")
    p.add_argument("--workers", type=int, default=1, help="env worker processes, each with its own renderer "
                                                           "(0 = in this process)")
    p.add_argument("--envs", type=int, default=0, help="parallel envs in all (default: min(episodes, 10))")
    p.add_argument("--videos", type=int, default=2, help="episodes per task saved as MP4")
    p.add_argument("--horizon", type=int, default=0, help="episode length for every task (default: per task, "
                                                          "125 or 175)")
    p.add_argument("--success", choices=["any", "last"], default="any",
                   help="any: success at any step ends the episode as a success (default, Meta-World's own "
                        "rule); last: success at the final step of the full horizon (the authors' eval script). "
                        "last runs every episode to its horizon (more env steps and time: see docs/metaworld.md) "
                        "and reports both rules from the same episodes")
    p.add_argument("--seed-offset", type=int, default=0, help="start at evaluation seed 1e9 + OFFSET")
    p.add_argument("--ensemble", choices=["exp", "open_loop", "first"], default=None,
                   help="override the checkpoint's temporal-ensembling mode")
    p.add_argument("--dataset", default=None, metavar="PATH",
                   help="goal-conditioned checkpoints (model.prompt=goal|intermediate_goal): the dataset to take "
                        "goal images from (default: the one recorded in the checkpoint; use this if it moved)")
    p.add_argument("--threads", type=int, default=0, help="torch threads for inference (default: automatic)")
    p.add_argument("--json", action="store_true", help="print the results as JSON")
    p.add_argument("--no-progress", action="store_true")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from pathlib import Path

    from baku.cli import UserError
    from baku.eval.report import write_report
    from baku.eval.runner import EvalConfig, evaluate_policy
    from baku.policy import Policy
    from baku.suites.base import SuiteError
    from baku.suites.render import RenderBackendError
    from baku.train.checkpoint import resolve

    ck = resolve(args.checkpoint)
    out = Path(args.out) if args.out else ck / "eval"
    policy = Policy.from_checkpoint(ck)
    cfg = EvalConfig(tasks=args.tasks, episodes=args.episodes, workers=args.workers, envs=args.envs,
                     horizon=args.horizon, success=args.success, videos=args.videos, seed_offset=args.seed_offset,
                     threads=args.threads, out=str(out), progress=not args.no_progress, ensemble=args.ensemble,
                     dataset=args.dataset)
    try:
        results = evaluate_policy(policy, cfg)
    except (SuiteError, RenderBackendError) as e:
        raise UserError(str(e)) from None
    files = write_report(results, out)
    if args.json:
        print(json.dumps({k: v for k, v in results.items() if k != "tasks"} | {
            "tasks": {t: {k: r[k] for k in ("successes", "episodes", "rate", "ci95", "by_rule")}
                      for t, r in results["tasks"].items()}}, indent=1))
    else:
        print(Path(files["markdown"]).read_text())
        print(f"report: {out}")
    return 0
