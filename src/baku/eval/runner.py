"""Parallel closed-loop evaluation of a checkpoint in its simulated suite.

Protocol (documented in docs/metaworld.md):

- **Episodes.** ``episodes`` per task; episode ``k`` of every task starts from evaluation
  seed ``1e9 + seed_offset + k`` (``baku.suites.base.EVAL_SEEDS``), disjoint from every
  demonstration seed ([0, 1e6)). The same seeds for every checkpoint: paired comparisons.
- **Horizon.** The task's horizon (Meta-World: the reference's 125 or 175 env steps, one
  policy decision per step), or ``horizon`` for every task.
- **Success rule** (``baku.eval.outcome``). Meta-World's ``info["success"]`` is recomputed
  every step (not sticky). ``any`` (default): the episode succeeds if the flag is set at any
  step, and ends there (Meta-World's own evaluation does this). ``last``: it succeeds only if
  the flag is set at the final step of the full horizon (what the authors' eval script
  reads); every episode runs to its horizon, so the report gives both rules' rates from the
  same episodes (``by_rule``), the deciding one as ``rate`` / ``mean``.
- **Render settings** are taken from the training dataset's metadata and cannot differ.
- **Goal images** (``model.prompt=goal|intermediate_goal``): at each episode start a
  ``baku.goals.GoalProvider`` chooses one held-out demonstration of the task, drawn with the
  episode's evaluation seed (reproducible); every policy call gets each env's goal frame for
  its own step index. The demonstration's episode id is recorded per episode (``goal_episode``).

Mechanics: env worker processes own envs and renderers (``baku.eval.workers``); this
process batches the policy over every slot of a worker at once, with per-env temporal
ensembling (``policy.reset(env_ids=[slot])`` at each episode start), and pipelines the
workers so rendering and inference overlap.
"""

from __future__ import annotations

import os
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from baku.eval.outcome import RULES, EpisodeOutcome, rule_summaries
from baku.eval.stats import summarize
from baku.suites.base import SuiteError, eval_seed

SIMULATED = ("metaworld",)


@dataclass
class EvalConfig:
    tasks: list[str] | str | None = None
    """Task names or a task set; None = every task the checkpoint was trained on."""
    episodes: int = 10
    workers: int = 1
    """Env worker processes (0 = envs in this process)."""
    envs: int = 0
    """Parallel env slots in all (0 = min(total episodes, 10))."""
    horizon: int = 0
    """Episode length for every task (0 = each task's own horizon)."""
    success: str = "any"
    """'any' (success at any step, episode ends there) or 'last' (success at the final step; every episode
    runs to its horizon and both rules are reported). See ``baku.eval.outcome``."""
    videos: int = 2
    """Episodes per task saved as MP4 (the first ones; needs ``out``)."""
    seed_offset: int = 0
    threads: int = 0
    """Torch threads for inference (0 = 1 when workers render in other processes, else all cores)."""
    out: str = ""
    progress: bool = True
    ensemble: str | None = None
    """Override the checkpoint's temporal-ensembling mode (exp / open_loop / first)."""
    dataset: str | None = None
    """Dataset holding the demonstrations for goal images (goal-conditioned policies; None = the
    checkpoint's recorded dataset)."""
    extra: dict = field(default_factory=dict)


def checkpoint_suite(policy) -> tuple[str, dict]:
    """(suite name, dataset info) of a policy; SuiteError if it is not from a simulated suite."""
    suite = policy.cfg.suite
    info = (policy.meta.get("dataset") or {}).get("info") or {}
    suite = info.get("suite", suite) if suite in ("custom", "") else suite
    if suite not in SIMULATED:
        raise SuiteError(f"checkpoint {policy.meta.get('path')} was trained on suite {suite!r}; baku eval runs "
                         f"simulated suites: {', '.join(SIMULATED)} (use the suite's own tools for others)")
    return suite, info


