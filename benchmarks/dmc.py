"""DMC benchmarks: learner candidates (env steps/s, updates/s) and the end-to-end table.

    python benchmarks/dmc.py candidates [--updates 2000] [--steps 4000]
        env steps/s of the baku DMC env (action repeat 2, random actions, no rendering) per task, and
        updates/s (batch 256, 2x256 MLPs, 1 torch thread) of baku.experts' n-step DDPG and of
        stable-baselines3's SAC (if importable; PYTHONPATH may point at a scratch install) on cartpole_swingup.
        Run it under the machine lock: flock /tmp/baku-heavy.lock python benchmarks/dmc.py candidates

    python benchmarks/dmc.py e2e --tasks cartpole_swingup,reacher_easy --expert-budget 100000 --demos 100 \
        --train-steps 3000 [--experts DIR] [--work DIR]
        experts (resumed: a finished expert is not retrained) -> baku collect dmc -> baku train dmc (the preset:
        chunk 3, batch 128, state) for --train-steps -> baku eval (10 episodes per task, 500 policy steps), then
        a per-task table (expert return, BAKU normalized return with its 95% t interval) with the time of every
        stage into benchmarks/results/dmc_e2e.json and .md. Each stage is resumable; run under the machine lock.
        --expert-budgets task=N,... sets per-task expert budgets (--expert-keep best keeps the best-evaluated
        actor); --compare trains and evaluates BAKU, RT-1 and MT-ACT with `baku compare` (same steps, batch,
        seed and evaluation seeds) instead of BAKU alone, into WORK/compare and benchmarks/results/NAME.json
        (--name) with one column per method.

Writes benchmarks/results/dmc_candidates.json with the load average before and after.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from pathlib import Path

os.environ.setdefault("OMP_NUM_THREADS", "1")
import numpy as np  # noqa: E402


def env_rate(task: str, steps: int) -> float:
    from baku.suites import get_suite

    env = get_suite("dmc").make_env(task, images=False)
    rng = np.random.default_rng(0)
    a_dim = env.action_dim
    env.reset(0)
    t0, n = time.perf_counter(), 0
    while n < steps:
        if env.t >= 500:
            env.reset(n)
        env.step(rng.uniform(-1, 1, a_dim))
        n += 2  # env steps (action repeat 2)
    env.close()
    return n / (time.perf_counter() - t0)


def ddpg_rate(updates: int) -> float:
    import torch

    from baku.experts.agent import AgentConfig, DDPGAgent
    from baku.experts.replay import NStepReplay

    torch.set_num_threads(1)
    agent = DDPGAgent(5, 1, AgentConfig())
    rb = NStepReplay(5, 1, 5000)
    rng = np.random.default_rng(0)
    for i in range(3000):
        rb.add(rng.normal(size=5), rng.uniform(-1, 1, 1), 0.5, rng.normal(size=5), i % 500 == 499)
    for i in range(20):
        agent.update(rb.sample(256, rng), i)
    t0 = time.perf_counter()
    for i in range(updates):
        agent.update(rb.sample(256, rng), i)
    return updates / (time.perf_counter() - t0)


def sb3_rate(updates: int) -> float | None:
    try:
        import gymnasium as gym
        import torch
        from stable_baselines3 import SAC
    except ImportError as e:
        print(f"stable-baselines3 not importable ({e}); skipped", file=sys.stderr)
        return None
    from baku.suites import get_suite

    torch.set_num_threads(1)

    class Wrap(gym.Env):
        def __init__(self):
            self.env = get_suite("dmc").make_env("cartpole_swingup", images=False)
            self.observation_space = gym.spaces.Box(-np.inf, np.inf, (5,), np.float32)
            self.action_space = gym.spaces.Box(-1, 1, (1,), np.float32)
            self.k = 0

        def reset(self, seed=None, options=None):
            self.k += 1
            self.env.reset(self.k)
            return self.env.true_state, {}

        def step(self, a):
            _, _, info = self.env.step(a)
            return self.env.true_state, info["reward"], False, self.env.t >= 500, {}

    model = SAC("MlpPolicy", Wrap(), batch_size=256, learning_starts=3000, policy_kwargs={"net_arch": [256, 256]},
                verbose=0, device="cpu")
    model.learn(3000)
    model.train(gradient_steps=20, batch_size=256)
    t0 = time.perf_counter()
    model.train(gradient_steps=updates, batch_size=256)
    return updates / (time.perf_counter() - t0)


def candidates(args) -> dict:
    from baku.suites.dmc_tasks import PAPER

    load0 = open("/proc/loadavg").read().split()[:3]
    out = {"cpu": os.cpu_count(), "load_before": load0, "torch_threads": 1,
           "env_steps_per_s": {t: round(env_rate(t, args.steps)) for t in PAPER},
           "updates_per_s": {"baku ddpg n-step (2x256, batch 256)": round(ddpg_rate(args.updates), 1)}}
    sb = sb3_rate(args.updates)
    if sb is not None:
        import stable_baselines3

        out["updates_per_s"][f"stable-baselines3 {stable_baselines3.__version__} SAC (2x256, batch 256)"] = round(sb, 1)
    out["load_after"] = open("/proc/loadavg").read().split()[:3]
    return out


def e2e(args) -> dict:
    from baku.config import apply_overrides, preset
    from baku.eval.runner import evaluate_checkpoint
    from baku.experts.train import ExpertConfig, train_experts
    from baku.suites.collect import CollectConfig, collect
    from baku.train.checkpoint import resolve
    from baku.train.loop import train

    work = Path(args.work)
    experts_dir = Path(args.experts or work / "experts")
    load = {"before": open("/proc/loadavg").read().split()[:3]}
    t = {}
    t0 = time.perf_counter()
    from baku.commands.experts import parse_budgets

    budgets = parse_budgets(args.expert_budgets)
    ex = train_experts(ExpertConfig(tasks=args.tasks, out=str(experts_dir), budget=args.expert_budget,
                                    budgets=budgets, hidden=args.expert_hidden, batch=args.expert_batch,
                                    jobs=args.jobs, keep=args.expert_keep, progress=False))
    t["experts_s (this run; a resumed expert counts its own train_s)"] = time.perf_counter() - t0
    t0 = time.perf_counter()
    col = collect(CollectConfig(suite="dmc", tasks=args.tasks, demos=args.demos, out=str(work / "data"),
                                images=False, experts=str(experts_dir)), progress=False)
    t["collect_s"] = time.perf_counter() - t0
    if args.compare:
        return _compare(args, work, ex, col, t, load)
    t0 = time.perf_counter()
    run_dir = work / "runs" / "dmc"
    if (run_dir / "checkpoints").exists() and any((run_dir / "checkpoints").iterdir()):
        run = run_dir  # trained already (resume with baku train --resume for more steps)
    else:
        cfg = apply_overrides(preset("dmc"), [f"data.path={work / 'data'}", f"train.out_dir={work / 'runs'}",
                                              "train.run_name=dmc", f"train.steps={args.train_steps}",
                                              f"train.save_every={args.train_steps}", "train.progress=false",
                                              "train.log_every=100"])
        run = train(cfg)
    t["train_s"] = time.perf_counter() - t0
    t0 = time.perf_counter()
    res = evaluate_checkpoint(resolve(run), episodes=args.episodes, out=work / "eval", workers=0, progress=False)
    t["eval_s"] = time.perf_counter() - t0
    load["after"] = open("/proc/loadavg").read().split()[:3]
    rows = {}
    for task, r in res["tasks"].items():
        rows[task] = {"expert_return": ex[task]["return"], "expert_env_steps": ex[task]["env_steps"],
                      "expert_train_s": ex[task]["train_s"], "demos_mean_return": col["expert"][task]["mean_return"],
                      "baku": r["rate"], "baku_ci95": r["ci95"]}
    out = {"tasks": rows, "mean": res["mean"]["rate"], "mean_ci95": res["mean"]["ci95"], "timing": t, "load": load,
           "settings": vars(args), "paper_mean": {"BAKU": 0.70, "RT-1": 0.66, "MT-ACT": 0.59}}
    lines = ["| task | expert return (env steps) | demos' mean return | BAKU normalized return [95% t CI] |",
             "|---|---|---|---|"]
    for task, r in rows.items():
        lines.append(f"| {task} | {r['expert_return']:.0f} ({r['expert_env_steps']}) | {r['demos_mean_return']:.0f} "
                     f"| {r['baku']:.3f} [{r['baku_ci95'][0]:.3f}-{r['baku_ci95'][1]:.3f}] |")
    lines.append(f"| **mean** | | | **{out['mean']:.3f}** [{out['mean_ci95'][0]:.3f}-{out['mean_ci95'][1]:.3f}] "
                 "(paper, 9 tasks: 0.70) |")
    out["markdown"] = "\n".join(lines)
    return out


def _compare(args, work: Path, ex: dict, col: dict, t: dict, load: dict) -> dict:
    """BAKU, RT-1 and MT-ACT (`baku compare dmc`) on the collected store: same steps, batch, seed, eval seeds."""
    from baku.compare import run_compare
    from baku.config import apply_overrides, preset

    t0 = time.perf_counter()
    base = apply_overrides(preset("dmc"), [f"data.path={work / 'data'}", f"train.steps={args.train_steps}",
                                           f"train.save_every={args.train_steps}", "train.progress=false",
                                           "train.log_every=100"])
    res = run_compare(base, work / "compare", {"episodes": args.episodes, "workers": 0, "videos": 0,
                                               "progress": False})
    t["compare_s (training and evaluation of the three methods)"] = time.perf_counter() - t0
    load["after"] = open("/proc/loadavg").read().split()[:3]
    methods = [m["method"] for m in res["methods"]]
    rows = {task: {"expert_return": ex[task]["return"], "expert_env_steps": ex[task]["env_steps"],
                   "expert_train_s": ex[task]["train_s"], "demos_mean_return": col["expert"][task]["mean_return"],
                   **{m["method"]: {"rate": m["tasks"][task]["rate"], "ci95": m["tasks"][task]["ci95"]}
                      for m in res["methods"]}} for task in res["methods"][0]["tasks"]}
    lines = ["| task | expert return (env steps) | demos' mean return | " + " | ".join(methods) + " |",
             "|---|---|---|" + "---|" * len(methods)]
    cell = lambda v: f"{v['rate']:.3f} [{v['ci95'][0]:.3f}-{v['ci95'][1]:.3f}]"  # noqa: E731
    for task, r in rows.items():
        lines.append(f"| {task} | {r['expert_return']:.0f} ({r['expert_env_steps']}) | {r['demos_mean_return']:.0f} | "
                     + " | ".join(cell(r[m]) for m in methods) + " |")
    lines.append("| **mean** | | | " + " | ".join(f"**{cell({'rate': m['success'], 'ci95': m['ci95']})}**"
                                                  for m in res["methods"]) + " |")
    lines.append("| paper (9 tasks) | | | " + " | ".join(f"{m['paper']:.2f}" for m in res["methods"]) + " |")
    lines.append("| training time | | | " + " | ".join(f"{m['train_s'] / 60:.1f} min ({m['steps']} steps)"
                                                        for m in res["methods"]) + " |")
    lines.append("| parameters | | | " + " | ".join(f"{m['params'] / 1e6:.2f}M" for m in res["methods"]) + " |")
    from machine import machine_info  # scripts here: their folder is sys.path[0]

    return {"tasks": rows, "methods": res["methods"], "timing": t, "load": load, "settings": vars(args),
            "command": " ".join(sys.argv), "machine": machine_info(), "markdown": "\n".join(lines)}


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    sub = p.add_subparsers(dest="cmd", required=True)
    c = sub.add_parser("candidates")
    c.add_argument("--updates", type=int, default=2000)
    c.add_argument("--steps", type=int, default=4000)
    e = sub.add_parser("e2e")
    e.add_argument("--tasks", default="cartpole_swingup,reacher_easy")
    e.add_argument("--expert-budget", type=int, default=100_000)
    e.add_argument("--expert-hidden", type=int, default=128)
    e.add_argument("--expert-batch", type=int, default=128)
    e.add_argument("--jobs", type=int, default=2)
    e.add_argument("--experts", default="")
    e.add_argument("--demos", type=int, default=100)
    e.add_argument("--train-steps", type=int, default=3000)
    e.add_argument("--episodes", type=int, default=10)
    e.add_argument("--work", default=".cache/dmc-e2e")
    e.add_argument("--expert-budgets", default="", help="per-task env steps, e.g. walker_walk=400000,...")
    e.add_argument("--expert-keep", choices=["last", "best"], default="last")
    e.add_argument("--compare", action="store_true", help="train and evaluate BAKU, RT-1 and MT-ACT (baku compare)")
    e.add_argument("--name", default="dmc_e2e", help="results file name under benchmarks/results")
    args = p.parse_args(argv)
    if args.cmd == "e2e":
        res = e2e(args)
        path = Path(__file__).parent / "results" / f"{args.name}.json"
        path.parent.mkdir(exist_ok=True)
        path.write_text(json.dumps(res, indent=1, default=str))
        path.with_suffix(".md").write_text(res["markdown"] + "\n")
        print(res["markdown"])
        print(json.dumps({k: res[k] for k in ("timing", "load")}, indent=1))
        return 0
    res = candidates(args)
    path = Path(__file__).parent / "results" / "dmc_candidates.json"
    path.parent.mkdir(exist_ok=True)
    path.write_text(json.dumps(res, indent=1))
    print(json.dumps(res, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
