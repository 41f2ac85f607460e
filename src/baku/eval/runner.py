"""Parallel closed-loop evaluation of a checkpoint in its simulated suite.

Protocol (documented in docs/evaluation.md; Meta-World specifics in docs/metaworld.md):

- **Suites.** Every simulated suite of ``baku.suites`` (Meta-World, LIBERO); the suite gives
  the default episodes per task (``Suite.default_episodes``), the longest allowed horizon
  (``max_horizon``), the cameras its envs render (``cameras_for``) and how many envs one
  process may hold (``envs_per_process``; LIBERO 1: one robosuite render context per process).
- **Tasks.** The checkpoint's trained tasks: the dataset's ``tasks_info`` names whose
  instruction the checkpoint knows (several LIBERO-90 tasks share one instruction, so a map
  instruction -> task would lose some); without ``tasks_info``, the suite's tasks of each
  instruction (an instruction of several tasks is an error asking for ``--tasks``).
- **Episodes.** ``episodes`` per task; episode ``k`` of every task starts from evaluation
  seed ``1e9 + seed_offset + k`` (``baku.suites.base.EVAL_SEEDS``), disjoint from every
  demonstration seed ([0, 1e6)). The same seeds for every checkpoint: paired comparisons.
  (LIBERO maps the seed to one of the task's 50 fixed initial states, seed mod 50.)
- **Horizon.** The task's horizon (Meta-World: the reference's 125 or 175 env steps, one
  policy decision per step), or ``horizon`` for every task.
- **Success rule** (``baku.eval.outcome``). Meta-World's ``info["success"]`` is recomputed
  every step (not sticky). ``any`` (default): the episode succeeds if the flag is set at any
  step, and ends there (Meta-World's own evaluation does this). ``last``: it succeeds only if
  the flag is set at the final step of the full horizon (what the authors' eval script
  reads); every episode runs to its horizon, so the report gives both rules' rates from the
  same episodes (``by_rule``), the deciding one as ``rate`` / ``mean``.
- **Render settings** are taken from the training dataset's metadata and cannot differ.
- **Sharding** (``shard=(K, N)``, ``baku.eval.shard``): only the pairs (task, k) with pair
  index mod N == K run; the parts merge into the report of an unsharded run.
- **Exact (per-env) inference** (``exact``; default on for sharded runs and suites of one env
  per process): the policy runs on each env's observation alone (a batch of 1) with the torch
  RNG seeded from the task, episode seed and step, so an episode's actions do not depend on which
  other episodes share the batch (CPU kernels round differently at different batch sizes, by
  ~1e-7, enough to change a rollout now and then; sampling heads would draw other noise).
  Off, the policy is batched over a worker's envs (faster: ~3x less inference time at 10 envs).
- **Return-scored suites** (``Metric.NORMALIZED_RETURN``, DMC): no success flag; every episode runs
  its horizon, its return (the sum of ``info["reward"]``) is recorded per episode and the report
  gives the normalized return (return / ``suite.return_scale``, 1000 for DMC) per task with a 95%
  Student-t interval, and the suite mean (``baku.eval.stats.summarize_returns``).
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
import zlib
from pathlib import Path
from typing import Any

import numpy as np

from baku.eval.outcome import EpisodeOutcome
from baku.eval.plan import (IMAGE_SIZES, EvalConfig, checkpoint_suite, env_slots,  # noqa: F401
                            goal_provider, plan, trained_tasks)
from baku.eval.report import collate
from baku.eval.shard import parse_shard, shard_pairs, weights_hash
from baku.suites.base import SuiteError, eval_seed


def evaluate_policy(policy, cfg: EvalConfig) -> dict[str, Any]:
    """Run the protocol above; returns the results dict (see ``baku.eval.report``)."""
    import torch
    from tqdm import tqdm

    from baku.eval.report import VideoWriter
    from baku.eval.workers import LocalWorker, ProcessWorker, WorkerError

    p = plan(policy, cfg)
    by_return = p.metric.returns
    shard = parse_shard(cfg.shard)
    exact = cfg.exact if cfg.exact is not None else (shard is not None or
                                                     p.suite_def.envs_per_process == 1)
    if shard is not None and not exact:
        raise SuiteError("sharded evaluation uses exact (per-env) inference, so that the merged numbers equal an "
                         "unsharded run's; drop --no-exact")
    goals = goal_provider(policy, cfg, p.tasks)
    pairs = shard_pairs(p.tasks, p.episodes, shard)
    if not pairs:
        raise SuiteError(f"shard {shard[0]}/{shard[1]} holds no episode: only {p.episodes * len(p.tasks)} "
                         "(task, episode) pairs; use fewer shards")
    jobs = [(t, k, eval_seed(cfg.seed_offset + k)) for t, k in pairs]
    n_slots, n_workers = env_slots(p.suite_def, cfg, len(jobs))
    torch.set_num_threads(cfg.threads or (1 if n_workers else max(1, os.cpu_count() or 1)))
    if cfg.ensemble:
        policy.mode = cfg.ensemble
    policy.reset(num_envs=n_slots)
    # State policies need no images: only their recorded episodes render, for the video.
    images = bool(policy.model.cameras)
    args = (p.suite, p.image_size, p.render, p.camera, images, cfg.video_size, p.starts)
    groups = [list(range(n_slots))] if n_workers <= 1 else [list(range(n_slots))[i::n_workers]
                                                             for i in range(n_workers)]
    videos = VideoWriter(Path(cfg.out) / "videos", fps=min(30.0, policy.spec.fps or 30.0),
                         score=by_return) if cfg.out and cfg.videos > 0 else None
    workers: list = []
    results: dict[str, list[dict]] = {t: [] for t in p.tasks}
    queue = list(reversed(jobs))
    slot_job: dict[int, dict] = {}
    t_start, env_steps = time.perf_counter(), 0
    desc = f"eval {p.suite}" + (f" shard {shard[0]}/{shard[1]}" if shard else "")
    # tqdm's own fields give elapsed<ETA and episodes/s; the postfix adds success so far and env steps/s.
    bar = tqdm(total=len(jobs), desc=desc, unit="ep", disable=not cfg.progress, dynamic_ncols=True)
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
            slot_job[slot] = {"task": task, "k": k, "seed": seed, "t": 0, "return": 0.0,
                              "outcome": EpisodeOutcome(cfg.success, p.horizons[task]),
                              "video": videos is not None and k < cfg.videos, "frames": []}
            if goals is not None:  # the episode's demonstration, drawn from its evaluation seed
                slot_job[slot]["goal_episode"] = goals.reset(slot, task, seed=seed)
            policy.reset(env_ids=[slot])
            return ("reset", slot, task, seed, slot_job[slot]["video"])

        shown = [0.0]

        def postfix(force: bool = False) -> None:
            # env steps/s between episode ends too: a LIBERO episode is minutes on a small machine
            now = time.perf_counter()
            if not cfg.progress or (not force and now - shown[0] < 2.0):
                return
            shown[0] = now
            done = sum(len(v) for v in results.values())
            key, scale = ("return", p.return_scale) if by_return else ("success", 1.0)
            wins = sum(r[key] for v in results.values() for r in v) / scale
            bar.set_postfix(**{"success" if key == "success" else "norm_return": f"{wins / done:.2f}" if done else "-"},
                            steps_s=f"{env_steps / (now - t0):.0f}")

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
                for slot, obs, ok, reward in replies:
                    j = slot_job[slot]
                    if j["video"]:
                        j["frames"].append(next(iter(obs["images"].values())))
                    if j["t"] > 0:  # a step reply (a reset's ok is not a step's flag)
                        env_steps += 1
                        j["outcome"].record(ok)
                        j["return"] += reward
                    if j["outcome"].done:
                        _finish(j, results, videos)
                        bar.update(1)
                        postfix(force=True)
                        nxt = start(slot)
                        if nxt is not None:
                            cmds.append(nxt)
                        continue
                    act_slots.append(slot)
                    act_obs.append(obs)
                if act_slots:
                    batch = {"images": {k: np.stack([o["images"][k] for o in act_obs]) for k in act_obs[0]["images"]}
                             if images else {},  # a state policy's video frames are not its input
                             "proprio": np.stack([o["proprio"] for o in act_obs]),
                             "state": np.stack([o["state"] for o in act_obs]),
                             "instruction": [o["instruction"] for o in act_obs]}
                    if goals is not None:  # [N, V, H, W, 3]: each env's goal at its own step
                        g = np.stack([goals.goal(s, slot_job[s]["t"]) for s in act_slots])
                        batch["goal_images"] = {c: g[:, i] for i, c in enumerate(goals.cameras)}
                    if exact:  # one env at a time, the RNG a function of (episode seed, step)
                        actions = []
                        for i, s in enumerate(act_slots):
                            j = slot_job[s]
                            torch.manual_seed(_row_seed(j["task"], j["seed"], j["t"]))
                            actions.append(policy.act(_row(batch, i), env_ids=[s])[0])
                    else:
                        actions = policy.act(batch, env_ids=act_slots)
                    for slot, a in zip(act_slots, actions):
                        slot_job[slot]["t"] += 1
                        cmds.append(("step", slot, a))
                pending[wi] = bool(cmds)
                if cmds:
                    w.send(cmds)
                postfix()
    finally:
        bar.close()
        for w in workers:
            w.close()
    wall = time.perf_counter() - t0
    timing = {"wall_s": wall, "env_steps": env_steps, "steps_per_s": env_steps / wall if wall else 0.0,
              "episodes_per_min": 60 * len(jobs) / wall if wall else 0.0, "workers": n_workers, "envs": n_slots,
              "startup_s": t0 - t_start, "rendered": bool(policy.model.cameras),
              "threads": torch.get_num_threads(), "runtime": getattr(policy, "runtime", "torch")}
    goal = None if goals is None else {"prompt": policy.cfg.model.prompt,
                                       "goal_k": goals.k if goals.mode == "intermediate_goal" else None}
    settings = {"suite": p.suite, "tasks": p.tasks, "episodes": p.episodes, "seed_offset": cfg.seed_offset,
                "horizons": p.horizons, "success": cfg.success, "ensemble": policy.mode, "render": p.render,
                "image_size": p.image_size, "camera": p.camera, "starts": p.starts, "goal": goal,
                "inference": "exact" if exact else "batched", "instructions": p.instructions,
                "metric": p.metric.setting, "return_scale": p.return_scale}
    head = {"checkpoint": policy.meta.get("path"), "step": policy.meta.get("step"), "suite": p.suite,
            "weights_sha256": weights_hash(policy.meta.get("path")), "ensemble": policy.mode}
    out = collate(head, settings, results, timing)
    if goals is not None:
        out["goals"] = {**goal, "dataset": str(goals.store.root)}
    if shard is not None:
        out["shard"] = {"index": shard[0], "count": shard[1], "pairs": [[t, k] for t, k in pairs]}
    return out


def _row_seed(task: str, seed: int, t: int) -> int:
    """The torch seed of one env's policy call: a function of its task, episode seed and step alone."""
    return (zlib.crc32(task.encode()) * 1_000_000_007 + seed * 1_000_003 + t) % (2 ** 63)


