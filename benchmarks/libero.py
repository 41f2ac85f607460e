"""LIBERO end to end: the paper's protocol as a command (a GPU job), and a CPU smoke of the whole path.

    # What runs here (2 CPU cores, minutes): record a few demonstrations in the official LIBERO
    # HDF5 layout from real env rollouts, `baku import libero` them, train briefly, evaluate a few
    # tasks x episodes in the real simulator; prints a table of timings and writes JSON.
    python benchmarks/libero.py smoke --out benchmarks/results/libero-smoke

    # The paper's protocol for a user who has the official files (LIBERO's datasets/libero_90/
    # *_demo.hdf5; they cannot be downloaded on our machines): import, train 600k steps x batch 64,
    # evaluate 50 episodes per task (one per fixed init state), sharded over N machines.
    python benchmarks/libero.py paper --data ~/LIBERO/datasets/libero_90 --suite libero_90 --dry-run

    # Without the official files: baku's scripted experts -> collect -> import -> train -> evaluate, one
    # resumable command (benchmarks/libero_local.py); --dry-run prints each stage's command and estimated time.
    python benchmarks/libero.py local --out runs/libero-local --dry-run

The smoke's demonstrations are not an expert's: each is a smooth random end-effector motion from a
fresh placement, written by the same writer as `baku collect libero` (LIBERO's official layout), so the
smoke measures the path and its costs, not success. Its success rate is expected to be 0.
"""

from __future__ import annotations

import argparse
import json
import os
import shlex
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

# Run as `python benchmarks/libero.py`, Python puts this folder first on sys.path, where this file
# would shadow the `libero` package itself: drop it, and load the sibling machine.py by path.
_HERE = Path(__file__).resolve().parent
sys.path[:] = [p for p in sys.path if Path(p or ".").resolve() != _HERE]