def plan(policy, cfg: EvalConfig) -> dict[str, Any]:
    """Resolve suite, tasks, horizons and render settings from the checkpoint and ``cfg``."""
    from baku.suites import get_suite

    suite_name, info = checkpoint_suite(policy)
    suite = get_suite(suite_name)
    by_instr = {v["instruction"]: k for k, v in (info.get("tasks_info") or {}).items()}
    by_instr = by_instr or suite.instruction_to_task()
    trained = [by_instr[i] for i in policy.spec.instructions if i in by_instr]
    if not trained:
        raise SuiteError(f"none of the checkpoint's instructions belong to {suite_name} tasks: "
                         f"{policy.spec.instructions}")
    tasks = trained if cfg.tasks in (None, "", []) else suite.resolve_tasks(cfg.tasks)
    unknown = [t for t in tasks if t not in trained]
    if unknown:
        raise SuiteError(f"the checkpoint was not trained on {', '.join(unknown)}; its tasks: {', '.join(trained)}")
    if cfg.episodes < 1:
        raise SuiteError("--episodes must be >= 1")
    if cfg.success not in RULES:
        raise SuiteError(f"success rule {cfg.success!r}: choose 'any' or 'last'")
    if not 0 <= cfg.horizon <= 500:
        raise SuiteError("--horizon must be in [1, 500] (Meta-World truncates at 500 steps), or 0 for per-task")
    image_size = int(info.get("image_size") or policy.spec.image_size)
    if policy.spec.image_size and image_size != policy.spec.image_size:
        raise SuiteError(f"dataset images are {image_size}px but the policy expects {policy.spec.image_size}px")
    horizons = {t: cfg.horizon or suite.task(t).horizon for t in tasks}
    return {"suite": suite_name, "suite_obj": suite, "tasks": tasks, "horizons": horizons,
            "render": info.get("render", "fast"), "image_size": image_size, "camera": info.get("camera_override"),
            "instructions": {t: suite.task(t).instruction for t in tasks}}


def goal_provider(policy, cfg: EvalConfig, tasks: list[str]):
    """A GoalProvider for a goal-conditioned policy (None for text prompts); DatasetError, one line,
    naming the checkpoint and ``--dataset``, if its demonstrations cannot be read."""
    if policy.cfg.model.prompt == "text":
        return None
    from baku.data.store import DatasetError
    from baku.goals import GoalProvider

    where = (f"checkpoint {policy.meta.get('path')} is conditioned on {policy.cfg.model.prompt} images and takes "
             "them from its training demonstrations")
    hint = "pass the dataset with --dataset PATH (EvalConfig.dataset)"
    try:
        goals = GoalProvider.from_policy(policy, dataset=cfg.dataset)
    except DatasetError as e:
        raise DatasetError(f"{where}: {e}; {hint}") from None
    missing = [f"images.{c}" for c in goals.cameras if f"images.{c}" not in goals.store.keys]
    size = goals.store.info.get("image_size")
    if missing or (size and policy.spec.image_size and int(size) != policy.spec.image_size):
        raise DatasetError(f"{where}: {goals.store.root} does not fit it ("
                           f"{'no ' + missing[0] if missing else f'{size}px images'}); {hint}")
    absent = [t for t in tasks if not goals.has_task(t)]
    if absent:
        raise DatasetError(f"{where}: {goals.store.root} holds no demonstration of {', '.join(absent)}; {hint}")
    return goals


