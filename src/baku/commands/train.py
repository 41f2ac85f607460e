"""``baku train PRESET [key=value ...]`` and ``baku train --resume RUN_DIR [key=value ...]``."""

from __future__ import annotations

import json
from pathlib import Path

from baku.cli import UserError
from baku.config import PRESETS, apply_overrides, from_dict, preset, to_dict


def add_parser(sub) -> None:
    p = sub.add_parser("train", help="train a policy on a dataset",
                       description="Train a BAKU policy. Presets: " + ", ".join(sorted(PRESETS)) +
                       ". Overrides are dotted keys, e.g. data.path=D train.steps=2000 model.head=gmm. Each run "
                       "is a folder train.out_dir/NAME (runs/ by default); train.out_dir/latest points at the "
                       "newest one, so 'baku info runs/latest' and 'baku eval runs/latest' need no name.")
    p.add_argument("preset", nargs="?", help="config preset (not needed with --resume)")
    p.add_argument("overrides", nargs="*", help="section.key=value overrides")
    p.add_argument("--resume", metavar="RUN_DIR", help="continue a stopped run from its latest checkpoint "
                                                        "(runs/latest: the newest run)")
    p.add_argument("--print-config", action="store_true", help="print the resolved config and exit")
    p.set_defaults(func=run)


# On --resume, keys that decide the model's shape or the training data cannot change: the checkpoint's
# weights and the batch stream belong to the saved values. Where the data lives and how it is loaded can.
# train.init_from is read only when a run starts: a resumed run continues from its own weights.
_RESUME_FIXED = ("model.", "data.", "train.seed", "train.batch_size", "train.init_from", "train.init_strict")
_RESUME_FREE = ("data.path", "data.num_workers", "data.prefetch")


def _resume_config(run_dir: Path, overrides: list[str]):
    """The run's saved config with ``overrides`` applied; refuses overrides that would not resume."""
    saved = json.loads((run_dir / "config.json").read_text())
    cfg = apply_overrides(from_dict(saved), overrides)
    before, after = to_dict(from_dict(saved)), to_dict(cfg)
    for item in overrides:
        key = item.split("=", 1)[0].strip()
        if key.startswith(_RESUME_FIXED) and key not in _RESUME_FREE and _get(before, key) != _get(after, key):
            raise UserError(f"--resume: {key} cannot change on resume (the run was trained with "
                            f"{key}={_get(before, key)!r}); start a new run to change it")
    from baku.train.checkpoint import trained_steps

    done = trained_steps(run_dir)
    if cfg.train.steps < done:
        raise UserError(f"--resume: train.steps={cfg.train.steps} is below the {done} steps {run_dir} has "
                        f"trained; pass train.steps={done} or more")
    if cfg.train.steps != before["train"]["steps"] and cfg.train.schedule == "cosine" and done:
        print(f"note: train.schedule=cosine is recomputed for train.steps={cfg.train.steps}: the learning rate "
              f"continues from step {done} of the new schedule, not of the one the run started with", flush=True)
    return cfg


def _get(d: dict, dotted: str):
    for part in dotted.split("."):
        d = d[part]
    return d


def run(args) -> int:
    overrides = list(args.overrides)
    if args.resume:
        from baku.train.latest import follow

        run_dir = follow(args.resume)  # runs/latest -> the run it points at
        if not (run_dir / "config.json").exists():
            raise UserError(f"{run_dir}: not a run directory (no config.json)")
        if args.preset and "=" not in args.preset:
            raise UserError(f"--resume uses the run's saved config; drop the preset {args.preset!r} "
                            f"(pass only key=value overrides, e.g. train.steps=N)")
        if args.preset:
            overrides.insert(0, args.preset)
        cfg = _resume_config(run_dir, overrides)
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
