"""Meta-World env steps with a render per step, per render setting: where pixel collection and evaluation spend.

    flock /tmp/baku-heavy.lock .venv/bin/python benchmarks/render_speed.py --tasks mt10

For each task, one env per render setting (``fast``, ``lowpoly`` by default) steps with the scripted
expert's actions, rendering the task's 84x84 camera every step, as collection and evaluation do. The
settings alternate step by step (each env keeps its own episode, reset every 100 steps at the next
seed), so a change of the machine's load hits them alike. Per setting it reports the step's p50 / p99
over all tasks (>= 1,000 steps each for a p99), the triangles the mesh geoms draw, and the images'
mean absolute difference from ``fast`` at the same state (a third env replays the ``lowpoly`` env's
physics state into a ``fast`` renderer). Writes benchmarks/results/render_speed.json.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from machine import load_info, machine_info, percentiles, quiet_label, write_result  # noqa: E402

# this folder's metaworld.py would shadow the metaworld package
sys.path[:] = [p for p in sys.path if Path(p or ".").resolve() != Path(__file__).resolve().parent]


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--tasks", default="mt10", help="task set or comma-separated list")
    ap.add_argument("--settings", default="fast,lowpoly")
    ap.add_argument("--steps", type=int, default=120, help="timed steps per task and setting")
    ap.add_argument("--image-size", type=int, default=84)
    ap.add_argument("--out", default="benchmarks/results/render_speed.json")
    args = ap.parse_args()
    from baku.suites.metaworld import MetaWorldSuite
    from baku.suites.render import CameraRenderer, apply_render_setting

    suite = MetaWorldSuite()
    sets = suite.task_sets()
    tasks = sets[args.tasks] if args.tasks in sets else [suite.canonical(t) or t for t in args.tasks.split(",")]
    settings = [s for s in args.settings.split(",") if s]
    before = load_info()
    ms: dict[str, list[float]] = {s: [] for s in settings}
    per_task, faces, diffs = {}, {}, {s: [] for s in settings}
    t0 = time.perf_counter()
    for task in tasks:
        envs = {s: suite.make_env(task, image_size=args.image_size, render=s) for s in settings}
        # a state-only env leaves its model's visuals alone (it never renders): set fast's on it before the renderer
        ref = suite.make_env(task, image_size=args.image_size, render="fast", images=False)
        apply_render_setting(ref._env.model, "fast")
        ref_renderer = CameraRenderer(ref._env.model, args.image_size)
        faces[task] = {s: int(e._env.model.mesh_facenum.sum()) for s, e in envs.items()}
        seed = {s: 0 for s in settings}
        for e in envs.values():
            e.reset(0)
        task_ms: dict[str, list[float]] = {s: [] for s in settings}
        for i in range(args.steps):
            for s in (settings if i % 2 == 0 else settings[::-1]):
                e = envs[s]
                if e.t >= 100:
                    seed[s] += 1
                    e.reset(seed[s])
                a = e.expert_action()
                t = time.perf_counter()
                obs, _, _ = e.step(a)
                task_ms[s].append((time.perf_counter() - t) * 1e3)
                if i % 20 == 0:  # the same physics state drawn by fast: what the setting changes in the image
                    # model positions first: set_state's mj_forward then computes the drawn positions from them
                    ref._env.model.body_pos[:] = e._env.model.body_pos
                    ref._env.model.site_pos[:] = e._env.model.site_pos
                    ref._env.data.mocap_pos[:], ref._env.data.mocap_quat[:] = e._env.data.mocap_pos, e._env.data.mocap_quat
                    ref._env.set_state(e._env.data.qpos.copy(), e._env.data.qvel.copy())
                    img = ref_renderer.render(ref._env.data, e.camera).astype(int)
                    diffs[s].append(float(np.abs(img - obs["images"]["pixels"].astype(int)).mean()))
        for s, e in envs.items():
            ms[s] += task_ms[s]
            e.close()
        ref_renderer.close()
        ref.close()
        per_task[task] = {s: round(float(np.median(v)), 2) for s, v in task_ms.items()}
        print(f"{task:26s} " + "  ".join(f"{s} {per_task[task][s]:5.2f} ms" for s in settings)
              + f"  ({time.perf_counter() - t0:.0f} s)", flush=True)
    after = load_info()
    rows = [{"setting": s, **percentiles(v), "faces_mean": round(float(np.mean([f[s] for f in faces.values()]))),
             "image_mean_abs_diff_vs_fast": round(float(np.mean(diffs[s])), 3)} for s, v in ms.items()]
    print(f"\n{'setting':8s} {'p50 ms':>7s} {'p99 ms':>7s} {'steps/s':>8s} {'triangles':>9s} {'|diff| vs fast':>14s}")
    for r in rows:
        p99 = "—" if r["p99_ms"] is None else f"{r['p99_ms']:.2f}"
        print(f"{r['setting']:8s} {r['median_ms']:7.2f} {p99:>7s} {1e3 / r['median_ms']:8.0f} {r['faces_mean']:9d} "
              f"{r['image_mean_abs_diff_vs_fast']:14.2f}")
    cmd = (f".venv/bin/python benchmarks/render_speed.py --tasks {args.tasks} --settings {args.settings} "
           f"--steps {args.steps} --image-size {args.image_size}")
    record = {"command": cmd, "machine": machine_info(), "tasks": tasks, "image_size": args.image_size,
              "timed": "MetaWorldEnv.step with the scripted expert's action, one render per step, one process",
              "order": "settings alternate step by step, reversed every other step",
              "load": quiet_label(before, after, own_threads=1), "rows": rows, "per_task_median_ms": per_task,
              "mesh_triangles": faces}
    print(f"# {record['machine']['cpu']}: {record['load']['label']}")
    write_result(Path(args.out), record, indent=1)
    return 0


if __name__ == "__main__":
    sys.exit(main())
