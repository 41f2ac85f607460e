"""``baku collect libero``: scripted-expert LIBERO demonstrations in the official file layout.

One ``<task>_demo.hdf5`` per task (``libero_hdf5``: the layout and alignment of LIBERO's
create_dataset.py), so ``baku import libero DIR`` reads the folder exactly as it reads the released files.

**Starts.** The benchmark's 50 fixed initial states are the evaluation set. A demonstration starts, as the
released (teleoperated) ones did, from a fresh placement: a plain ``reset()`` of LIBERO's env, whose
robosuite placement samplers draw every object from its BDDL region with NumPy's global RNG
(``np.random.uniform``; the env's ``seed(s)`` is ``np.random.seed(s)``). Attempt k seeds it with
``demo_seed(k)``, so an attempt is reproducible. A start whose movable objects all lie within
``START_TOL_M`` of one of the 50 states is drawn again (the RNG simply continues), at most ``MAX_DRAWS``
times; the distance to the nearest of the 50 and the number of draws are recorded per demo.

**End of a demo.** LIBERO's collect_demonstration.py ends a teleoperated demo once the success has held:
at the first success step it sets a counter to 10, counts it down on each further success step (a step
without success resets it), and stops after the step on which the counter is at 0. So a demo whose success
holds ends 11 steps after its first success step; the same rule ends an expert's attempt here.

**Resume.** Each kept episode is its own part file under ``OUT/.collect/<task>/`` (written atomically), each
attempt one line of ``attempts.jsonl`` there; a task's file is assembled under a temporary name and
renamed when the task has all its demos. Re-running the same command continues after the last attempt; a
re-run with other settings is refused. Tasks run in worker processes (one env each: robosuite keeps one
render context per process); the workers write their own task's files, the main process the summary
``OUT/expert_success.json``.
"""

from __future__ import annotations

import contextlib
import importlib
import json
import os
import time
from collections import Counter
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from baku.suites.base import SuiteError, demo_seed
from baku.suites.libero_hdf5 import CAP_INDEX, PART_SUFFIX, EpisodeRecorder, assemble, data_attrs, write_part

START_TOL_M = 0.005  # 5 mm: far below the ~2 cm between a fresh placement and its nearest benchmark state
MAX_DRAWS = 20
HOLD_STEPS = 10  # collect_demonstration.py's task_completion_hold_count
STATE_DIR = ".collect"
SUMMARY = "expert_success.json"
DEFAULT_EXPERT = "baku.experts.libero_planner"


@dataclass
class LiberoCollectConfig:
    tasks: str | list[str] = "libero_spatial"
    demos: int = 50
    out: str = ""
    image_size: int = 128
    render: str = "benchmark"
    workers: int = 1
    max_attempts: int = 0
    """Attempts per task before giving up (0 = 2 x demos + 10)."""
    expert: str = DEFAULT_EXPERT
    """Module providing ``LiberoExpert(env)`` and ``plan_support(task)``."""

    def budget(self) -> int:
        return self.max_attempts or 2 * self.demos + 10

    def settings(self) -> dict[str, Any]:
        """What a resumed collection must share with the one it continues."""
        return {"image_size": self.image_size, "render": self.render, "demos": self.demos, "expert": self.expert,
                "cap_index": CAP_INDEX, "hold_steps": HOLD_STEPS, "start_tol_m": START_TOL_M}


def load_expert(module: str):
    """(LiberoExpert class, plan_support function) of ``module``."""
    try:
        mod = importlib.import_module(module)
    except ImportError as e:
        raise SuiteError(f"the LIBERO expert module {module!r} did not import ({e})") from None
    return mod.LiberoExpert, mod.plan_support


# --- starts ---------------------------------------------------------------------------------------------

def _object_index(env) -> np.ndarray:
    """Indices of the movable objects' positions in the flattened state ([time, qpos, qvel]): int[N, 3]."""
    raw = env._env.env
    rows = []
    for obj in raw.objects_dict.values():
        if obj.joints:  # a free joint: qpos = xyz + quaternion
            addr = raw.sim.model.get_joint_qpos_addr(obj.joints[-1])
            start = addr[0] if isinstance(addr, tuple) else addr
            rows.append(1 + start + np.arange(3))
    return np.array(rows, dtype=int).reshape(-1, 3)


