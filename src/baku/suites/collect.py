"""Scripted-expert demonstration collection into a baku dataset store.

Each task's demonstrations come from consecutive demonstration seeds 0, 1, 2, ... (the
seed fixes the initial object/goal positions). An episode runs the expert until the
suite reports success (plus ``tail`` more steps, so the policy also sees what to do once
the task is done: the expert's own actions, or with ``after_success="hold"`` the suite's hold
action, since several Meta-World experts push on past the goal and lose the success by the
horizon), within the task's evaluation horizon; failed attempts are dropped and
counted, and the expert's success rate per task is stored in the dataset metadata.

Resuming: the dataset is built in ``<out>.partial``; a re-run with the same arguments
continues it. Kept episodes record their seed, so each task resumes at the seed after
its last kept one (the expert and physics are deterministic given the seed, so seeds
between a kept one and an interruption would only fail again).

Parallelism: tasks are handed to worker processes, each with its own environment and
renderer; the main process is the only writer. On 2 cores, more than one rendering
worker rarely helps (Mesa llvmpipe already uses both cores): measure with ``--workers``.
"""

from __future__ import annotations

import json
import multiprocessing as mp
import os
import queue
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from baku.data.store import DatasetWriter, Episode
from baku.experts.expert_files import SHIPPED
from baku.suites import get_suite
from baku.suites.base import SuiteEnv, SuiteError, demo_seed

SETTINGS_KEYS = ("suite", "render", "image_size", "camera_override", "tail", "after_success", "images", "starts",
                 "action_noise")
AFTER_SUCCESS = ("expert", "hold")
# What a dataset written before a setting was recorded was collected with (the defaults of that time).
UNRECORDED = {"tail": 5, "after_success": "expert"}


@dataclass
class CollectConfig:
    suite: str = "metaworld"
    tasks: list[str] = field(default_factory=list)
    demos: int = 35
    """Successful demonstrations to keep per task (paper: 35)."""
    image_size: int = 84
    out: str = ""
    workers: int = 1
    """1 = collect in this process; N > 1 = N worker processes."""
    render: str = "fast"
    camera: str | None = None
    """Override the per-task camera for every task (None = the suite's choice per task)."""
    tail: int | None = None
    """Steps recorded after the first success (None: a resumed dataset's own, else ``Suite.collect_tail``)."""
    after_success: str | None = None
    """What those steps record: ``expert`` (the scripted expert's actions) or ``hold`` (the suite's
    ``hold_action``: on Meta-World the hand kept still with its gripper command). None: a resumed dataset's own,
    else ``Suite.collect_after_success``."""
    max_attempts: int = 0
    """Give up on a task after this many attempts (0 = 3 x demos + 10)."""
    images: bool = True
    """Render camera images (False: a state-only dataset, ~20x faster to collect)."""
    starts: str | None = None
    """Start-state protocol of suites that have several (Meta-World: ``random`` / ``benchmark``; None = the
    suite's first, ``random``); recorded in the dataset, and evaluation of its policies uses it too."""
    experts: str = ""
    """RL experts for suites without scripted ones (DMC): ``"shipped"`` (baku's own, in the package; also
    when empty) or the folder of ``baku experts dmc --out``."""
    action_noise: float = 0.0
    """Std of Gaussian noise added to the action the env executes (over the task's true action width, clipped
    to [-1, 1]); the recorded action stays the expert's own for the state it saw. The demonstrations then
    visit states a little off the expert's path, labelled with how the expert recovers from them (DART,
    Laskey et al. 2017). 0 = the expert's actions executed as they are."""


def expert_steps(env, seed: int, horizon: int, hold: bool = False, noise: float = 0.0):
    """The expert's rollout from ``seed``: yields (t, obs, action float32[A], success, info) per step, ``obs``
    being the observation the action was chosen on. Stop iterating to end it early.

    ``hold``: every step after the first success applies ``env.hold_action`` of the expert's action at that
    success instead of asking the expert. ``noise``: the env executes the action plus N(0, noise²) on its
    first ``env.action_dim`` entries (clipped to [-1, 1], drawn from a generator seeded by ``seed``); the
    yielded action is the expert's own."""
    obs = env.reset(seed)
    held = None
    rng = np.random.default_rng(seed) if noise > 0 else None
    for t in range(horizon):
        a = env.expert_action() if held is None else held
        executed = a
        if rng is not None:
            executed = np.array(a, dtype=np.float32, copy=True)
            k = int(getattr(env, "action_dim", executed.shape[-1]))
            executed[:k] = np.clip(executed[:k] + noise * rng.standard_normal(k), -1.0, 1.0)
        nxt, ok, info = env.step(executed)
        yield t, obs, a, ok, info
        if ok and hold and held is None:
            held = np.asarray(env.hold_action(a), np.float32)
        obs = nxt


