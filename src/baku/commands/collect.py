"""``baku collect SUITE``: record scripted-expert demonstrations into a dataset store."""

from __future__ import annotations

import argparse


def add_parser(sub) -> None:
    from baku.suites import suite_names
    from baku.suites.metaworld_tasks import START_PROTOCOLS
    from baku.suites.render import RENDER_SETTINGS

    p = sub.add_parser("collect", help="record scripted-expert demonstrations (Meta-World) into a dataset",
                       description="Record scripted-expert demonstrations into a baku dataset. Resumable: re-run "
                                   "the same command after an interruption to continue.")
    p.add_argument("suite", choices=suite_names(),
                   help="simulated suite (dmc: from RL experts, the ones baku ships or yours from `baku experts dmc`, state only; libero: "
                        "scripted planners, one <task>_demo.hdf5 per task in LIBERO's official layout, "
                        "docs/libero.md)")
    p.add_argument("--tasks", default=None,
                   help="task set (Meta-World: paper = the 36 tasks of the paper's table, mt10, mt50, easy; LIBERO: "
                        "libero_spatial, libero_object, libero_goal, libero_10, libero_90) or a comma-separated "
                        "list, e.g. drawer-open,button-press-topdown or libero_10:0,libero_10:3 (default: paper; "
                        "LIBERO: libero_spatial)")
    p.add_argument("--demos", type=int, default=None,
                   help="successful demonstrations per task (default: the paper's, Meta-World 35, DMC 500; "
                        "LIBERO 50, as the released files)")
    p.add_argument("--max-attempts", type=int, default=0,
                   help="attempts per task before giving up on it (default: 0 = Meta-World/DMC 3 x demos + 10, "
                        "LIBERO 2 x demos + 10)")
    p.add_argument("--action-noise", type=float, default=0.0,
                   help="std of Gaussian noise added to the actions the env executes while the expert's own action "
                        "is recorded (DART): demonstrations of how the expert recovers from small deviations; "
                        "recorded in the dataset (default: 0.0, the expert's actions as they are)")
    p.add_argument("--experts", default="shipped",
                   help="dmc: 'shipped' (the experts that come with baku, see docs/dmc.md) or the folder of "
                        "`baku experts dmc --out`")
    p.add_argument("--image-size", type=int, default=None,
                   help="square image size in pixels (default: 84, the paper's; LIBERO 128, as the released files)")
    p.add_argument("--out", required=True, help="dataset folder to write (built in OUT.partial until complete)")
    p.add_argument("--workers", type=int, default=1,
                   help="worker processes, each with its own renderer (1 = in this process; on 2 cores more rarely "
                        "helps)")
    p.add_argument("--render", default=None,
                   help="Meta-World/DMC: one of " + ", ".join(RENDER_SETTINGS) + " (default: fast). fast: shadows, "
                        "reflections and MSAA off (~10x faster on CPU); lowpoly: fast with meshes drawn at about a "
                        "tenth of their triangles (~2x faster again on Meta-World, physics untouched); default: "
                        "MuJoCo's visuals. LIBERO: benchmark (default: the released files' frames), fast (MSAA off) or "
                        "lowpoly (docs/libero.md), recorded in each file as baku_render. Evaluation uses the same "
                        "setting as the dataset")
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
    from baku.suites import get_suite

    suite = get_suite(args.suite)
    return _PIPELINES[suite.collector](args, suite)


def _tasks(args: argparse.Namespace, suite) -> str | list[str]:
    return args.tasks or suite.collect_tasks or suite.task_names()


def run_experts(args: argparse.Namespace, suite) -> int:
    """The suite env's experts (scripted, or trained RL experts for ``Suite.rl_experts``) into a baku dataset."""
    from baku.cli import UserError

    render = args.render or suite.default_render
    if render not in suite.render_settings:
        raise UserError(f"--render {args.render!r}: choose one of {', '.join(suite.render_settings)}")
    from baku.suites.collect import CollectConfig, collect

    cfg = CollectConfig(suite=args.suite, tasks=_tasks(args, suite), demos=args.demos or suite.collect_demos,
                        image_size=args.image_size or suite.collect_image_size, out=args.out, workers=args.workers,
                        render=render, max_attempts=args.max_attempts,
                        camera=args.camera, tail=args.tail, after_success=args.after_success,
                        images=suite.collect_images and not args.no_images,
                        experts=args.experts if suite.rl_experts else "", starts=args.starts,
                        action_noise=args.action_noise)
    summary = _guarded(lambda: collect(cfg, progress=not args.no_progress), f"in {args.out}.partial")
    if summary is None:
        return 130
    print(format_summary(summary))
    return 0 if not summary["short"] else 1


def _guarded(run_collection, kept_where: str) -> dict | None:
    """``run_collection()``'s summary; bad input as a UserError; None after Ctrl-C, saying how to resume."""
    from baku.cli import UserError
    from baku.suites.base import SuiteError
    from baku.suites.render import RenderBackendError

    try:
        return run_collection()
    except (SuiteError, RenderBackendError) as e:
        raise UserError(str(e)) from None
    except KeyboardInterrupt:
        print(f"baku collect: interrupted; every finished episode is kept {kept_where}. Re-run the same command "
              "to resume.")
        return None


def run_libero(args: argparse.Namespace, suite) -> int:
    """LIBERO's planners into files of LIBERO's own layout."""
    from baku.suites import libero_demos

    cfg = libero_demos.LiberoCollectConfig(
        tasks=_tasks(args, suite), demos=args.demos or suite.collect_demos, out=args.out,
        image_size=args.image_size or suite.collect_image_size, render=args.render or suite.default_render,
        workers=args.workers, max_attempts=args.max_attempts,
        expert=libero_demos.DEFAULT_EXPERT)
    summary = _guarded(lambda: libero_demos.collect_libero(cfg, progress=not args.no_progress),
                       f"under {args.out}/.collect")
    if summary is None:
        return 130
    print(f"{args.out}: expert success per task (kept / attempts, mean length), {summary['wall_s']:.0f} s this run:")
    for task, s in summary["tasks"].items():
        rate = "n/a" if s["success_rate"] is None else f"{100 * s['success_rate']:.0f}%"
        mean = "" if s["mean_length"] is None else f", {s['mean_length']:.0f} steps"
        print(f"  {task:60s} {s['successes']:4d} / {s['attempts']:<4d} {rate}{mean}  {s['status']}")
    print(f"summary: {summary['path']}")
    if summary["short"]:
        print("WARNING: not complete: " + "; ".join(summary["short"]))
    return 1 if summary["short"] else 0


_PIPELINES = {"experts": run_experts, "libero_planners": run_libero}  # by ``Suite.collector``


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
