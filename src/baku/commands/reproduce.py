"""``baku reproduce SUITE``: the paper's protocol (data, training, evaluation) as one resumable command."""

from __future__ import annotations

import argparse
import textwrap

from baku.commands.options import RawHelpFormatter, add_workers

EPILOG = """what each suite runs (the paper's settings: baku.config.presets):
  metaworld  collect the 36 paper tasks x 35 demos at 84 px with --starts benchmark
             (Meta-World's 50 fixed variations per task); train 600k steps x 64;
             evaluate 10 episodes per task with --success last (the paper's rule),
             which also reports Meta-World's any-step rule from the same episodes
  libero     import the official files (--data DIR) or collect 50 demos per task
             with baku's planners; train 600k steps x 64; evaluate 50 episodes per
             task (the standard protocol) and 10 (the paper's count), each split
             into --shards parts and merged
  dmc        collect 500 demos per task from the RL experts baku ships (an expert
             is trained with `baku experts dmc` only for a task baku ships none
             for), train 2M steps x 128 on states; evaluate 10 episodes per task
             by normalized return (return / 1000)

methods (--methods, the paper's Table 1): BAKU trains from the preset SUITE,
RT-1 from rt1-SUITE and MT-ACT from mtact-SUITE (the suite's settings plus the
authors' settings of that method, docs/baselines.md), on the same dataset with
the same steps, batch and seed; each is evaluated by the same commands (the
same evaluation seeds). At the end it prints the table of every method beside
the paper's figures and writes it to OUT/table.md.

Re-running the same command skips every step whose output is complete (docs/reproduce.md).
"""


def add_parser(sub) -> None:
    from baku.reproduce import METHODS, SUITES

    p = sub.add_parser("reproduce", help="the paper's protocol for a suite: data, training, evaluation (a GPU job)",
                       description=textwrap.fill(
                           "Run the paper's protocol for one suite: data, training of BAKU, RT-1 and MT-ACT at the "
                           "paper's settings, evaluation under the paper's rule and the standard one, and the "
                           "table of the three beside the paper's Table 1. It prints the plan first: "
                           "each step's exact baku command, the data it needs, what it writes and an estimated "
                           "time on this machine (from figures measured in benchmarks/results, or 'unknown'). "
                           "Resumable: a step whose output is complete is skipped. Without a GPU it says what "
                           "the run would cost and asks for --yes.", 78),
                       epilog=EPILOG, formatter_class=RawHelpFormatter)
    p.add_argument("suite", metavar="SUITE", help="one of " + ", ".join(SUITES))
    p.add_argument("--out", default=None, metavar="DIR",
                   help="folder for the data, runs and reports (default: reproduce/SUITE)")
    add_workers(p, what="collection and evaluation (DMC: experts trained at once)")
    p.add_argument("--shards", type=int, default=None, metavar="N",
                   help="split each evaluation into N `baku eval --shard K/N` steps and a merge (each resumable, "
                        "or run on N machines; default: LIBERO 10, Meta-World and DMC 1)")
    p.add_argument("--data", default=None, metavar="DIR",
                   help="LIBERO: a folder of the official <task>_demo.hdf5 files, imported instead of collecting "
                        "demonstrations with baku's planners")
    p.add_argument("--tasks", default=None,
                   help="task set (default: the paper's: Meta-World paper, LIBERO libero_90, DMC paper)")
    p.add_argument("--methods", default=",".join(METHODS), metavar="LIST",
                   help="comma-separated methods to train and evaluate on the same data and seeds, of "
                        f"{', '.join(METHODS)} (default: %(default)s, the three of the paper's Table 1; "
                        "--methods baku for BAKU alone: adding the others later reuses its data and run)")
    p.add_argument("--dry-run", action="store_true", help="print the plan and stop")
    p.add_argument("--yes", action="store_true", help="run on a machine without a GPU (the plan says the cost)")
    p.set_defaults(func=run)


def parse_methods(text: str) -> tuple[str, ...]:
    """``--methods``: a comma-separated subset of the methods, in Table 1's order."""
    from baku.cli import UserError
    from baku.reproduce import METHODS

    names = [m.strip().lower() for m in text.split(",") if m.strip()]
    bad = [m for m in names if m not in METHODS]
    if bad or not names:
        raise UserError(f"--methods {text!r}: give a comma-separated list of {', '.join(METHODS)}")
    return tuple(m for m in METHODS if m in names)


def build(args: argparse.Namespace):
    """(settings, recipe) of the parsed arguments; bad input as a UserError."""
    from pathlib import Path

    from baku.cli import UserError
    from baku.commands.options import processes
    from baku.reproduce import SUITES
    from baku.reproduce.plan import Settings
    from baku.reproduce.recipes import DEFAULT_SHARDS, recipe

    if args.suite not in SUITES:
        raise UserError(f"unknown suite {args.suite!r}; baku reproduce knows {', '.join(SUITES)}")
    if args.data and args.suite != "libero":
        raise UserError(f"--data is LIBERO's official files; {args.suite} collects its demonstrations")
    shards = DEFAULT_SHARDS[args.suite] if args.shards is None else args.shards
    if shards < 1:
        raise UserError(f"--shards {shards}: give 1 or more")
    if args.data and not Path(args.data).is_dir():
        raise UserError(f"--data {args.data}: not a folder (the official LIBERO <task>_demo.hdf5 files)")
    st = Settings(suite=args.suite, out=Path(args.out or f"reproduce/{args.suite}"),
                  workers=processes(args.workers, "reproduce"), shards=shards, data=args.data or "",
                  tasks=args.tasks or "", methods=parse_methods(args.methods))
    return st, recipe(st)


def run(args: argparse.Namespace) -> int:
    from baku.cli import UserError
    from baku.reproduce.execute import missing_extra, no_gpu_cost, run_steps
    from baku.reproduce.figures import figures, fill, this_machine
    from baku.reproduce import table
    from baku.reproduce.plan import describe

    st, rec = build(args)
    machine = this_machine()
    fill(rec.steps, st.suite, machine, figures())
    hint = missing_extra(st.suite)
    header = [f"baku reproduce {st.suite}: the paper's protocol, {len(rec.tasks) or 'the'} tasks, into {st.out}",
              f"  data:    {rec.data}",
              f"  methods: {methods_line(st)}",
              f"  paper:   {rec.paper}",
              f"  machine: {machine.name}"]
    if hint:
        header.append(f"  missing: the {st.suite} extra; install it with: {hint}")
    print(describe(rec.steps, header), flush=True)
    if args.dry_run:
        if table.has_reports(rec):
            print("\n" + table.markdown(rec), end="")
        return 0
    if hint:
        raise UserError(f"the {st.suite} suite needs its extra: {hint}")
    left = [s for s in rec.steps if not s.done]
    if left and not machine.gpu and not args.yes:
        raise UserError(no_gpu_cost(left, machine))
    run_steps(rec.steps)
    print("\n" + table.markdown(rec), end="")
    print(f"table: {table.write(rec, st.out)}; reports: " + ", ".join(str(r.path) for r in rec.reports))
    return 0


def methods_line(st) -> str:
    """Each method with the preset it trains from and what that preset sets beyond the suite's own."""
    from baku.config import ARCH_OVERRIDES
    from baku.reproduce import LABELS
    from baku.reproduce.recipes import preset_name

    return "; ".join(f"{LABELS[m]} (preset {preset_name(st.suite, m)}"
                     + (f": {' '.join(ARCH_OVERRIDES[m])})" if ARCH_OVERRIDES[m] else ")") for m in st.methods)
