"""One training lever against a measured base run: same config, data and seeds, one change.

    flock /tmp/baku-heavy.lock .venv/bin/python benchmarks/lever.py \
        --base benchmarks/.work/metaworld/runs/cpu-pixels-mt10-3000 --name ema999 train.ema=0.999 \
        --out benchmarks/results/ema-lever

The base run's resolved ``config.json`` is loaded (``baku.config.from_dict``), the overrides and a new
``train.run_name`` (``<base>-<name>``, beside the base run) applied, the run trained with
``baku.train.loop.train`` (resumed if it exists) and evaluated by ``baku eval`` with the same episodes,
success rule and evaluation seeds as the base run's rows, so that the only difference between the rows is
the lever. Writes ``<out>/<name>/`` (baku eval's report) and ``<out>/<name>.json`` (command, machine,
load before and after training, training time and samples/s, the success under both rules).

This is how the augmentation, schedule, EMA and learning-rate rows of issue 14 were measured
(``benchmarks/results/*-lever/README.md``).
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
from machine import load_info, machine_info, quiet_label  # noqa: E402


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--base", required=True, help="the measured base run folder (its config.json is the recipe)")
    ap.add_argument("--name", required=True, help="short name of the lever (run name suffix, result name)")
    ap.add_argument("--out", required=True, help="results folder")
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--episodes", type=int, default=10)
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("overrides", nargs="*", help="section.key=value: the lever")
    args = ap.parse_args()

    from baku.config import apply_overrides, from_dict
    from baku.train.checkpoint import trained_steps
    from baku.train.loop import train

    base = Path(args.base).absolute()
    cfg = from_dict(json.loads((base / "config.json").read_text()))
    name = f"{base.name}-{args.name}"
    cfg = apply_overrides(cfg, [*args.overrides, f"train.threads={args.threads}", f"train.run_name={name}",
                                f"train.out_dir={base.parent}", "train.progress=false"])
    run = base.parent / name
    before, t0 = load_info(), time.perf_counter()
    done = trained_steps(run) if run.exists() else 0
    if done < cfg.train.steps:
        train(cfg, resume=str(run) if done else None)
    train_wall = time.perf_counter() - t0
    after = load_info()
    rows = [json.loads(x) for x in (run / "log.jsonl").read_text().splitlines() if '"train_s"' in x]
    train_s = max(r.get("train_s", 0.0) for r in rows) if rows else None

    out = Path(args.out)
    report = out / args.name
    cmd = [sys.executable, "-m", "baku", "eval", str(run), "--episodes", str(args.episodes), "--success", "last",
           "--workers", str(args.workers), "--videos", "0", "--out", str(report)]
    subprocess.run(cmd, check=True)
    res = json.loads((report / "results.json").read_text())
    record = {"command": " ".join([sys.executable, *sys.argv]), "eval_command": " ".join(cmd),
              "machine": machine_info(), "lever": args.overrides, "base": str(base), "run": str(run),
              "steps": cfg.train.steps, "batch_size": cfg.train.batch_size,
              "train_s": train_s, "train_wall_s": round(train_wall, 1),
              "samples_per_s": (cfg.train.steps * cfg.train.batch_size / train_s) if train_s else None,
              "load_training": quiet_label(before, after, own_threads=args.threads),
              "success": {k: {"rate": v["rate"], "ci95": v["ci95"]} for k, v in res["by_rule"].items()},
              "per_task": {t: {k: r["by_rule"][k]["rate"] for k in r["by_rule"]} if "by_rule" in r else r["rate"]
                           for t, r in res["tasks"].items()}}
    (out / f"{args.name}.json").write_text(json.dumps(record, indent=1))
    print(f"{args.name}: " + ", ".join(f"{k} {v['rate']:.2f} ({v['ci95'][0]:.2f}-{v['ci95'][1]:.2f})"
                                        for k, v in record["success"].items())
          + f"; training {train_s or 0:.0f} s; {record['load_training']['label']}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
