"""``baku eval CHECKPOINT``: closed-loop evaluation in the checkpoint's simulated suite;
``baku eval merge PARTS... --out DIR``: the report of a sharded evaluation (``baku.eval.shard``)."""

from __future__ import annotations

import argparse
import json
import textwrap


from baku.commands.options import Parser, RawHelpFormatter


class _EvalParser(Parser):
    """``baku eval``'s parser: ``merge`` as the first word hands the rest to the merge parser, so
    ``baku eval CHECKPOINT ...`` and ``baku eval merge ...`` (with its own --help) both work."""

    merge_parser: argparse.ArgumentParser

    def parse_known_args(self, args=None, namespace=None):
        if args and args[0] == "merge":
            return self.merge_parser.parse_known_args(args[1:], namespace)
        return super().parse_known_args(args, namespace)


SCORING = """how each suite is scored (episode k of a task starts from evaluation seed 1e9 + k):
  metaworld  success rate; --success any (default): success at any step, the episode ends
             there (Meta-World's own rule); --success last: success at the final step of the
             full horizon (125 or 175 steps, the authors' eval script), reported with 'any'
             from the same episodes. 10 episodes per task, as the paper.
  libero     success rate: the task's BDDL goal reached at any step. 50 episodes per task,
             one from each of the task's 50 fixed initial states (seed mod 50); 10 (the
             paper's count) cover states 0-9.
  dmc        normalized return = episode return / 1000 (dm_control's 1000 env steps, 500
             policy steps; no success flag), with a 95% t interval. 10 episodes per task.
"""


def add_parser(sub) -> None:
    from baku.suites.metaworld_tasks import START_PROTOCOLS

    from baku.commands.options import add_workers

    p = sub.add_parser("eval", help="evaluate a checkpoint in its simulated suite (Meta-World, LIBERO, DMC)",
                       description=textwrap.fill(
                           "Evaluate a checkpoint (run folder, checkpoint folder or model.safetensors) in the suite "
                           "it was trained on (metaworld, libero or dmc); writes a report folder. 'baku eval merge "
                           "PARTS... --out DIR' merges the parts of a sharded evaluation (--shard K/N) into one "
                           "report (see docs/evaluation.md).", 78),
                       epilog=SCORING, formatter_class=RawHelpFormatter)
    p.__class__ = _EvalParser
    p.add_argument("checkpoint", help="run folder (runs/latest: the newest run), checkpoint folder or "
                                      "model.safetensors")
    p.add_argument("--episodes", type=int, default=None,
                   help="episodes per task (default: the suite's protocol, Meta-World 10 as the paper, LIBERO 50: "
                        "one per fixed initial state, DMC 10)")
    p.add_argument("--tasks", default=None,
                   help="task set or comma-separated tasks (default: every task the checkpoint was trained on)")
    p.add_argument("--out", default=None, help="report folder (default: <checkpoint>/eval; shards: "
                                               "<checkpoint>/eval-shards)")
    add_workers(p, what="LIBERO holds one env per process")
    p.add_argument("--envs", type=int, default=0, help="parallel envs in all (default: min(episodes, 10); LIBERO: "
                                                       "one per worker)")
    p.add_argument("--videos", type=int, default=2, help="episodes per task saved as MP4 (state policies: "
                                                         "only these episodes render)")
    p.add_argument("--video-size", type=int, default=128, help="a state policy's video frames, pixels per side")
    p.add_argument("--horizon", type=int, default=0, help="episode length for every task (default: per task, "
                                                          "Meta-World 125 or 175, LIBERO 220 to 520, DMC 500)")
    p.add_argument("--success", choices=["any", "last"], default="any",
                   help="any: success at any step ends the episode as a success (default, Meta-World's own "
                        "rule); last: success at the final step of the full horizon (the authors' eval script). "
                        "last runs every episode to its horizon (more env steps and time: see docs/metaworld.md) "
                        "and reports both rules from the same episodes")
    p.add_argument("--seed-offset", type=int, default=0, help="start at evaluation seed 1e9 + OFFSET")
    p.add_argument("--starts", choices=START_PROTOCOLS, default=None,
                   help="Meta-World start states (default: those the checkpoint's dataset was collected with): "
                        "random = fresh object/goal positions per seed, benchmark = Meta-World's 50 fixed "
                        "variations per task")
    p.add_argument("--render", default=None, metavar="SETTING",
                   help="render setting (default: the one the checkpoint's dataset was rendered with; Meta-World "
                        "fast/default/lowpoly, LIBERO benchmark/fast/lowpoly); another one is refused unless "
                        "--render-mismatch")
    p.add_argument("--render-mismatch", action="store_true",
                   help="render with --render although the dataset was rendered otherwise")
    p.add_argument("--shard", default=None, metavar="K/N",
                   help="run shard K of N (0-based: 0/4 .. 3/4) of the (task, episode) pairs and write "
                        "OUT/shard-K-of-N.json; 'baku eval merge OUT' makes the report (docs/evaluation.md)")
    p.add_argument("--exact", action=argparse.BooleanOptionalAction, default=None,
                   help="per-env inference, so each episode's numbers do not depend on the batch it shared "
                        "(default: on for --shard and LIBERO, off for unsharded Meta-World: batched is faster)")
    p.add_argument("--ensemble", choices=["exp", "open_loop", "first"], default=None,
                   help="override the checkpoint's temporal-ensembling mode")
    p.add_argument("--dataset", default=None, metavar="PATH",
                   help="goal-conditioned checkpoints (model.prompt=goal|intermediate_goal): the dataset to take "
                        "goal images from (default: the one recorded in the checkpoint; use this if it moved)")
    p.add_argument("--threads", type=int, default=0, help="torch threads for inference (default: automatic)")
    p.add_argument("--json", action="store_true", help="print the results as JSON")
    p.add_argument("--no-progress", action="store_true", help="print no progress bar")
    from baku.export.runtime import add_runtime_args
    add_runtime_args(p)
    p.set_defaults(func=run)

    m = Parser(prog="baku eval merge",
                                description="Merge the parts of a sharded evaluation (baku eval CKPT --shard K/N) "
                                            "into the report an unsharded run writes. Checks that every part comes "
                                            "from the same checkpoint (weights hash) and settings and that every "
                                            "(task, episode) pair is in exactly one part.")
    m.add_argument("parts", nargs="+", metavar="PART",
                   help="shard-K-of-N.json files, folders holding them, or glob patterns")
    m.add_argument("--out", default=None,
                   help="report folder (default: the folder of the parts, when they are all in one)")
    m.add_argument("--json", action="store_true", help="print the results as JSON")
    m.set_defaults(func=run_merge, command="eval merge")
    p.merge_parser = m