def evaluate_policy(policy, cfg: EvalConfig) -> dict[str, Any]:
    """Run the protocol above; returns the results dict (see ``baku.eval.report``)."""
    import torch
    from tqdm import tqdm

    from baku.eval.report import VideoWriter
    from baku.eval.workers import LocalWorker, ProcessWorker, WorkerError

    p = plan(policy, cfg)
    goals = goal_provider(policy, cfg, p["tasks"])
    jobs = [(t, k, eval_seed(cfg.seed_offset + k)) for t in p["tasks"] for k in range(cfg.episodes)]
    n_slots = max(1, min(len(jobs), cfg.envs or 10))
    n_workers = max(0, min(cfg.workers, n_slots))
    torch.set_num_threads(cfg.threads or (1 if n_workers else max(1, os.cpu_count() or 1)))
    if cfg.ensemble:
        policy.mode = cfg.ensemble
    policy.reset(num_envs=n_slots)
    # State policies need no images: skip rendering (and videos) entirely.
    images = bool(policy.model.cameras)
    args = (p["suite"], p["image_size"], p["render"], p["camera"], images)
    groups = [list(range(n_slots))] if n_workers <= 1 else [list(range(n_slots))[i::n_workers]
                                                             for i in range(n_workers)]
    videos = VideoWriter(Path(cfg.out) / "videos", fps=min(30.0, policy.spec.fps or 30.0)) if cfg.out and \
        cfg.videos > 0 and images else None
    workers: list = []
    results: dict[str, list[dict]] = {t: [] for t in p["tasks"]}
    queue = list(reversed(jobs))
    slot_job: dict[int, dict] = {}
    t_start, env_steps = time.perf_counter(), 0
    bar = tqdm(total=len(jobs), desc=f"eval {p['suite']}", unit="ep", disable=not cfg.progress, dynamic_ncols=True)
    try:
        try:
            workers = [(LocalWorker if n_workers == 0 else ProcessWorker)(*args) for _ in groups]
        except WorkerError as e:
            raise (SuiteError if e.user else RuntimeError)(str(e)) from None
        t0 = time.perf_counter()  # rates exclude worker start-up (imports, env construction)

        def start(slot: int) -> tuple | None:
            if not queue:
                slot_job.pop(slot, None)
                return None
            task, k, seed = queue.pop()
            slot_job[slot] = {"task": task, "k": k, "seed": seed, "t": 0,
                              "outcome": EpisodeOutcome(cfg.success, p["horizons"][task]),
                              "video": videos is not None and k < cfg.videos, "frames": []}
            if goals is not None:  # the episode's demonstration, drawn from its evaluation seed
                slot_job[slot]["goal_episode"] = goals.reset(slot, task, seed=seed)
            policy.reset(env_ids=[slot])
            return ("reset", slot, task, seed)

        pending = []
        for w, slots in zip(workers, groups):
            cmds = [c for c in (start(s) for s in slots) if c is not None]
            w.send(cmds)
            pending.append(bool(cmds))
        while any(pending):
            for wi, w in enumerate(workers):
                if not pending[wi]:
                    continue
                try:
                    replies = w.recv()
                except WorkerError as e:
                    raise (SuiteError if e.user else RuntimeError)(str(e)) from None
                cmds, act_slots, act_obs = [], [], []
                for slot, obs, ok in replies:
                    j = slot_job[slot]
                    if j["video"]:
                        j["frames"].append(next(iter(obs["images"].values())))
                    if j["t"] > 0:  # a step reply (a reset's ok is not a step's flag)
                        env_steps += 1
                        j["outcome"].record(ok)
                    if j["outcome"].done:
                        _finish(j, results, videos)
                        bar.update(1)
                        done = sum(len(v) for v in results.values())
                        bar.set_postfix(success=f"{sum(r['success'] for v in results.values() for r in v) / done:.2f}",
                                        steps_s=f"{env_steps / (time.perf_counter() - t0):.0f}")
                        nxt = start(slot)
                        if nxt is not None:
                            cmds.append(nxt)
                        continue
                    act_slots.append(slot)
                    act_obs.append(obs)
                if act_slots:
                    batch = {"images": {k: np.stack([o["images"][k] for o in act_obs]) for k in act_obs[0]["images"]},
                             # (an empty dict for state policies)
                             "proprio": np.stack([o["proprio"] for o in act_obs]),
                             "state": np.stack([o["state"] for o in act_obs]),
                             "instruction": [o["instruction"] for o in act_obs]}
                    if goals is not None:  # [N, V, H, W, 3]: each env's goal at its own step
                        g = np.stack([goals.goal(s, slot_job[s]["t"]) for s in act_slots])
                        batch["goal_images"] = {c: g[:, i] for i, c in enumerate(goals.cameras)}
                    actions = policy.act(batch, env_ids=act_slots)
                    for slot, a in zip(act_slots, actions):
                        slot_job[slot]["t"] += 1
                        cmds.append(("step", slot, a))
                pending[wi] = bool(cmds)
                if cmds:
                    w.send(cmds)
    finally:
        bar.close()
        for w in workers:
            w.close()
    wall = time.perf_counter() - t0
    out = _collate(policy, p, cfg, results, wall, env_steps, n_workers, n_slots, t0 - t_start)
    if goals is not None:
        out["goals"] = {"prompt": policy.cfg.model.prompt, "dataset": str(goals.store.root),
                        "goal_k": goals.k if goals.mode == "intermediate_goal" else None}
    return out


