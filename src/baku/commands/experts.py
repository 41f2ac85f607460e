"""``baku experts dmc``: train one RL expert per DMC task (the demonstrators of ``baku collect dmc``)."""

from __future__ import annotations

import argparse


def add_parser(sub) -> None:
    from baku.experts.train import DEFAULT_BUDGETS  # numpy only

    p = sub.add_parser("experts", help="train RL experts per task (DMC) for demonstration collection",
                       description="Train one n-step DDPG expert per DeepMind Control task on states (docs/dmc.md). "
                                   "Resumable: re-run the same command to continue from the last checkpoint.")
    p.add_argument("suite", choices=["dmc"], help="simulated suite")
    p.add_argument("--tasks", default="paper", help="task set (paper = the 9 tasks of the paper, easy, all) or a "
                                                    "comma-separated list, e.g. cartpole_swingup,reacher_easy")
    p.add_argument("--out", default="experts/dmc", help="experts folder (one sub-folder per task)")
    p.add_argument("--budget", type=int, default=0,
                   help="env steps per task (dm_control steps, 2 per policy step); 0 = each task's default: "
                        + ", ".join(f"{t} {n:,}" for t, n in DEFAULT_BUDGETS.items()))
    p.add_argument("--budgets", default="", help="per-task env steps, e.g. cartpole_swingup=100000,reacher_easy=50000")
    p.add_argument("--jobs", type=int, default=1, help="tasks trained at once, one process each (1 torch thread)")
    p.add_argument("--eval-every", type=int, default=10_000, help="env steps between evaluations and checkpoints")
    p.add_argument("--eval-episodes", type=int, default=5, help="episodes of each evaluation")
    p.add_argument("--seed-steps", type=int, default=4000, help="env steps of uniform random actions first")
    p.add_argument("--hidden", type=int, default=256, help="MLP width of actor and critics")
    p.add_argument("--batch", type=int, default=256, help="replay batch size of each update")
    p.add_argument("--lr", type=float, default=3e-4, help="Adam learning rate of actor and critics")
    p.add_argument("--update-every", type=int, default=1, help="policy steps per update (2 halves the compute)")
    p.add_argument("--keep", choices=["last", "best"], default="last",
                   help="the expert is the last actor (as DrQ-v2's demos) or the best-evaluated one")
    p.add_argument("--seed", type=int, default=0, help="random seed of the networks and the exploration noise (every task)")
    p.add_argument("--no-progress", action="store_true", help="print no progress bars")
    p.set_defaults(func=run)


def parse_budgets(text: str) -> dict[str, int]:
    from baku.cli import UserError
    from baku.suites import get_suite

    out = {}
    suite = get_suite("dmc")
    for item in filter(None, (s.strip() for s in text.split(","))):
        if "=" not in item:
            raise UserError(f"--budgets entry {item!r}: expected TASK=ENV_STEPS")
        name, value = item.split("=", 1)
        try:
            out[suite.task(name).name] = int(value)
        except ValueError as e:
            raise UserError(f"--budgets entry {item!r}: {e}") from None
    return out


def run(args: argparse.Namespace) -> int:
    from baku.cli import UserError
    from baku.experts.train import ExpertConfig, train_experts

    try:
        cfg = ExpertConfig(tasks=args.tasks, out=args.out, budget=args.budget, budgets=parse_budgets(args.budgets),
                           jobs=args.jobs, eval_every=args.eval_every, eval_episodes=args.eval_episodes,
                           seed_steps=args.seed_steps, hidden=args.hidden, batch=args.batch, lr=args.lr,
                           seed=args.seed, progress=not args.no_progress, update_every=args.update_every, keep=args.keep)
        if min(cfg.eval_every, cfg.eval_episodes, cfg.jobs, cfg.hidden, cfg.batch, cfg.update_every) < 1:
            raise UserError("--eval-every, --eval-episodes, --jobs, --hidden, --batch and --update-every must be >= 1")
        results = train_experts(cfg)
    except KeyboardInterrupt:
        print(f"baku experts: interrupted; re-run the same command to resume from the checkpoints in {args.out}")
        return 130
    print(f"experts in {args.out}:")
    print(f"  {'task':18s} {'env steps':>10s} {'return':>8s} {'normalized':>10s} {'train s':>8s}")
    for t, r in results.items():
        ret = "n/a" if r["return"] is None else f"{r['return']:.0f}"
        norm = "n/a" if r["normalized_return"] is None else f"{r['normalized_return']:.3f}"
        print(f"  {t:18s} {r['env_steps']:>10d} {ret:>8s} {norm:>10s} {r['train_s']:>8.0f}")
    return 0
