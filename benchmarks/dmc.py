"""DMC benchmarks: learner candidates (env steps/s, updates/s) and the end-to-end table.

    python benchmarks/dmc.py candidates [--updates 2000] [--steps 4000]
        env steps/s of the baku DMC env (action repeat 2, random actions, no rendering) per task, and
        updates/s (batch 256, 2x256 MLPs, 1 torch thread) of baku.experts' n-step DDPG and of
        stable-baselines3's SAC (if importable; PYTHONPATH may point at a scratch install) on cartpole_swingup.
        Run it under the machine lock: flock /tmp/baku-heavy.lock python benchmarks/dmc.py candidates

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


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    sub = p.add_subparsers(dest="cmd", required=True)
    c = sub.add_parser("candidates")
    c.add_argument("--updates", type=int, default=2000)
    c.add_argument("--steps", type=int, default=4000)
    args = p.parse_args(argv)
    res = candidates(args)
    path = Path(__file__).parent / "results" / "dmc_candidates.json"
    path.parent.mkdir(exist_ok=True)
    path.write_text(json.dumps(res, indent=1))
    print(json.dumps(res, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
