"""The ``tiny`` preset's recipe: training time against held-out quality on the Quickstart's toy data.

    flock /tmp/baku-heavy.lock .venv/bin/python benchmarks/tiny_preset.py                 # ~8 min on 2 vCPUs
    ... --variants "w64-300:model.encoder_width=64,train.steps=300,train.lr=1e-4;w16:"   # your own rows

Each variant is ``name:override,override,...`` appended to ``baku train tiny data.path=data/toy`` (an empty
list is the preset as it stands). The default rows are the recipe ``tiny`` had (the full-width encoder,
300 steps at lr 1e-4), the one it has (encoder width 16, 150 steps at lr 1e-3) and two between. For each
variant and seed (``--seeds``), in one fresh folder with one ``baku synth data/toy``, it runs the command
as a user would (a subprocess, progress bar off), then ``baku act RUN --dataset data/toy --episode E
--json`` on the run's first four held-out episodes (``data.val_fraction=0.1`` draws them from
``train.seed``; they are never trained on) and records:

- ``train_s``: the run's training clock at its last step (log.jsonl), ``wall_s``: the whole command;
- ``val_loss``: the run's own held-out loss at the end;
- ``act_mse``: the mean over those episodes of ``baku act``'s action MSE against the recorded actions,
  closed over the episode with the policy's temporal ensembling (what the Quickstart's last line shows).

Seeds run round by round with the variants interleaved, so the machine's drift hits each alike. Prints a
table of means over seeds (and each seed's row) and writes JSON with the exact commands, the machine and
the load before and after (benchmarks/machine.py).
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
from machine import load_info, machine_info, quiet_label, write_result  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
DEFAULT_VARIANTS = ("w64-300-lr1e-4:model.encoder_width=64,train.steps=300,train.lr=1e-4;"
                    "w64-150-lr1e-3:model.encoder_width=64;"
                    "w32-150-lr1e-3:model.encoder_width=32;"
                    "preset:")


def parse_variants(text: str) -> list[tuple[str, list[str]]]:
    out = []
    for item in filter(None, (s.strip() for s in text.split(";"))):
        name, _, over = item.partition(":")
        out.append((name, [o for o in over.split(",") if o]))
    return out


def held_out(seed: int, folder: Path) -> list[int]:
    from baku.data.sampler import split_episodes
    from baku.data.store import EpisodeStore

    _, val = split_episodes(EpisodeStore(folder / "data" / "toy"), 0.1, seed)
    return sorted(int(e) for e in val)[:4]


def run_variant(name: str, overrides: list[str], seed: int, folder: Path, env: dict) -> dict:
    run = f"{name}-s{seed}"
    cmd = ["baku", "train", "tiny", "data.path=data/toy", f"train.run_name={run}", f"train.seed={seed}",
           "train.progress=false", *overrides]
    t0 = time.perf_counter()
    p = subprocess.run(cmd, cwd=folder, env=env, capture_output=True, text=True)
    wall = time.perf_counter() - t0
    if p.returncode != 0:
        raise SystemExit(f"{' '.join(cmd)} failed (rc {p.returncode}):\n{p.stderr[-2000:]}")
    rows = [json.loads(line) for line in (folder / "runs" / run / "log.jsonl").read_text().splitlines() if line]
    val_loss = next((r["val_loss"] for r in reversed(rows) if "val_loss" in r), None)
    episodes, mses = held_out(seed, folder), []
    for ep in episodes:
        a = subprocess.run(["baku", "act", f"runs/{run}", "--dataset", "data/toy", "--episode", str(ep), "--json"],
                           cwd=folder, env=env, capture_output=True, text=True, check=True)
        mses.append(json.loads(a.stdout.strip().splitlines()[-1])["mse"])
    return {"variant": name, "seed": seed, "command": " ".join(cmd), "wall_s": round(wall, 2),
            "train_s": rows[-1]["train_s"], "steps": rows[-1]["step"], "val_loss": val_loss,
            "act_mse": statistics.fmean(mses), "act_episodes": episodes}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--variants", default=DEFAULT_VARIANTS)
    ap.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2])
    ap.add_argument("--out", default="benchmarks/results/tiny_preset.json")
    args = ap.parse_args()
    variants = parse_variants(args.variants)
    env = {**os.environ, "PATH": f"{ROOT / '.venv' / 'bin'}{os.pathsep}{os.environ.get('PATH', '')}"}
    before = load_info()
    rows = []
    with tempfile.TemporaryDirectory(prefix="baku-tiny-") as tmp:
        folder = Path(tmp)
        subprocess.run(["baku", "synth", "data/toy"], cwd=folder, env=env, check=True, capture_output=True)
        for r, seed in enumerate(args.seeds):
            order = variants if r % 2 == 0 else variants[::-1]
            for name, overrides in order:
                row = run_variant(name, overrides, seed, folder, env)
                print(json.dumps(row), flush=True)
                rows.append(row)
    after = load_info()
    summary = []
    print(f"\n{'variant':<18} {'train s':>8} {'wall s':>7} {'val loss':>9} {'act MSE':>9}  (means over seeds "
          f"{args.seeds})")
    for name, _ in variants:
        mine = [r for r in rows if r["variant"] == name]
        s = {k: statistics.fmean(r[k] for r in mine) for k in ("train_s", "wall_s", "val_loss", "act_mse")}
        summary.append({"variant": name, **s})
        print(f"{name:<18} {s['train_s']:>8.1f} {s['wall_s']:>7.1f} {s['val_loss']:>9.5f} {s['act_mse']:>9.6f}")
    label = quiet_label(before, after, own_threads=2)
    print(label["label"])
    write_result(args.out, {"header": {"command": " ".join([".venv/bin/python", *sys.argv]), "machine": machine_info(),
                                       "load": label, "date_utc": time.strftime("%Y-%m-%d %H:%M:%S", time.gmtime())},
                            "variants": [{"name": n, "overrides": o} for n, o in variants], "summary": summary,
                            "rows": rows})


if __name__ == "__main__":
    main()