def start_distance(env, state: np.ndarray, init: np.ndarray) -> tuple[float, int]:
    """(distance, index) of the benchmark initial state nearest to ``state`` (float64[S]) among ``init``
    (float64[50, S]); distance = the largest displacement of any movable object, in metres."""
    idx = _object_index(env)
    if not len(idx):
        return 0.0, 0  # nothing is placed at random: every start is the benchmark's
    d = np.linalg.norm(init[:, idx] - state[idx][None], axis=-1).max(axis=1)  # [50]
    k = int(np.argmin(d))
    return float(d[k]), k


def sample_start(env, seed: int) -> tuple[dict[str, Any], dict[str, Any]]:
    """Reset ``env`` (a LiberoEnv) to a fresh placement from the BDDL regions, seeded by ``seed``, never within
    ``START_TOL_M`` of one of the task's 50 evaluation states. Returns (robosuite's raw observation, its frames
    left blank, and start info); raises SuiteError when ``MAX_DRAWS`` placements were all too close."""
    from baku.suites.libero import init_states

    init = init_states(env.task.name)
    inner = env._env
    inner.seed(int(seed))  # np.random.seed: the RNG the placement samplers draw from
    render = getattr(env, "_render", None)  # the suite's render state: skip the frames a reset draws, unread here
    for draw in range(1, MAX_DRAWS + 1):
        with render.skipping() if render is not None else contextlib.nullcontext():
            raw = inner.reset()
        dist, k = start_distance(env, inner.get_sim_state(), init)
        if dist > START_TOL_M:
            return raw, {"baku_start_draws": draw, "baku_start_distance_m": dist, "baku_start_nearest_init": k}
    raise SuiteError(f"{env.task.name}: {MAX_DRAWS} placements from seed {seed} were all within "
                     f"{START_TOL_M * 1000:.0f} mm of an evaluation state (nearest: state {k}, {dist * 1000:.1f} mm)")


# --- one attempt ----------------------------------------------------------------------------------------

def run_attempt(env, expert, seed: int, horizon: int) -> tuple[EpisodeRecorder | None, dict[str, Any]]:
    """Roll the expert out from a sampled start; returns (the recorded episode or None, attempt info).

    The first success must come within ``horizon`` steps; the attempt then ends as a teleoperated demo does
    (module docstring). ``info``: steps, success_step, reason (None when kept), start info."""
    try:
        _, start = sample_start(env, seed)
    except SuiteError as e:
        return None, {"steps": 0, "success_step": -1, "reason": str(e)}
    inner, raw = env._env, env._env.env
    rec = EpisodeRecorder()
    info: dict[str, Any] = {"start": start, "model_file": raw.sim.model.get_xml(), "success_step": -1}
    try:
        expert.reset()
    except Exception as e:  # noqa: BLE001  a planner bug ends this attempt, not the collection
        return None, {**info, "steps": 0, "reason": f"expert reset raised {type(e).__name__}: {e}"}
    hold, reason = -1, None
    for j in range(horizon + HOLD_STEPS + 1):
        try:
            a = np.clip(np.asarray(expert.act(), dtype=np.float64).reshape(7), -1.0, 1.0)
        except Exception as e:  # noqa: BLE001
            reason = f"expert act raised {type(e).__name__}: {e}"
            break
        if getattr(expert, "failure", None):
            reason = f"expert gave up: {expert.failure}"
            break
        before = inner.get_sim_state()
        obs, _, _, _ = inner.step(a)
        rec.step(before, a, obs)
        if hold == 0:  # success held for HOLD_STEPS steps, and this was the step after: the demo is complete
            break
        if raw._check_success():
            if info["success_step"] < 0:
                info["success_step"] = j
            hold = hold - 1 if hold > 0 else HOLD_STEPS
        else:
            hold = -1
        if hold < 0 and j + 1 >= horizon:
            reason = "no success within the horizon" if info["success_step"] < 0 else "success did not hold"
            break
    info["steps"] = rec.steps
    if hold != 0 and reason is None:
        reason = "success did not hold"
    return (rec, info) if hold == 0 and reason is None else (None, {**info, "reason": reason})


# --- one task (runs in a worker) --------------------------------------------------------------------------

def task_dir(out: str | Path, task: str) -> Path:
    return Path(out) / STATE_DIR / task


def final_path(out: str | Path, task: str) -> Path:
    return Path(out) / f"{task}_demo.hdf5"


