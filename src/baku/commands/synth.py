"""``baku synth OUT``: write the synthetic two-instruction toy dataset (for trying baku without a simulator)."""

from __future__ import annotations

from baku.cli import UserError


def add_parser(sub) -> None:
    p = sub.add_parser("synth", help="write a small synthetic multi-task dataset")
    p.add_argument("out", help="dataset folder to create (must not exist)")
    p.add_argument("--episodes-per-task", type=int, default=20, metavar="N",
                   help="episodes for each of the two instructions")
    p.add_argument("--image-size", type=int, default=32, metavar="N", help="square camera images, pixels per side")
    p.add_argument("--seed", type=int, default=0, help="random seed of the episodes")
    p.set_defaults(func=run)


def run(args) -> int:
    from pathlib import Path

    from baku.data.synthetic import make_toy_dataset

    if Path(args.out).exists():
        raise UserError(f"{args.out} already exists; choose a new folder")
    path = make_toy_dataset(args.out, episodes_per_task=args.episodes_per_task, image_size=args.image_size,
                            seed=args.seed)
    print(f"wrote {path}")
    return 0