def _sibling(name: str):
    import importlib.util

    spec = importlib.util.spec_from_file_location(f"baku_bench_{name}", _HERE / f"{name}.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


load_info, machine_info, quiet_label = (getattr(_sibling("machine"), n) for n in ("load_info", "machine_info",
                                                                                  "quiet_label"))

BAKU = [sys.executable, "-m", "baku"]
def record_official(path: Path, task: str, demos: int, steps: int, image_size: int = 128, seed: int = 0) -> dict:
    """Roll out ``demos`` smooth random motions of ``task`` and write them with baku's writer of LIBERO's layout.

    The same file ``baku collect libero`` writes (``baku.suites.libero_hdf5``: create_dataset.py's keys and
    alignment, the first 5 steps not recorded), from the same fresh starts (``libero_demos.sample_start``), with
    random motions in place of the expert: ``steps`` recorded steps per demo.
    """
    import tempfile

    from baku.suites import get_suite
    from baku.suites.libero_demos import sample_start
    from baku.suites.libero_hdf5 import CAP_INDEX, EpisodeRecorder, assemble, data_attrs, write_part

    suite = get_suite("libero")
    info = suite.task(task)
    env = suite.make_env(task, image_size=image_size)
    inner = env._env  # LIBERO's ControlEnv: the recorder writes what the raw env returns
    rng = np.random.default_rng(seed)
    t0, n = time.perf_counter(), 0
    with tempfile.TemporaryDirectory(dir=path.parent) as parts:
        files = []
        for d in range(demos):
            _, start = sample_start(env, seed * 1000 + d)
            phase = rng.uniform(0, 2 * np.pi, size=6)
            rec = EpisodeRecorder()
            for j in range(steps + CAP_INDEX):
                a = np.concatenate([0.6 * np.sin(j / 9 + phase), [1.0 if j > steps // 2 else -1.0]])
                a[3:6] *= 0.2
                before = inner.get_sim_state()
                obs, _, _, _ = inner.step(a)
                rec.step(before, a, obs)
                n += 1
            files.append(Path(parts) / f"demo_{d}.h5part")
            write_part(files[-1], rec, inner.env.sim.model.get_xml(), {"baku_seed": seed * 1000 + d, **start})
        assemble(files, path, data_attrs(env, "benchmark"))
    env.close()
    return {"task": info.name, "env_steps": n, "seconds": time.perf_counter() - t0}


def run(cmd: list[str], log: Path) -> float:
    print("$", " ".join(shlex.quote(c) for c in cmd), flush=True)
    t0 = time.perf_counter()
    with log.open("a") as f:
        proc = subprocess.run(cmd, stdout=f, stderr=subprocess.STDOUT)
    if proc.returncode:
        raise SystemExit(f"command failed (exit {proc.returncode}); see {log}")
    return time.perf_counter() - t0


def smoke(args) -> None:
    out = Path(args.out)
    files, work = out / "official", out / "work"
    files.mkdir(parents=True, exist_ok=True)
    work.mkdir(parents=True, exist_ok=True)
    log = out / "log.txt"
    log.write_text("")
    from baku.suites import get_suite

    suite = get_suite("libero")
    tasks = suite.resolve_tasks(args.tasks)
    before = load_info()
    timings: dict = {"record": []}
    for t in tasks:
        r = record_official(files / f"{t}_demo.hdf5", t, args.demos, args.demo_steps)
        timings["record"].append(r)
        print(f"recorded {t}: {r['env_steps']} env steps in {r['seconds']:.0f} s", flush=True)
    data = work / "data"
    timings["import_s"] = run(BAKU + ["import", "libero", str(files), "--out", str(data)], log)
    run_dir = work / "run"
    train_cmd = BAKU + ["train", "libero", f"data.path={data}", f"train.out_dir={run_dir.parent}",
                        f"train.run_name={run_dir.name}", f"train.steps={args.steps}", "train.progress=false",
                        f"train.batch_size={args.batch}", "train.eval_every=0", f"train.threads={args.threads}"]
    timings["train_s"] = run(train_cmd, log)
    ev = work / "eval"
    eval_cmd = BAKU + ["eval", str(run_dir), "--episodes", str(args.episodes), "--horizon", str(args.horizon),
                       "--workers", str(args.workers), "--out", str(ev), "--json", "--no-progress"]
    timings["eval_s"] = run(eval_cmd, log)
    res = json.loads((ev / "results.json").read_text())
    after = load_info()
    steps_s = res["timing"]["steps_per_s"]
    report = {
        "command": " ".join([Path(sys.executable).name, *sys.argv]),
        "machine": machine_info(), "load": quiet_label(before, after, own_threads=args.threads),
        "settings": vars(args), "tasks": tasks, "timings": timings,
        "eval": {"success": res["mean"], "timing": res["timing"]},
        "cost": {"eval_env_steps_per_s": steps_s,
                 "minutes_per_task_50_episodes_at_horizon": {
                     s: 50 * h / steps_s / 60 if steps_s else None for s, h in
                     (("libero_90", 400), ("libero_10", 520))}},
    }
    (out / "smoke.json").write_text(json.dumps(report, indent=1, default=str))
    rec_steps = sum(r["env_steps"] for r in timings["record"])
    rec_s = sum(r["seconds"] for r in timings["record"])
    lines = [f"LIBERO CPU smoke ({report['machine']['cpu']}, {report['load']['label']})", "",
             "| stage | what | time |", "|---|---|---|",
             f"| record | {len(tasks)} tasks x {args.demos} demos x {args.demo_steps} steps, 2 cameras 128 px "
             f"({rec_steps / rec_s:.1f} env steps/s) | {rec_s:.0f} s |",
             f"| import | `baku import libero` (shift alignment) | {timings['import_s']:.0f} s |",
             f"| train | preset libero, {args.steps} steps x batch {args.batch}, {args.threads} threads | "
             f"{timings['train_s']:.0f} s |",
             f"| eval | {len(tasks)} tasks x {args.episodes} episodes x {args.horizon} steps, {args.workers} "
             f"workers ({steps_s:.2f} env steps/s) | {timings['eval_s']:.0f} s |", "",
             f"success {res['mean']['rate']:.2f} (random-motion demos: 0 expected); a full LIBERO-90 task "
             f"(50 episodes x 400 steps) at this rate: "
             f"{report['cost']['minutes_per_task_50_episodes_at_horizon']['libero_90']:.0f} min"]
    (out / "smoke.md").write_text("\n".join(lines) + "\n")
    print("\n".join(lines))


def paper(args) -> None:
    """The paper's LIBERO protocol as commands (import, 600k x 64 training, sharded 50-episode evaluation)."""
    data = Path(args.work) / f"data-{args.suite}"
    run_dir = Path(args.work) / f"run-{args.suite}"
    cmds = [BAKU + ["import", "libero", args.data, "--out", str(data)],
            BAKU + ["train", "libero", f"data.path={data}", f"train.out_dir={run_dir.parent}",
                    f"train.run_name={run_dir.name}", "train.steps=600000",
                    "train.batch_size=64"]]
    shards = [BAKU + ["eval", str(run_dir), "--tasks", args.suite, "--episodes", str(args.episodes), "--shard",
                      f"{k}/{args.shards}", "--out", f"{run_dir}/eval-shard-{k}"] for k in range(args.shards)]
    merge = BAKU + ["eval", "merge", *[f"{run_dir}/eval-shard-{k}" for k in range(args.shards)], "--out",
                    f"{run_dir}/eval"]
    plan = cmds + shards + [merge]
    for c in plan:
        print(" ".join(shlex.quote(x) for x in c))
    if args.dry_run:
        return
    for c in plan:
        subprocess.run(c, check=True)


def local(args) -> None:
    from baku.suites import get_suite

    suite = get_suite("libero")
    tasks = {t: suite.task(t).horizon for t in suite.resolve_tasks(args.tasks)}
    helpers = {"load_info": load_info, "machine_info": machine_info, "quiet_label": quiet_label}
    _sibling("libero_local").local(args, tasks, helpers)


def add_local(sub) -> None:
    ll = _sibling("libero_local")
    q = sub.add_parser("local", help="scripted experts -> collect -> import -> train -> evaluate, one resumable "
                                     "command (benchmarks/libero_local.py)")
    q.add_argument("--tasks", default=ll.DEFAULT_TASKS, help="task sets or tasks, comma-separated (default: the 30 "
                                                             "tasks of LIBERO-Object, -Spatial and -Goal)")
    q.add_argument("--demos", type=int, default=50, help="expert demonstrations per task")
    q.add_argument("--image-size", type=int, default=128)
    q.add_argument("--render", default="lowpoly", choices=["benchmark", "fast", "lowpoly"],
                   help="render setting of the demos and the evaluation (default lowpoly: the fastest measured, "
                        "docs/libero.md)")
    q.add_argument("--minutes", type=float, default=180, help="training budget per method (train.time_limit_min)")
    q.add_argument("--methods", default="baku", help="baku, or any of baku,rt1,mtact (then `baku compare` trains "
                                                     "all three at the same minutes)")
    q.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                   help="a training override for `baku train` / `baku compare` (repeatable), e.g. "
                        "model.encoder_width=32; recorded in the plan and the report")
    q.add_argument("--episodes", type=int, default=50, help="per task: 50 = one per fixed init state (the standard "
                                                            "protocol)")
    q.add_argument("--workers", type=int, default=2, help="collection and evaluation worker processes")
    q.add_argument("--out", default="runs/libero-local")
    q.add_argument("--dry-run", action="store_true", help="print the plan (commands, inputs, estimated times)")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    sub = ap.add_subparsers(dest="cmd", required=True)
    s = sub.add_parser("smoke", help="the whole path on this machine, a few minutes")
    s.add_argument("--out", default="benchmarks/results/libero-smoke")
    s.add_argument("--tasks", default="libero_10:0,libero_90:0")
    s.add_argument("--demos", type=int, default=3)
    s.add_argument("--demo-steps", type=int, default=60)
    s.add_argument("--steps", type=int, default=200)
    s.add_argument("--batch", type=int, default=16)
    s.add_argument("--threads", type=int, default=2)
    s.add_argument("--episodes", type=int, default=2)
    s.add_argument("--horizon", type=int, default=40)
    s.add_argument("--workers", type=int, default=2)
    p = sub.add_parser("paper", help="the paper's protocol (a GPU job)")
    p.add_argument("--data", required=True, help="folder of official <task>_demo.hdf5 files")
    p.add_argument("--suite", default="libero_90", choices=["libero_90", "libero_10", "libero_spatial",
                                                            "libero_object", "libero_goal"])
    p.add_argument("--episodes", type=int, default=50, help="per task: 50 = the standard protocol (one per init "
                                                            "state); 10 = the paper's count")
    p.add_argument("--shards", type=int, default=1)
    p.add_argument("--work", default="runs/libero")
    p.add_argument("--dry-run", action="store_true", help="print the commands only")
    add_local(sub)
    args = ap.parse_args()
    os.environ.setdefault("MUJOCO_GL", "egl")
    os.environ.setdefault("HF_HUB_OFFLINE", "1")
    {"smoke": smoke, "paper": paper, "local": local}[args.cmd](args)


if __name__ == "__main__":
    main()