def _run_episode(env, seed: int, horizon: int, tail: int, full: bool = False,
                 hold: bool = False, noise: float = 0.0) -> tuple[Episode | None, int]:
    """Roll out the expert from ``seed`` (``expert_steps``); returns (episode or None if it failed, steps).

    ``full`` (RL experts of return-scored suites, DMC): no success rule; the whole horizon is recorded and
    kept, with the rewards, the return and the task's true state / action widths in the episode's meta."""
    frames, proprio, state, actions, rewards = [], [], [], [], []
    success_at = -1
    for t, obs, a, ok, info in expert_steps(env, seed, horizon, hold, noise):
        frames.append(obs["images"])
        proprio.append(obs["proprio"])
        state.append(obs["state"])
        actions.append(a)
        rewards.append(float(info.get("reward", 0.0)))
        if ok and success_at < 0:
            success_at = t
        if not full and success_at >= 0 and t >= success_at + tail:
            break
    steps = len(actions)
    if success_at < 0 and not full:
        return None, steps
    images = {cam: np.stack([f[cam] for f in frames]) for cam in frames[0]}  # {} for state-only
    meta = {"seed": int(seed), "success_step": int(success_at), "camera": env.camera}
    if getattr(env, "variation", None) is not None:  # Meta-World benchmark starts: which of the 50 starts
        meta["variation"] = int(env.variation)
    if full:
        meta.update({"return": float(sum(rewards)), "state_dim": int(env.state_dim),
                     "action_dim": int(env.action_dim)})
    ep = Episode(actions=np.stack(actions).astype(np.float32), instruction=env.task.instruction, images=images,
                 proprio=np.stack(proprio) if proprio[0].size else None,  # DMC: no proprio (empty)
                 state=np.stack(state), task=env.task.name, meta=meta,
                 rewards=np.asarray(rewards, np.float32)[:, None] if full else None)
    return ep, steps


def recorded_settings(out: str) -> dict[str, Any]:
    """The collection settings recorded in the dataset at ``out`` (or its ``.partial``), {} if there is none."""
    for root in (Path(out), Path(out).with_name(Path(out).name + ".partial")):
        meta = root / "meta.json"
        if meta.exists():
            try:
                return dict(json.loads(meta.read_text()).get("info", {}))
            except (OSError, ValueError) as e:
                raise SuiteError(f"{meta}: unreadable dataset metadata ({e}); use another --out") from None
    return {}


def resolve_tail(cfg: CollectConfig, suite) -> None:
    """Fill ``cfg.tail`` / ``cfg.after_success`` left None: what a dataset being resumed was collected with
    (so that re-running the same command continues it across a change of default), else the suite's default."""
    recorded = recorded_settings(cfg.out) if cfg.out else {}
    if cfg.tail is None:
        cfg.tail = int(recorded.get("tail", UNRECORDED["tail"])) if recorded else suite.collect_tail
    if cfg.after_success is None:
        cfg.after_success = (recorded.get("after_success", UNRECORDED["after_success"]) if recorded
                             else suite.collect_after_success)


def _task_jobs(cfg: CollectConfig, suite, existing: list[dict]) -> list[dict]:
    jobs = []
    for task in cfg.tasks:
        mine = [e for e in existing if e["task"] == task]
        need = cfg.demos - len(mine)
        start = max((int(e["meta"]["seed"]) for e in mine), default=-1) + 1
        if need > 0:
            jobs.append({"task": task, "need": need, "start": start,
                         "max_attempts": cfg.max_attempts or 3 * cfg.demos + 10,
                         "horizon": suite.task(task).horizon})
    return jobs


def _work(cfg: CollectConfig, job: dict, emit) -> None:
    """Collect one task's missing demos; ``emit(kind, payload)`` reports each attempt."""
    suite = get_suite(cfg.suite)
    env = suite.make_env(job["task"], image_size=cfg.image_size, render=cfg.render, camera=cfg.camera,
                         images=cfg.images, **suite.start_kwargs(cfg.starts))
    full = suite.rl_experts
    try:
        if full:  # trained RL experts (DMC): the policy of the task's expert folder
            from baku.experts.expert_files import load_expert

            env.expert = load_expert(cfg.experts or SHIPPED, job["task"])
        got, seed = 0, job["start"]
        while got < job["need"] and seed < job["max_attempts"]:
            t0 = time.perf_counter()
            ep, steps = _run_episode(env, demo_seed(seed), job["horizon"], cfg.tail, full=full,
                                     hold=cfg.after_success == "hold", noise=cfg.action_noise)
            emit("ep" if ep is not None else "fail",
                 {"task": job["task"], "seed": seed, "steps": steps, "secs": time.perf_counter() - t0, "episode": ep})
            got += ep is not None
            seed += 1
    finally:
        env.close()
    emit("done", {"task": job["task"], "got": got, "need": job["need"]})