def read_log(out: str | Path, task: str) -> dict[int, dict]:
    """attempt index -> its record: the attempts log, plus kept parts whose log line an interruption lost."""
    d = task_dir(out, task)
    log: dict[int, dict] = {}
    if (d / "attempts.jsonl").exists():
        for line in (d / "attempts.jsonl").read_text().splitlines():
            try:
                r = json.loads(line)
            except ValueError:  # a line cut short by a kill
                continue
            log[int(r["attempt"])] = r
    for part in d.glob(f"*{PART_SUFFIX}"):
        k = int(part.stem.split("_")[-1])
        if k not in log or not log[k]["kept"]:
            log[k] = {"attempt": k, "kept": True, "length": None, "reason": None}
    return log


def _parts(out: str | Path, task: str) -> list[Path]:
    return sorted(task_dir(out, task).glob(f"*{PART_SUFFIX}"), key=lambda p: int(p.stem.split("_")[-1]))


def _append(path: Path, record: dict) -> None:
    with open(path, "a") as f:
        f.write(json.dumps(record) + "\n")
        f.flush()
        os.fsync(f.fileno())


def work_task(cfg: LiberoCollectConfig, job: dict, emit) -> None:
    """Collect ``job["task"]`` up to ``cfg.demos`` kept episodes, then assemble its file; ``emit(kind, payload)``
    reports each attempt ("ep"/"fail") and the end ("done")."""
    from baku.suites import get_suite

    task, d = job["task"], task_dir(cfg.out, job["task"])
    d.mkdir(parents=True, exist_ok=True)
    kept = len(_parts(cfg.out, task))
    Expert, _ = load_expert(cfg.expert)
    env = get_suite("libero").make_env(task, image_size=cfg.image_size, render=cfg.render)
    try:
        if kept < cfg.demos:
            expert = Expert(env)
        k = max(read_log(cfg.out, task), default=-1) + 1
        while kept < cfg.demos and k < cfg.budget():
            t0, seed = time.perf_counter(), demo_seed(k)
            rec, info = run_attempt(env, expert, seed, job["horizon"])
            if rec is not None:
                write_part(d / f"demo_{k}{PART_SUFFIX}", rec, info["model_file"],
                           {"baku_seed": seed, "baku_attempt": k, "baku_success_step": info["success_step"],
                            **info["start"]})
                kept += 1
            record = {"attempt": k, "seed": seed, "kept": rec is not None, "length": len(rec) if rec else None,
                      "steps": info["steps"], "reason": info.get("reason"), "secs": time.perf_counter() - t0}
            _append(d / "attempts.jsonl", record)
            emit("ep" if rec is not None else "fail", {"task": task, **record})
            k += 1
        attrs = data_attrs(env, cfg.render)
    finally:
        env.close()
    if kept >= cfg.demos:  # also when only an earlier run's assembly was interrupted
        assemble(_parts(cfg.out, task)[: cfg.demos], final_path(cfg.out, task), attrs)
        remove_parts(cfg.out, task)
    emit("done", {"task": task, "kept": min(kept, cfg.demos), "need": cfg.demos})


def remove_parts(out: str | Path, task: str) -> None:
    """Once a task's file is complete it holds the parts' episodes; the attempts log stays for the summary."""
    for part in _parts(out, task):
        part.unlink()
    for tmp in task_dir(out, task).glob("*.tmp"):  # a part whose write was interrupted
        tmp.unlink()


def task_stats(out: str | Path, task: str) -> dict[str, Any]:
    """Attempts, successes, success rate, mean recorded length and the failures' reasons of one task."""
    log = read_log(out, task).values()
    kept = [r for r in log if r["kept"]]
    lengths = [r["length"] for r in kept if r.get("length")]
    return {"attempts": len(log), "successes": len(kept),
            "success_rate": len(kept) / len(log) if log else None,
            "mean_length": float(np.mean(lengths)) if lengths else None,
            "failures": dict(Counter(r["reason"] for r in log if not r["kept"]))}


# --- the collection (main process) ----------------------------------------------------------------------

def _check_settings(cfg: LiberoCollectConfig) -> None:
    """Record the settings on a new collection; refuse a resume with others, naming both."""
    path = Path(cfg.out) / STATE_DIR / "settings.json"
    now = cfg.settings()
    if path.exists():
        before = json.loads(path.read_text())
        clash = {k: (before.get(k), v) for k, v in now.items() if before.get(k) != v}
        if clash:
            raise SuiteError(f"{cfg.out} was collected with different settings ("
                             + ", ".join(f"{k}: {a!r} there, {b!r} now" for k, (a, b) in clash.items())
                             + "); use the same settings or another --out")
        return
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_text(json.dumps(now, indent=1))
    os.replace(tmp, path)


