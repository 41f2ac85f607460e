"""``baku train PRESET [key=value ...]`` and ``baku train --resume RUN_DIR [key=value ...]``."""

from __future__ import annotations

import json
from pathlib import Path

from baku.cli import UserError
from baku.config import PRESETS, apply_overrides, from_dict, preset


def add_parser(sub) -> None:
    p = sub.add_parser("train", help="train a policy on a dataset",
                       description="Train a BAKU policy. Presets: " + ", ".join(sorted(PRESETS)) +
                       ". Overrides are dotted keys, e.g. data.path=D train.steps=2000 model.head=gmm.")
    p.add_argument("preset", nargs="?", help="config preset (not needed with --resume)")
    p.add_argument("overrides", nargs="*", help="section.key=value overrides")
    p.add_argument("--resume", metavar="RUN_DIR", help="continue a stopped run from its latest checkpoint")
    p.add_argument("--print-config", action="store_true", help="print the resolved config and exit")
    p.set_defaults(func=run)


def run(args) -> int:
    overrides = list(args.overrides)
    if args.resume:
        run_dir = Path(args.resume)
        if not (run_dir / "config.json").exists():
            raise UserError(f"{run_dir}: not a run directory (no config.json)")
        if args.preset and "=" in args.preset:
            overrides.insert(0, args.preset)
        cfg = apply_overrides(from_dict(json.loads((run_dir / "config.json").read_text())), overrides)
    else:
        if not args.preset:
            raise UserError(f"name a preset ({', '.join(sorted(PRESETS))}) or pass --resume RUN_DIR")
        if "=" in args.preset:
            raise UserError(f"the first argument must be a preset ({', '.join(sorted(PRESETS))}), got {args.preset!r}")
        cfg = apply_overrides(preset(args.preset), overrides)
    if args.print_config:
        from baku.config import dumps

        print(dumps(cfg))
        return 0
    from baku.train.loop import train

    run_dir = train(cfg, resume=args.resume)
    import torch.distributed as dist

    if not dist.is_initialized() or dist.get_rank() == 0:
        print(f"run directory: {run_dir}")
    return 0
