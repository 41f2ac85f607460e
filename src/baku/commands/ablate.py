"""``baku ablate GROUP PRESET data.path=D [key=value ...]``: rebuild a row group of the paper's ablation table."""

from __future__ import annotations

from pathlib import Path


def add_parser(sub) -> None:
    from baku.commands.options import add_workers

    from baku.ablate import GROUPS

    p = sub.add_parser("ablate", help="train and evaluate one ablation group of the paper's table",
                       description="Groups: " + ", ".join(sorted(GROUPS)) + ". Every row trains with the same "
                       "preset, overrides, budget and seed, and is evaluated on the same seeds.")
    p.add_argument("group", help="ablation group, one of: " + ", ".join(sorted(GROUPS)))
    p.add_argument("preset", help="the suite's preset, e.g. metaworld or libero")
    p.add_argument("overrides", nargs="*", help="section.key=value overrides applied to every row")
    p.add_argument("--out", default="", help="output folder (default runs/ablate-<group>-<time>)")
    p.add_argument("--episodes", type=int, default=10, help="evaluation episodes per task")
    p.add_argument("--tasks", default=None, help="evaluate on these tasks (default: the training tasks)")
    add_workers(p, what="for the evaluations")
    p.add_argument("--success", choices=["any", "last"], default="any",
                   help="evaluation success rule (see baku eval --help); last also reports any, from the same "
                        "episodes")
    p.add_argument("--no-eval", action="store_true", help="train only (for suites without a simulator here)")
    p.set_defaults(func=run)


def run(args) -> int:
    import time

    from baku.ablate import rows, run_group
    from baku.config import apply_overrides, preset

    rows(args.group)  # reject an unknown group before any work
    base = apply_overrides(preset(args.preset), list(args.overrides))
    out = Path(args.out or f"runs/ablate-{args.group}-{time.strftime('%Y%m%d-%H%M%S')}")
    from baku.commands.options import eval_workers

    eval_kw = None if args.no_eval else {"tasks": args.tasks, "episodes": args.episodes, "workers": eval_workers(args.workers, "ablate"),
                                          "videos": 0, "success": args.success}
    res = run_group(args.group, base, out, eval_kw)
    from baku.ablate import markdown

    print(markdown(res))
    print(f"table: {out / f'ablation_{args.group}.md'}")
    return 0