def write_summary(out: str | Path, tasks: dict[str, dict]) -> Path:
    """Merge ``tasks`` (task -> stats) into ``OUT/expert_success.json``, atomically."""
    path = Path(out) / SUMMARY
    old = json.loads(path.read_text()) if path.exists() else {}
    merged = {**old.get("tasks", {}), **tasks}
    body = {"tasks": merged, "start_rule": f"fresh placements from the BDDL regions; one whose movable objects all "
                                           f"lie within {START_TOL_M * 1000:.0f} mm of one evaluation init state "
                                           "is drawn again",
            "success_rule": f"first success, then held {HOLD_STEPS} steps and one more (collect_demonstration.py)"}
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_text(json.dumps(body, indent=1))
    os.replace(tmp, path)
    return path


def collect_libero(cfg: LiberoCollectConfig, progress: bool = True) -> dict[str, Any]:
    """Collect every task of ``cfg.tasks``; returns a summary: per task stats (+ ``status``), ``short``
    (tasks unsupported or below ``cfg.demos``, with why), ``path`` of expert_success.json."""
    from tqdm import tqdm

    from baku.suites import get_suite
    from baku.suites.collect import run_parallel

    suite = get_suite("libero")
    tasks = suite.resolve_tasks(cfg.tasks)
    if cfg.demos < 1 or cfg.workers < 1:
        raise SuiteError("--demos and --workers must be >= 1")
    if not cfg.out:
        raise SuiteError("an output folder (--out) is required")
    from baku.suites.libero_render import check_setting

    cfg.render = check_setting(cfg.render)  # before anything is written
    _check_settings(cfg)
    _, plan_support = load_expert(cfg.expert)
    stats: dict[str, dict] = {}
    short: list[str] = []
    jobs = []
    for t in tasks:
        why = plan_support(t)
        if why is not None:
            stats[t] = {**task_stats(cfg.out, t), "status": f"unsupported: {why}"}
            short.append(f"{t} (planner unsupported: {why})")
        elif final_path(cfg.out, t).exists():
            remove_parts(cfg.out, t)  # a run killed between the file's rename and this clean-up
            stats[t] = {**task_stats(cfg.out, t), "status": "complete"}
        else:
            kept = len(_parts(cfg.out, t))
            jobs.append({"task": t, "need": cfg.demos - kept, "horizon": suite.task(t).horizon})
    bar = tqdm(total=sum(j["need"] for j in jobs), desc="collect libero", unit="demo", disable=not progress,
               dynamic_ncols=True)
    started = {j["task"]: None for j in jobs}

    def handle(kind: str, p: dict) -> None:
        if kind == "error":
            raise (SuiteError if p.get("user") else RuntimeError)(p["message"])
        t = p["task"]
        started[t] = started[t] or time.perf_counter() - p.get("secs", 0.0)
        if kind == "ep":
            bar.update(1)
        if kind in ("ep", "fail"):
            s = task_stats(cfg.out, t)
            bar.set_postfix_str(f"{t[:32]} {s['successes']}/{cfg.demos} kept, {s['attempts']}/{cfg.budget()} tries")
        if kind == "done":
            s = task_stats(cfg.out, t)
            ok = p["kept"] >= p["need"]
            stats[t] = {**s, "status": "complete" if ok else f"short: {p['kept']}/{p['need']} within "
                                                              f"{cfg.budget()} attempts"}
            if not ok:
                short.append(f"{t} ({p['kept']}/{p['need']} kept in {s['attempts']} attempts; failures: "
                             f"{s['failures']})")
            mins = (time.perf_counter() - started[t]) / 60 if started[t] else 0.0
            bar.write(f"{t}: {s['successes']} kept of {s['attempts']} attempts ({mins:.1f} min)"
                      + ("" if ok else " -- short"))
            write_summary(cfg.out, {t: stats[t]})

    t0 = time.perf_counter()
    try:
        if cfg.workers <= 1 or len(jobs) <= 1:
            for job in jobs:
                work_task(cfg, job, handle)
        else:
            run_parallel(cfg, jobs, handle, work=work_task)
    finally:
        bar.close()
    path = write_summary(cfg.out, stats)
    return {"tasks": stats, "short": short, "path": str(path), "wall_s": time.perf_counter() - t0}