def _worker_main(cfg, jobs: "mp.Queue", results: "mp.Queue", work=None) -> None:
    from baku.lifetime import exit_with_parent

    exit_with_parent()  # a killed writer must not leave workers rendering episodes nobody will keep
    os.environ.setdefault("OMP_NUM_THREADS", "1")
    try:
        while True:
            job = jobs.get()
            if job is None:
                return
            (work or _work)(cfg, job, lambda kind, payload: results.put((kind, payload)))
    except BaseException as e:  # noqa: BLE001  report to the writer, which turns it into a message
        results.put(("error", {"message": f"{type(e).__name__}: {e}", "user": isinstance(e, (SuiteError,))
                               or type(e).__name__ == "RenderBackendError"}))


def collect(cfg: CollectConfig, progress: bool = True) -> dict[str, Any]:
    """Collect until every task has ``cfg.demos`` demonstrations; returns a summary dict."""
    from tqdm import tqdm

    suite = get_suite(cfg.suite)
    cfg.tasks = suite.resolve_tasks(cfg.tasks)
    if cfg.demos < 1:
        raise SuiteError("--demos must be >= 1")
    resolve_tail(cfg, suite)
    if cfg.tail < 0:
        raise SuiteError(f"--tail {cfg.tail}: must be >= 0")
    if cfg.after_success not in AFTER_SUCCESS:
        raise SuiteError(f"--after-success {cfg.after_success!r}: choose one of {', '.join(AFTER_SUCCESS)}")
    if not cfg.out:
        raise SuiteError("an output path (--out) is required")
    cfg.starts = suite.start_protocol(cfg.starts)
    # Fail fast (and clearly) on a bad camera, start protocol or render backend before starting workers.
    probe = suite.make_env(cfg.tasks[0], image_size=cfg.image_size, render=cfg.render, camera=cfg.camera,
                           images=cfg.images, **suite.start_kwargs(cfg.starts))
    probe.close()
    if cfg.after_success == "hold" and type(probe).hold_action is SuiteEnv.hold_action:
        raise SuiteError(f"--after-success hold: the {cfg.suite} suite has no hold action; use expert")
    if suite.rl_experts:  # every task's expert must exist before anything is written
        from baku.experts.expert_files import check_experts

        expert_records = check_experts(cfg.experts or SHIPPED, cfg.tasks)
    settings = {"suite": cfg.suite, "render": cfg.render, "image_size": cfg.image_size,
                "camera_override": cfg.camera, "tail": cfg.tail, "after_success": cfg.after_success,
                "images": cfg.images}
    if cfg.starts:
        settings["starts"] = cfg.starts
    if cfg.action_noise:  # recorded only when set: datasets without it were collected without noise
        settings["action_noise"] = float(cfg.action_noise)
    rl = suite.rl_experts
    tasks_info = {t: asdict(suite.task(t)) for t in cfg.tasks}
    if rl:  # which expert made each task's demos: a dataset may gather tasks collected from several sources
        for t in cfg.tasks:
            tasks_info[t]["experts"] = {"source": str(cfg.experts or SHIPPED),
                                        "sha256": expert_records[t].get("sha256")}
    info = {**settings, "fps": suite.fps, "action_meaning": suite.action_meaning,
            "source": f"baku collect {cfg.suite} ("
                      + ("RL experts; each task's in tasks_info)" if rl else "scripted experts)"), "goal_observable": True,
            "image_orientation": "rotated 180 degrees from MuJoCo's buffer (physically correct)",
            "seeds": "demo seeds per task: 0, 1, 2, ... (range [0, 1e6)); evaluation uses [1e9, 1e9 + 1e6)",
            "tasks_info": tasks_info}
    writer = DatasetWriter(cfg.out, meta=None)
    old = writer.meta.get("info", {})
    before = dict(old)
    if old and cfg.starts:  # collected before start protocols were recorded: the suite's default (random)
        before.setdefault("starts", suite.start_protocol(None))
    if old:  # collected before the tail's actions were recorded: the expert's
        before.setdefault("after_success", UNRECORDED["after_success"])
    if old:
        before.setdefault("action_noise", 0.0)
    now = {"action_noise": 0.0, **settings}
    clash = {k: (before[k], now.get(k)) for k in SETTINGS_KEYS if k in before and before[k] != now.get(k)}
    if clash:
        raise SuiteError(f"{cfg.out} was collected with different settings "
                         f"({', '.join(f'{k}: {a!r} there, {b!r} now' for k, (a, b) in clash.items())}); "
                         "use the same settings or another --out")
    writer = DatasetWriter(cfg.out, meta={**info, "tasks_info": {**old.get("tasks_info", {}), **info["tasks_info"]}})
    existing = writer.episode_metas()
    jobs = _task_jobs(cfg, suite, existing)
    stats = {t: {"attempts": 0, "successes": 0, "steps": 0} for t in cfg.tasks}
    for e in existing:  # earlier runs: attempts = seeds 0..last kept
        if e["task"] in stats:
            s = stats[e["task"]]
            s["successes"] += 1
            if "return" in e["meta"]:
                s["return_sum"] = s.get("return_sum", 0.0) + e["meta"]["return"]
            s["attempts"] = max(s["attempts"], int(e["meta"]["seed"]) + 1)
            s["steps"] += int(e["length"])
    for t, s in stats.items():  # earlier runs' failed attempts too, where their summary was written (a killed
        s["steps"] = max(s["steps"], int(old.get("expert", {}).get(t, {}).get("steps", 0)))  # run wrote none)
    total = sum(j["need"] for j in jobs)
    bar = tqdm(total=total, desc=f"collect {cfg.suite}", unit="demo", disable=not progress, dynamic_ncols=True)
    t_start, frames, render_secs = time.perf_counter(), 0, 0.0
    short: list[str] = []

    def handle(kind: str, p: dict) -> None:
        nonlocal frames, render_secs
        if kind == "error":
            raise (SuiteError if p.get("user") else RuntimeError)(p["message"])
        s = stats[p["task"]]
        if kind in ("ep", "fail"):
            s["attempts"] = max(s["attempts"], p["seed"] + 1)
            s["steps"] += p["steps"]
            frames += p["steps"]
            render_secs += p["secs"]
        if kind == "ep":
            writer.add(p["episode"])
            s["successes"] += 1
            if "return" in p["episode"].meta:  # RL experts (DMC): the expert's return per task
                s["return_sum"] = s.get("return_sum", 0.0) + p["episode"].meta["return"]
            bar.update(1)
            bar.set_postfix(task=p["task"][:20], steps_s=f"{frames / max(render_secs, 1e-9):.0f}")
        elif kind == "done" and p["got"] < p["need"]:
            short.append(f"{p['task']} ({p['got']}/{p['need']} new)")

    try:
        if cfg.workers <= 1 or len(jobs) <= 1:
            for job in jobs:
                _work(cfg, job, handle)
        else:
            run_parallel(cfg, jobs, handle)
    finally:
        bar.close()
    wall = time.perf_counter() - t_start
    expert = {t: {**s, "success_rate": s["successes"] / s["attempts"] if s["attempts"] else None}
              for t, s in stats.items()}
    for s in expert.values():
        if "return_sum" in s:
            s["mean_return"] = s.pop("return_sum") / max(1, s["successes"])
    writer = DatasetWriter(cfg.out, meta={"expert": {**old.get("expert", {}), **expert}})
    path = writer.close()
    return {"path": str(path), "episodes": len(writer), "expert": expert, "short": short, "wall_s": wall,
            "frames": frames, "steps_per_s": frames / wall if wall > 0 else 0.0, "images": cfg.images}


