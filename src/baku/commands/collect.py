"""``baku collect SUITE``: record scripted-expert demonstrations into a dataset store."""

from __future__ import annotations

import argparse


def add_parser(sub) -> None:
    from baku.suites.metaworld_tasks import START_PROTOCOLS
    from baku.suites.render import RENDER_SETTINGS

    p = sub.add_parser("collect", help="record scripted-expert demonstrations (Meta-World) into a dataset",
                       description="Record scripted-expert demonstrations into a baku dataset. Resumable: re-run "
                                   "the same command after an interruption to continue.")
    p.add_argument("suite", choices=["metaworld", "dmc"],
                   help="simulated suite (dmc: from RL experts trained by `baku experts dmc`, state only)")
    p.add_argument("--tasks", default="paper",
                   help="task set (paper = the 36 tasks of the paper's table, mt10, mt50, easy) or a comma-separated "
                        "list, e.g. drawer-open,button-press-topdown (default: paper)")
    p.add_argument("--demos", type=int, default=None,
                   help="successful demonstrations per task (default: the paper's, Meta-World 35, DMC 500)")
    p.add_argument("--experts", default="experts/dmc", help="dmc: the folder of `baku experts dmc --out`")
    p.add_argument("--image-size", type=int, default=84, help="square image size in pixels (paper: 84)")
    p.add_argument("--out", required=True, help="dataset folder to write (built in OUT.partial until complete)")
    p.add_argument("--workers", type=int, default=1,
                   help="worker processes, each with its own renderer (1 = in this process; on 2 cores more rarely "
                        "helps)")
    p.add_argument("--render", choices=list(RENDER_SETTINGS), default="fast",
                   help="fast: shadows, reflections and MSAA off (~10x faster on CPU); lowpoly: fast with meshes "
                        "drawn at about a tenth of their triangles (~2x faster again on Meta-World, physics "
                        "untouched); default: MuJoCo's visuals. Evaluation uses the same setting as the dataset")
    p.add_argument("--camera", default=None, help="override the per-task camera (corner/corner3) for every task")
    p.add_argument("--tail", type=int, default=None,
                   help="steps recorded after the first success (default: the suite's, Meta-World 25, DMC 5; a "
                        "dataset being resumed keeps its own)")
    p.add_argument("--after-success", choices=["expert", "hold"], default=None,
                   help="what the --tail steps record: the expert's actions, or the suite's hold action (Meta-World: "
                        "the hand kept still, gripper unchanged; several scripted experts push on past the goal "
                        "and lose the success by the horizon, docs/metaworld.md). Default: the suite's (Meta-World "
                        "hold, DMC expert); a dataset being resumed keeps its own")
    p.add_argument("--starts", choices=START_PROTOCOLS, default=None,
                   help="Meta-World start states: random = fresh object/goal positions per seed (default); benchmark "
                        "= Meta-World's MT protocol, 50 fixed variations per task, one drawn per seed (as the "
                        "authors' env). Evaluation of the dataset's policies uses the same")
    p.add_argument("--no-images", action="store_true", help="state-only dataset (no rendering; for state policies)")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from baku.cli import UserError
    from baku.suites.base import SuiteError
    from baku.suites.collect import CollectConfig, collect
    from baku.suites.render import RenderBackendError

    dmc = args.suite == "dmc"  # state only unless asked otherwise: DMC policies run on states
    cfg = CollectConfig(suite=args.suite, tasks=args.tasks, demos=args.demos or (500 if dmc else 35),
                        image_size=args.image_size, out=args.out, workers=args.workers, render=args.render,
                        camera=args.camera, tail=args.tail, after_success=args.after_success,
                        images=not (args.no_images or dmc),
                        experts=args.experts if dmc else "", starts=args.starts)
    try:
        summary = collect(cfg, progress=not args.no_progress)
    except (SuiteError, RenderBackendError) as e:
        raise UserError(str(e)) from None
    except KeyboardInterrupt:
        print(f"baku collect: interrupted; every finished episode is kept in {args.out}.partial. Re-run the same "
              "command to resume.")
        return 130
    print(format_summary(summary))
    return 0 if not summary["short"] else 1


def format_summary(summary: dict) -> str:
    lines = [f"dataset: {summary['path']} ({summary['episodes']} episodes)",
             # recorded (policy) steps: DMC's action repeat makes each one two simulator steps
             f"this run: {summary['frames']} recorded steps in {summary['wall_s']:.0f} s "
             f"({summary['steps_per_s']:.0f} steps/s"
             f"{', incl. rendering' if summary.get('images', True) else ', no rendering'})",
             ]
    scored = summary["expert"] and all("mean_return" in s for s in summary["expert"].values())
    if scored:  # return-scored suites (DMC) keep every episode: a success rate would read 100%
        lines.append("expert return per task (episodes recorded, mean return, normalized = return / 1000):")
        for task, s in summary["expert"].items():
            lines.append(f"  {task:32s} {s['successes']:4d} episodes  mean return {s['mean_return']:7.1f}  "
                         f"({s['mean_return'] / 1000:.3f})")
    else:
        lines.append("expert success per task (kept / attempts):")
        for task, s in summary["expert"].items():
            rate = "n/a" if s["success_rate"] is None else f"{100 * s['success_rate']:.0f}%"
            lines.append(f"  {task:32s} {s['successes']:4d} / {s['attempts']:<4d} {rate}")
    if summary["short"]:
        lines.append("WARNING: gave up before reaching --demos for: " + ", ".join(summary["short"]))
    return "\n".join(lines)
