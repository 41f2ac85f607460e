"""``baku experts dmc``: one DDPG expert per DMC task, resumable, several tasks in parallel processes.

Layout of the experts folder::

    EXPERTS/<task>/ckpt.safetensors   actor, critics, target, Adam moments, replay rows, torch RNG
                   state.json          env steps done, episodes, numpy RNG, evaluation history
                   expert.safetensors  the final actor (what ``baku collect dmc --experts`` loads)
                   expert.json         task, true widths, budget, final evaluation return, timings, sha256
    EXPERTS/summary.json              the final return per task (each run updates its own tasks)

Counting: the budget is in **env steps** (dm_control steps; the authors' "frames"), two per
policy step (action repeat 2); a 1000-env-step episode is 500 policy decisions and one update
follows every policy step after ``seed_steps`` of uniform random actions.

Resuming: a checkpoint is written at an episode boundary every ``eval_every`` env steps (after
that evaluation), so a re-run continues from the last one with the same replay rows, weights,
optimizer moments and random states. Seeds: training episodes reset from seeds 5e8 + episode,
expert evaluations from 6e8 + k: neither is a demonstration seed ([0, 1e6)) nor an evaluation
seed ([1e9, ...)).
"""

from __future__ import annotations

import json
import multiprocessing as mp
import os
import signal
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np

from baku.experts.expert_files import sha256

TRAIN_SEED0, EXPERT_EVAL_SEED0 = 500_000_000, 600_000_000

# Env steps per task: what a state-based DDPG/SAC needs to get near its plateau on DMC (DrQ-v2 and SAC
# papers' state curves). Measured here only for the short budgets in docs/dmc.md; the rest is literature.
DEFAULT_BUDGETS = {
    "cartpole_balance": 50_000, "cartpole_swingup": 200_000, "reacher_easy": 200_000, "reacher_hard": 500_000,
    "walker_stand": 500_000, "walker_walk": 500_000, "cheetah_run": 1_000_000, "walker_run": 1_000_000,
    "hopper_stand": 1_000_000, "quadruped_walk": 1_000_000, "quadruped_run": 2_000_000,
}


@dataclass
class ExpertConfig:
    tasks: list[str] | str = "paper"
    out: str = "experts/dmc"
    budgets: dict[str, int] = field(default_factory=dict)
    """Env steps per task (missing tasks: ``budget`` if set, else DEFAULT_BUDGETS)."""
    budget: int = 0
    """Env steps for every task without an entry in ``budgets`` (0 = DEFAULT_BUDGETS)."""
    seed_steps: int = 4000
    eval_every: int = 10_000
    eval_episodes: int = 5
    jobs: int = 1
    seed: int = 0
    replay_capacity: int = 1_000_000
    hidden: int = 256
    lr: float = 3e-4
    batch: int = 256
    nstep: int = 3
    std_steps: int = 0
    """Policy steps of the exploration-std decay (0 = a quarter of the budget's policy steps)."""
    update_every: int = 1
    """Policy steps per update (1: DrQ-v2's one update per policy step; 2 halves the compute)."""
    keep: str = "last"
    """Which actor becomes the expert: "last" (the final one, as DrQ-v2 demos) or "best" (the best evaluation)."""
    progress: bool = True

    def budget_for(self, task: str) -> int:
        return int(self.budgets.get(task) or self.budget or DEFAULT_BUDGETS.get(task, 1_000_000))


def evaluate(agent, env, episodes: int, seed0: int = EXPERT_EVAL_SEED0) -> list[float]:
    """Deterministic (mean-action) returns of ``episodes`` full episodes."""
    from baku.suites.dmc_tasks import HORIZON

    out = []
    for k in range(episodes):
        env.reset(seed0 + k)
        ret = 0.0
        for _ in range(HORIZON):
            _, _, info = env.step(agent.act(env.true_state))
            ret += info["reward"]
        out.append(ret)
    return out


def _save(folder: Path, agent, replay, state: dict) -> None:
    import torch
    from safetensors.torch import save_file

    tensors = {**agent.tensors(), **replay.tensors(), "torch_rng": torch.get_rng_state()}
    tmp = folder / ".ckpt.tmp.safetensors"
    save_file({k: v.contiguous() for k, v in tensors.items()}, str(tmp))
    os.replace(tmp, folder / "ckpt.safetensors")
    tmp = folder / ".state.tmp.json"
    tmp.write_text(json.dumps(state, indent=1))
    os.replace(tmp, folder / "state.json")