def _row(batch: dict, i: int) -> dict:
    """Row ``i`` of a policy batch, as a batch of one."""
    out = {}
    for k, v in batch.items():
        if isinstance(v, dict):
            out[k] = {c: a[i:i + 1] for c, a in v.items()}
        elif isinstance(v, list):
            out[k] = v[i:i + 1]
        else:
            out[k] = v[i:i + 1]
    return out


def _finish(j: dict, results: dict, videos) -> None:
    outcome = j["outcome"]
    row = {"episode": j["k"], "seed": j["seed"], **outcome.row(), "return": j["return"]}
    success = row["success"]
    if "goal_episode" in j:
        row["goal_episode"] = j["goal_episode"]
    if j["video"] and videos is not None and j["frames"]:
        row["video"] = videos.write(j["task"], j["k"], bool(success), j["frames"], score=j["return"])
    results[j["task"]].append(row)


def evaluate_checkpoint(ckpt_path: str | os.PathLike, tasks: list[str] | str | None = None,
                        episodes: int | None = None, out: str | os.PathLike | None = None, **kw) -> dict[str, Any]:
    """Load a checkpoint, evaluate it, write the report folder if ``out`` is given; returns results.

    Safe to call in a separate process during training (``baku.eval.background``); ``kw``
    are ``EvalConfig`` fields (workers, envs, horizon, success, videos, seed_offset, shard, exact, ...).
    A shard (``shard="K/N"``) writes ``out/shard-K-of-N.json`` instead of the report (``baku.eval.shard``).
    """
    from baku.eval.report import write_report
    from baku.eval.shard import write_part
    from baku.policy import Policy

    policy = Policy.from_checkpoint(ckpt_path)
    cfg = EvalConfig(tasks=tasks, episodes=episodes, out=str(out or ""), **kw)
    results = evaluate_policy(policy, cfg)
    if out:
        results["report"] = {"part": write_part(results, out)} if "shard" in results else write_report(results, out)
    return results
