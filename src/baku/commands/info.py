"""``baku info PATH``: what a dataset, run or checkpoint holds."""

from __future__ import annotations

import json
from pathlib import Path


def add_parser(sub) -> None:
    p = sub.add_parser("info", help="describe a dataset, run directory or checkpoint")
    p.add_argument("path", help="a dataset folder, a run folder (runs/latest: the newest run), a checkpoint folder "
                                "or a model.safetensors file")
    p.add_argument("--json", action="store_true", help="print machine-readable JSON")
    p.set_defaults(func=run)


def _fmt_stats(stats: dict | None) -> list[str]:
    out = []
    for key, s in (stats or {}).items():
        rng = ", ".join(f"[{lo:.3g}, {hi:.3g}]" for lo, hi in zip(s["min"], s["max"]))
        out.append(f"  {key}: min/max {rng}")
    return out


def run(args) -> int:
    path = Path(args.path)
    if (path / "index.json").exists() or path.with_name(path.name + ".partial").exists():
        from baku.data.store import EpisodeStore

        store = EpisodeStore(path)
        d = store.describe()
        if args.json:
            print(json.dumps(d, indent=2))
            return 0
        print(f"dataset {d['path']}")
        print(f"  episodes {d['episodes']}, frames {d['frames']}, tasks {d['tasks']}")
        lengths = store.lengths
        print(f"  episode length min/mean/max {lengths.min()}/{lengths.mean():.1f}/{lengths.max()}")
        for k, v in d["keys"].items():
            print(f"  key {k}: {v['dtype']}{v['shape']}")
        print(f"  info {json.dumps(d['info'])}")
        for i, s in enumerate(d["instructions"][:20]):
            print(f"  instruction {i}: {s}")
        if len(d["instructions"]) > 20:
            print(f"  ... {len(d['instructions']) - 20} more instructions")
        print("stats" if d["stats"] else "stats: missing")
        print("\n".join(_fmt_stats(d["stats"])))
        return 0
    from baku.train.checkpoint import read_meta

    meta = read_meta(path)
    if args.json:
        print(json.dumps(meta, indent=2))
        return 0
    from baku.policy import Policy

    cfg, spec = meta["config"], meta["spec"]
    print(f"checkpoint {meta['path']}  (step {meta['step']})")
    from baku.models.arch import arch_of, get_arch

    arch = arch_of(cfg)
    what = (f"baseline {get_arch(arch).label} (docs/baselines.md)" if get_arch(arch).own_head else
            f"head {cfg['model']['head']}, trunk {cfg['model']['trunk']}")
    print(f"  model.arch {arch}, suite {cfg['suite']}, preset {cfg['preset']}, {what}"
          f", history {cfg['data']['history']}, chunk {cfg['data']['chunk']}")
    print(f"  cameras {spec['cameras']} at {spec['image_size']}px, proprio {spec['proprio_dim']}, "
          f"state {spec['state_dim']}, action {spec['action_dim']}")
    print(f"  instructions: {len(spec['instructions'])}")
    for s in spec["instructions"][:10]:
        print(f"    - {s}")
    pol = Policy.from_checkpoint(path, runtime="torch")  # only its parameters are counted
    counts = pol.model.param_counts()
    print("  parameters: " + ", ".join(f"{k} {v:,}" for k, v in counts.items() if v))
    print(f"  dataset {meta.get('dataset', {}).get('path')}")
    if src := meta.get("init_from"):  # a fine-tune run (train.init_from); --json has the key lists
        print(f"  initialized from {src['source']} (step {src['step']}, sha256 {src['sha256'][:16]}): "
              f"{len(src['loaded'])} tensors loaded, {len(src['reinitialized'])} re-initialized")
    print("stats")
    print("\n".join(_fmt_stats(meta["stats"])))
    return 0