def _finish(j: dict, results: dict, videos) -> None:
    outcome = j["outcome"]
    row = {"episode": j["k"], "seed": j["seed"], **outcome.row()}
    success = row["success"]
    if "goal_episode" in j:
        row["goal_episode"] = j["goal_episode"]
    if j["video"] and videos is not None and j["frames"]:
        row["video"] = videos.write(j["task"], j["k"], bool(success), j["frames"])
    results[j["task"]].append(row)


def _collate(policy, p: dict, cfg: EvalConfig, results: dict, wall: float, env_steps: int, n_workers: int,
             n_slots: int, startup: float) -> dict[str, Any]:
    per_task = {}
    for t in p["tasks"]:
        rows = sorted(results[t], key=lambda r: r["episode"])
        per_task[t] = {**summarize([r["success"] for r in rows]), "instruction": p["instructions"][t],
                       "horizon": p["horizons"][t], "mean_length": float(np.mean([r["length"] for r in rows])),
                       "by_rule": rule_summaries(rows, cfg.success, summarize), "episodes_detail": rows}
    every_row = [r for t in p["tasks"] for r in results[t]]
    everything = [r["success"] for r in every_row]
    n_eps = len(everything)
    return {
        "checkpoint": policy.meta.get("path"), "step": policy.meta.get("step"), "suite": p["suite"],
        "success_rule": cfg.success, "by_rule": rule_summaries(every_row, cfg.success, summarize),
        "episodes_per_task": cfg.episodes, "render": p["render"],
        "image_size": p["image_size"], "seeds": f"eval seeds 1e9 + {cfg.seed_offset} + k, k < {cfg.episodes}",
        "ensemble": policy.mode, "tasks": per_task, "mean": summarize(everything),
        "timing": {"wall_s": wall, "env_steps": env_steps, "steps_per_s": env_steps / wall if wall else 0.0,
                   "episodes_per_min": 60 * n_eps / wall if wall else 0.0, "workers": n_workers, "envs": n_slots,
                   "startup_s": startup, "rendered": bool(policy.model.cameras)},
    }


def evaluate_checkpoint(ckpt_path: str | os.PathLike, tasks: list[str] | str | None = None, episodes: int = 10,
                        out: str | os.PathLike | None = None, **kw) -> dict[str, Any]:
    """Load a checkpoint, evaluate it, write the report folder if ``out`` is given; returns results.

    Safe to call in a separate process during training (``baku.eval.background``); ``kw``
    are ``EvalConfig`` fields (workers, envs, horizon, success, videos, seed_offset, ...).
    """
    from baku.eval.report import write_report
    from baku.policy import Policy

    policy = Policy.from_checkpoint(ckpt_path)
    cfg = EvalConfig(tasks=tasks, episodes=episodes, out=str(out or ""), **kw)
    results = evaluate_policy(policy, cfg)
    if out:
        results["report"] = write_report(results, out)
    return results