def train_task(cfg: ExpertConfig, task: str, position: int = 0) -> dict:
    """Train (or resume) one task's expert; returns its expert.json dict."""
    import torch
    from safetensors.torch import load_file, save_file
    from tqdm import tqdm

    from baku.experts.agent import AgentConfig, DDPGAgent
    from baku.experts.replay import NStepReplay
    from baku.suites import get_suite
    from baku.suites.dmc_tasks import ACTION_REPEAT, HORIZON

    suite = get_suite("dmc")
    task = suite.task(task).name
    s_dim, a_dim = suite.widths(task)
    budget = cfg.budget_for(task)
    folder = Path(cfg.out) / task
    folder.mkdir(parents=True, exist_ok=True)
    resuming = (folder / "state.json").exists() and (folder / "ckpt.safetensors").exists()
    saved = json.loads((folder / "state.json").read_text()) if resuming else None
    # A resumed expert keeps the exploration schedule it started with, whatever the new budget.
    std_steps = cfg.std_steps or (saved or {}).get("agent", {}).get("std_steps") or max(1, budget // ACTION_REPEAT // 4)
    acfg = AgentConfig(hidden=cfg.hidden, lr=cfg.lr, batch=cfg.batch, nstep=cfg.nstep, std_steps=std_steps)
    torch.manual_seed(cfg.seed)
    agent = DDPGAgent(s_dim, a_dim, acfg)
    # Room for every transition so far too: a re-run with a smaller budget than was trained must still load.
    rows = max(budget, saved["env_steps"] if saved else 0) // ACTION_REPEAT + 10
    replay = NStepReplay(s_dim, a_dim, min(cfg.replay_capacity, rows), acfg.nstep, acfg.gamma)
    rng = np.random.default_rng(cfg.seed)
    state = {"task": task, "env_steps": 0, "episodes": 0, "history": [], "train_s": 0.0, "agent": asdict(acfg)}
    if saved is not None:
        state = saved
        if state.get("agent", {}).get("hidden") != acfg.hidden:
            raise ValueError(f"{folder}: checkpoint has hidden={state['agent'].get('hidden')}, now {acfg.hidden}; "
                             "use the same settings or another --out")
        t = load_file(str(folder / "ckpt.safetensors"))
        agent.load_tensors(t)
        replay.load_tensors(t)
        torch.set_rng_state(t["torch_rng"])
        rng.bit_generator.state = state["np_rng"]
    env = suite.make_env(task, images=False)
    bar = tqdm(total=budget, initial=min(state["env_steps"], budget), desc=f"{task:17s}", unit="step",
               position=position, disable=not cfg.progress, dynamic_ncols=True, leave=True)
    last = state["history"][-1]["return"] if state["history"] else None
    if last is not None:
        bar.set_postfix(eval_return=f"{last:.0f}")
    losses: dict[str, float] = {}
    t0 = time.perf_counter()
    next_eval = (state["env_steps"] // cfg.eval_every + 1) * cfg.eval_every
    try:
        while state["env_steps"] < budget:
            env.reset(TRAIN_SEED0 + state["episodes"])
            s = env.true_state
            for t in range(HORIZON):
                step = state["env_steps"] // ACTION_REPEAT  # policy steps so far
                if state["env_steps"] < cfg.seed_steps:
                    a = rng.uniform(-1, 1, a_dim).astype(np.float32)
                else:
                    a = agent.act(s, step, explore=True)
                _, _, info = env.step(a)
                s2 = env.true_state
                replay.add(s, a, info["reward"], s2, last=info["last"] or t == HORIZON - 1)
                if state["env_steps"] >= cfg.seed_steps and step % cfg.update_every == 0:
                    losses = agent.update(replay.sample(acfg.batch, rng), step)
                state["env_steps"] += ACTION_REPEAT
                s = s2
            state["episodes"] += 1
            bar.update(min(state["env_steps"], budget) - bar.n)
            if state["env_steps"] >= next_eval or state["env_steps"] >= budget:
                rets = evaluate(agent, env, cfg.eval_episodes)
                last = float(np.mean(rets))
                state["history"].append({"env_steps": state["env_steps"], "return": last,
                                         "returns": [float(r) for r in rets], **losses})
                state["train_s"] += time.perf_counter() - t0
                t0 = time.perf_counter()
                state["np_rng"] = rng.bit_generator.state
                if last > state.get("best_return", float("-inf")):  # kept for keep="best"
                    save_file({k: v.contiguous() for k, v in agent.tensors().items() if k.startswith("actor.")},
                              str(folder / "best.safetensors"))
                    state["best_return"], state["best_env_steps"] = last, state["env_steps"]
                _save(folder, agent, replay, state)
                bar.set_postfix(eval_return=f"{last:.0f}", q=f"{losses.get('q', 0):.0f}")
                next_eval = (state["env_steps"] // cfg.eval_every + 1) * cfg.eval_every
    finally:
        bar.close()
    final = state["history"][-1] if state["history"] else {"return": None}
    if cfg.keep == "best" and (folder / "best.safetensors").exists():
        import shutil

        shutil.copyfile(folder / "best.safetensors", folder / "expert.safetensors")
        final = {"return": state["best_return"]}
    else:
        save_file({k: v.contiguous() for k, v in agent.tensors().items() if k.startswith("actor.")},
                  str(folder / "expert.safetensors"))
    info = {"task": task, "state_dim": s_dim, "action_dim": a_dim, "hidden": acfg.hidden, "budget": budget,
            "env_steps": state["env_steps"], "episodes": state["episodes"], "return": final["return"],
            "normalized_return": None if final["return"] is None else final["return"] / 1000.0,
            "train_s": state["train_s"], "history": state["history"], "learner": "ddpg-nstep (baku.experts.agent)",
            "keep": cfg.keep, "best_return": state.get("best_return"), "best_env_steps": state.get("best_env_steps"),
            "sha256": sha256(folder / "expert.safetensors")}
    (folder / "expert.json").write_text(json.dumps(info, indent=1))
    env.close()
    return info


def _job(args) -> dict:
    cfg, task, pos = args
    os.environ.setdefault("OMP_NUM_THREADS", "1")
    import torch

    torch.set_num_threads(1)
    return train_task(cfg, task, pos)


def _exit_on_sigterm(signum, frame):
    raise SystemExit(128 + signum)


def train_experts(cfg: ExpertConfig) -> dict[str, dict]:
    """Train every task (``cfg.jobs`` at a time, each in its own process); writes summary.json."""
    from baku.suites import get_suite

    tasks = get_suite("dmc").resolve_tasks(cfg.tasks)
    cfg.tasks = tasks
    Path(cfg.out).mkdir(parents=True, exist_ok=True)
    results: dict[str, dict] = {}
    if cfg.jobs <= 1:
        import torch

        torch.set_num_threads(1)
        for t in tasks:
            results[t] = train_task(cfg, t)
    else:
        ctx = mp.get_context("spawn")
        # `kill PID` must not leave the workers training on, writing into the folder a re-run resumes
        # from: SIGTERM unwinds the with-block, whose exit terminates the pool.
        try:
            previous = signal.signal(signal.SIGTERM, _exit_on_sigterm)
        except ValueError:  # not the main thread (a library caller): signals are not ours to take
            previous = None
        try:
            from baku.lifetime import exit_with_parent  # and `kill -9 PID`: the kernel stops them

            with ctx.Pool(min(cfg.jobs, len(tasks)), initializer=exit_with_parent) as pool:
                for info in pool.imap_unordered(_job, [(cfg, t, i) for i, t in enumerate(tasks)]):
                    results[info["task"]] = info
        finally:
            if previous is not None:
                signal.signal(signal.SIGTERM, previous)
    # Experts are often trained a few tasks per run into one folder: keep the other tasks' lines.
    summary_path = Path(cfg.out) / "summary.json"
    summary = json.loads(summary_path.read_text()) if summary_path.exists() else {}
    keys = ("return", "normalized_return", "env_steps", "train_s")
    summary.update({t: {k: results[t][k] for k in keys} for t in tasks})
    summary_path.write_text(json.dumps(summary, indent=1))
    return {t: results[t] for t in tasks}
