"""``baku demo``: the default main job (Meta-World demos -> BAKU from pixels -> evaluation -> report)."""

from __future__ import annotations

import argparse


def add_parser(sub) -> None:
    from baku.commands.options import add_workers
    from baku.config import MIN_IMAGE_SIZE
    from baku.demo import DEFAULT_DEMOS, DEFAULT_MINUTES, DEFAULT_STEPS, DemoConfig
    from baku.suites.metaworld_tasks import START_PROTOCOLS
    from baku.suites.render import RENDER_SETTINGS

    d = DemoConfig()
    p = sub.add_parser("demo", help="end to end on Meta-World: collect, train BAKU from pixels, evaluate, report",
                       description="Collect scripted-expert Meta-World demonstrations (MT10 by default), train "
                                   "BAKU from pixels (84x84 unless --image-size) for as long as the time budget "
                                   "allows, evaluate 10 episodes per task and write a report folder. The whole "
                                   "command keeps to "
                                   f"--minutes (default {DEFAULT_MINUTES:g}): a slower CPU trains fewer steps. "
                                   "Re-running resumes. Where training runs in fp32 (a CPU without native bf16) "
                                   "it trains the paper's variant with the encoder at half width and the MLP "
                                   "trunk (model.encoder_width=32 model.trunk=mlp); model.encoder_width=64 "
                                   "model.trunk=gpt restores the paper's model.")
    p.add_argument("--out", default=d.out, help=f"output folder (default {d.out})")
    p.add_argument("--tasks", default=d.tasks, help=f"Meta-World tasks (default: {d.tasks})")
    p.add_argument("--demos", type=int, default=DEFAULT_DEMOS, help=f"demonstrations per task (default "
                                                                     f"{DEFAULT_DEMOS})")
    p.add_argument("--minutes", type=float, default=None,
                   help=f"wall-clock budget of the whole command: training gets what collection and an "
                        f"evaluation reserve leave (default {DEFAULT_MINUTES:g}; 0 = no budget, train --steps; "
                        "with --steps too, the steps are a cap)")
    p.add_argument("--steps", type=int, default=None,
                   help=f"a fixed number of training steps instead of the time budget (e.g. {DEFAULT_STEPS}; the "
                        "paper: 600000); reproducible across machines, unlike --minutes")
    p.add_argument("--batch-size", type=int, default=d.batch_size, help="training batch size")
    p.add_argument("--image-size", type=int, default=d.image_size,
                   help=f"camera image side in pixels, for collection, training and evaluation (default "
                        f"{d.image_size}, the paper's; >= {MIN_IMAGE_SIZE})")
    p.add_argument("--render", choices=list(RENDER_SETTINGS), default=d.render,
                   help=f"render setting of collection and evaluation (default {d.render}; lowpoly: meshes drawn "
                        "at about a tenth of their triangles, ~2x faster renders; see baku collect --help)")
    p.add_argument("--episodes", type=int, default=d.episodes, help="evaluation episodes per task")
    add_workers(p, default=d.workers, what="for collection and evaluation (default: 2, or 1 on a 1-core machine)")
    p.add_argument("--videos", type=int, default=d.videos, help="videos per task")
    p.add_argument("--success", choices=["any", "last"], default=d.success,
                   help="evaluation success rule (see baku eval --help); last also reports any, from the same "
                        "episodes")
    p.add_argument("--starts", choices=START_PROTOCOLS, default=d.starts,
                   help="Meta-World start states: random = fresh object/goal positions per seed; benchmark = "
                        f"Meta-World's MT protocol, 50 fixed variations per task (default: {d.starts})")
    p.add_argument("--tail", type=int, default=d.tail,
                   help=f"frames kept after the expert's first success (default {d.tail}, what the demo was "
                        "measured with; baku collect's Meta-World default is 25)")
    p.add_argument("--after-success", choices=["expert", "hold"], default=d.after_success,
                   help=f"what those frames record: the expert's own actions or the hand held still (default "
                        f"{d.after_success}; see baku collect --help)")
    p.add_argument("--no-progress", action="store_true", help="print no progress bars")
    p.add_argument("overrides", nargs="*", help="extra training config overrides (section.key=value)")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from baku.cli import UserError
    from baku.demo import DemoConfig, run_demo
    from baku.suites.render import RenderBackendError

    from baku.commands.options import processes

    minutes = args.minutes if args.minutes is not None else (0.0 if args.steps else DemoConfig.minutes)
    dc = DemoConfig(out=args.out, tasks=args.tasks, demos=args.demos, steps=args.steps or 0, minutes=minutes,
                    batch_size=args.batch_size, image_size=args.image_size, render=args.render,
                    episodes=args.episodes, workers=processes(args.workers, "demo"), videos=args.videos, success=args.success,
                    starts=args.starts, tail=args.tail, after_success=args.after_success,
                    overrides=tuple(args.overrides), progress=not args.no_progress)
    try:
        s = run_demo(dc)
    except RenderBackendError as e:  # no working GL backend: the message says how to get one
        raise UserError(str(e)) from None
    lo, hi = s["mean_ci95"]
    print()
    print(f"report: {s['report']}")
    print(f"mean success {s['mean_success']:.2f} (95% CI {lo:.2f}-{hi:.2f}, rule {s['success_rule']}) over "
          f"{len(s['tasks'])} tasks; "
          + ", ".join(f"{t.removesuffix('-v3')} {r:.1f}" for t, r in s["per_task"].items()))
    print(f"wall time {s['wall_s'] / 60:.1f} min (" + ", ".join(f"{k} {v:.0f} s" for k, v in s["timings_s"].items())
          + ")")
    return 0
