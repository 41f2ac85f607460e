"""Copy trained DMC experts into the package (``src/baku/experts/dmc/``), with their records and checksums,
so that ``baku collect dmc`` works on a fresh clone without training.

    python scripts/ship_dmc_experts.py --from EXPERTS_DIR --tasks cartpole_swingup,walker_stand \\
        --command "baku experts dmc --tasks ... --out EXPERTS_DIR" [--demos-return task=798.1,...]
"""

from __future__ import annotations

import argparse
import json

from baku.experts.expert_files import ship


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--from", dest="src", required=True, help="a `baku experts dmc --out` folder")
    ap.add_argument("--tasks", required=True, help="comma-separated tasks to ship")
    ap.add_argument("--command", required=True, help="the command that trained them (recorded per task)")
    ap.add_argument("--demos-return", default="", help="task=mean return of its demonstrations, comma-separated")
    a = ap.parse_args()
    demos = {k: float(v) for k, v in (kv.split("=") for kv in a.demos_return.split(",") if kv)}
    manifest = ship(a.src, a.tasks.split(","), a.command, demos_return=demos)
    print(json.dumps({t: {k: manifest[t][k] for k in ("return", "env_steps", "sha256")} for t in manifest}, indent=1))


if __name__ == "__main__":
    main()
