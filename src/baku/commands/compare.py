"""``baku compare PRESET data.path=D [key=value ...]``: BAKU, RT-1 and MT-ACT on one dataset (the paper's Table 1)."""

from __future__ import annotations

from pathlib import Path


def add_parser(sub) -> None:
    from baku.commands.options import add_workers

    p = sub.add_parser("compare", help="train and evaluate BAKU, RT-1 and MT-ACT on one dataset (paper Table 1)",
                       description="Every method trains with the preset, the overrides, the same steps, batch and "
                       "seed, and is evaluated on the same seeds; each baseline adds the authors' settings "
                       "(docs/baselines.md). Writes compare.md / compare.json; re-running resumes.")
    p.add_argument("preset", help="the suite's preset, e.g. metaworld or libero")
    p.add_argument("overrides", nargs="*", help="section.key=value overrides applied to every method")
    p.add_argument("--set", action="append", default=[], metavar="ARCH:KEY=VALUE",
                   help="an override for one method only (baku, rt1 or mtact), e.g. --set mtact:train.lr=1e-4")
    p.add_argument("--out", default="", help="output folder (default runs/compare-<preset>-<time>)")
    p.add_argument("--episodes", type=int, default=10, help="evaluation episodes per task")
    p.add_argument("--tasks", default=None, help="evaluate on these tasks (default: the training tasks)")
    add_workers(p, what="for the evaluations")
    p.add_argument("--success", choices=["any", "last"], default="any", help="evaluation success rule")
    p.add_argument("--no-eval", action="store_true", help="train only (for suites without a simulator here)")
    p.set_defaults(func=run)


def parse_sets(items: list[str]) -> dict[str, list[str]]:
    from baku.cli import UserError
    from baku.models.arch import ARCHS

    out: dict[str, list[str]] = {}
    for item in items:
        arch, sep, kv = item.partition(":")
        if not sep or arch not in ARCHS or "=" not in kv:
            raise UserError(f"--set {item!r}: expected ARCH:section.key=value with ARCH one of {list(ARCHS)}")
        out.setdefault(arch, []).append(kv)
    return out


def run(args) -> int:
    import time

    from baku.compare import markdown, run_compare
    from baku.config import apply_overrides, preset

    extra = parse_sets(args.set)
    base = apply_overrides(preset(args.preset), list(args.overrides))
    out = Path(args.out or f"runs/compare-{args.preset}-{time.strftime('%Y%m%d-%H%M%S')}")
    from baku.commands.options import eval_workers

    eval_kw = None if args.no_eval else {"tasks": args.tasks, "episodes": args.episodes, "workers": eval_workers(args.workers, "compare"),
                                          "videos": 0, "success": args.success}
    res = run_compare(base, out, eval_kw, extra)
    print(markdown(res))
    print(f"table: {out / 'compare.md'}")
    return 0