def _print(results: dict, files: dict, out, as_json: bool) -> None:
    from pathlib import Path

    if as_json:
        print(json.dumps({k: v for k, v in results.items() if k != "tasks"} | {
            "tasks": {t: {k: r[k] for k in ("successes", "episodes", "rate", "ci95", "by_rule")}
                      for t, r in results["tasks"].items()}}, indent=1, default=str))
    else:
        print(Path(files["markdown"]).read_text())
        print(f"report: {out}")


def run(args: argparse.Namespace) -> int:
    from pathlib import Path

    from baku.cli import UserError
    from baku.eval.report import write_report
    from baku.eval.runner import EvalConfig, evaluate_policy
    from baku.eval.shard import parse_shard, write_part
    from baku.suites.base import SuiteError
    from baku.suites.render import RenderBackendError
    from baku.train.checkpoint import resolve

    try:
        shard = parse_shard(args.shard)
    except SuiteError as e:
        raise UserError(str(e)) from None
    ck = resolve(args.checkpoint)
    out = Path(args.out) if args.out else ck / ("eval-shards" if shard else "eval")
    from baku.commands.options import eval_workers

    workers = eval_workers(args.workers)  # worker processes besides this one (0: envs in this process)
    from baku.export.runtime import policy_from_args

    # ONNX Runtime threads: as the runner picks torch's (1 beside render workers)
    policy = policy_from_args(args, threads=args.threads or (1 if workers else 0))
    cfg = EvalConfig(tasks=args.tasks, episodes=args.episodes, workers=workers, envs=args.envs,
                     horizon=args.horizon, success=args.success, videos=args.videos, seed_offset=args.seed_offset,
                     video_size=args.video_size,
                     threads=args.threads, out=str(out), progress=not args.no_progress, ensemble=args.ensemble,
                     dataset=args.dataset, shard=shard, exact=args.exact, starts=args.starts,
                     render=args.render, render_mismatch=args.render_mismatch)
    try:
        results = evaluate_policy(policy, cfg)
    except (SuiteError, RenderBackendError) as e:
        raise UserError(str(e)) from None
    if shard is not None:
        part = write_part(results, out)
        done = sum(r["episodes"] for r in results["tasks"].values())
        if args.json:
            print(json.dumps({"part": part, "shard": f"{shard[0]}/{shard[1]}", "episodes": done,
                              "timing": results["timing"]}, indent=1))
        else:
            print(f"shard {shard[0]}/{shard[1]}: {done} episodes of {len(results['settings']['tasks'])} tasks -> "
                  f"{part}\nwhen every shard is done: baku eval merge {out}")
        return 0
    files = write_report(results, out)
    _print(results, files, out, args.json)
    return 0


def run_merge(args: argparse.Namespace) -> int:
    from pathlib import Path

    from baku.cli import UserError
    from baku.eval.shard import MergeError, find_parts, merge_parts

    try:
        out = args.out
        if out is None:
            folders = {f.parent.resolve() for f in find_parts(args.parts)}
            if len(folders) != 1:
                raise MergeError(f"the parts are in {len(folders)} folders; say where the report goes with --out DIR")
            out = folders.pop()
        results = merge_parts(args.parts, out)
    except MergeError as e:
        raise UserError(str(e)) from None
    _print(results, results["report"], Path(out), args.json)
    return 0