def run_parallel(cfg, jobs: list[dict], handle, work=None) -> None:
    """Hand ``jobs`` to ``cfg.workers`` processes running ``work(cfg, job, emit)`` (default: this module's
    expert collection); ``handle(kind, payload)`` gets every event in this process, until each job is "done"."""
    ctx = mp.get_context("spawn")  # fresh interpreters: no GL context or torch state inherited
    job_q, res_q = ctx.Queue(), ctx.Queue()
    n = min(cfg.workers, len(jobs))
    for job in sorted(jobs, key=lambda j: -j["need"] * j["horizon"]):  # longest first: better packing
        job_q.put(job)
    for _ in range(n):
        job_q.put(None)
    procs = [ctx.Process(target=_worker_main, args=(cfg, job_q, res_q, work), daemon=True) for _ in range(n)]
    for p in procs:
        p.start()
    try:
        done = 0
        while done < len(jobs):
            try:
                kind, payload = res_q.get(timeout=5.0)
            except queue.Empty:
                if not any(p.is_alive() for p in procs):
                    raise RuntimeError("all collection workers exited unexpectedly") from None
                continue
            handle(kind, payload)
            done += kind == "done"
    finally:
        for p in procs:
            if p.is_alive():
                p.terminate()
            p.join(timeout=5)
