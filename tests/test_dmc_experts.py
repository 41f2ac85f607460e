"""DMC experts: n-step replay targets, a short behavioural run on cartpole balance, resume, expert loading."""

from __future__ import annotations

import json

import numpy as np
import pytest

pytest.importorskip("dm_control")

from baku.experts.replay import NStepReplay  # noqa: E402
from baku.experts.expert_files import load_expert  # noqa: E402
from baku.experts.train import EXPERT_EVAL_SEED0, ExpertConfig, train_experts  # noqa: E402


def test_nstep_returns_and_episode_end():
    rb = NStepReplay(1, 1, 100, nstep=3, gamma=0.5)
    for t in range(5):  # rewards 1, 2, 3, 4, 5; the episode ends (time limit) after obs 5
        rb.add(np.array([t]), np.array([0.0]), float(t + 1), np.array([t + 1]), last=t == 4)
    assert len(rb) == 5
    # row t: sum_{i<k} 0.5^i r_{t+i}, bootstrap 0.5^k from obs_{t+k}, k = min(3, 5 - t)
    np.testing.assert_allclose(rb.reward[:5, 0], [1 + 1 + 0.75, 2 + 1.5 + 1, 3 + 2 + 1.25, 4 + 2.5, 5])
    np.testing.assert_allclose(rb.discount[:5, 0], [0.125, 0.125, 0.125, 0.25, 0.5])
    np.testing.assert_array_equal(rb.next_obs[:5, 0], [3, 4, 5, 5, 5])
    np.testing.assert_array_equal(rb.obs[:5, 0], [0, 1, 2, 3, 4])


def _random_returns(task: str, episodes: int) -> list[float]:
    from baku.suites import get_suite

    env = get_suite("dmc").make_env(task)
    rng = np.random.default_rng(1)
    out = []
    for k in range(episodes):
        env.reset(EXPERT_EVAL_SEED0 + k)  # the seeds the expert is evaluated on
        out.append(sum(env.step(rng.uniform(-1, 1, env.action_dim))[2]["reward"] for _ in range(500)))
    return out


def test_expert_learns_cartpole_balance(tmp_path):
    """~16k env steps (7k updates of small nets): the return rises well above a random policy's and the
    actor loss (-Q of its own actions) falls. Measured: 992 at 20k steps vs random ~300 (docs/dmc.md)."""
    import torch

    torch.manual_seed(0)
    cfg = ExpertConfig(tasks="cartpole_balance", out=str(tmp_path), budget=16_000, seed_steps=2000, eval_every=4000,
                       eval_episodes=3, hidden=64, batch=128, progress=False)
    res = train_experts(cfg)["cartpole_balance"]
    hist = res["history"]
    random = float(np.mean(_random_returns("cartpole_balance", 3)))
    assert res["env_steps"] == 16_000 and [h["env_steps"] for h in hist] == [4000, 8000, 12000, 16000]
    assert res["return"] > random + 300, (res["return"], random, [h["return"] for h in hist])
    assert hist[-1]["actor_loss"] < hist[0]["actor_loss"] - 10
    summary = json.loads((tmp_path / "summary.json").read_text())
    assert summary["cartpole_balance"]["return"] == pytest.approx(res["return"])
    # the saved expert acts like the trained one
    expert = load_expert(tmp_path, "cartpole_balance")
    from baku.experts.train import evaluate
    from baku.suites import get_suite

    class Wrap:  # evaluate() takes an agent with act(state)
        act = staticmethod(expert)

    env = get_suite("dmc").make_env("cartpole_balance")
    assert np.mean(evaluate(Wrap, env, 3)) == pytest.approx(res["return"], rel=1e-4)


def test_resume_continues_from_the_checkpoint(tmp_path):
    cfg = dict(tasks="reacher_easy", out=str(tmp_path), seed_steps=1000, eval_every=1000, eval_episodes=1,
               hidden=16, batch=16, progress=False)
    first = train_experts(ExpertConfig(budget=1000, **cfg))["reacher_easy"]
    assert first["env_steps"] == 1000 and len(first["history"]) == 1
    state = json.loads((tmp_path / "reacher_easy" / "state.json").read_text())
    assert state["episodes"] == 1
    second = train_experts(ExpertConfig(budget=3000, **cfg))["reacher_easy"]
    # two more episodes, not three: it started from the 1000 steps already done
    assert second["env_steps"] == 3000 and second["episodes"] == 3
    assert [h["env_steps"] for h in second["history"]] == [1000, 2000, 3000]
    assert second["history"][0] == first["history"][0]
    best = train_experts(ExpertConfig(budget=3000, keep="best", **cfg))["reacher_easy"]
    top = max(second["history"], key=lambda h: h["return"])
    assert best["return"] == top["return"] and best["best_env_steps"] == top["env_steps"]
    # a re-run asking for fewer steps than were trained loads (replay included) and trains nothing more
    again = train_experts(ExpertConfig(budget=1000, keep="best", **cfg))["reacher_easy"]
    assert again["env_steps"] == 3000 and again["return"] == best["return"]
    with pytest.raises(ValueError, match="hidden=16"):
        train_experts(ExpertConfig(budget=4000, **{**cfg, "hidden": 32}))
    # another task trained into the same folder later adds its line; reacher_easy's stays
    other = train_experts(ExpertConfig(budget=1000, **{**cfg, "tasks": "cartpole_balance"}))["cartpole_balance"]
    summary = json.loads((tmp_path / "summary.json").read_text())
    assert summary["reacher_easy"]["return"] == pytest.approx(best["return"])
    assert summary["cartpole_balance"]["return"] == pytest.approx(other["return"])


def _children(pid: int) -> list[int]:
    from pathlib import Path

    out = []
    for p in Path("/proc").iterdir():
        try:
            if p.name.isdigit() and f"PPid:\t{pid}\n" in (p / "status").read_text() \
                    and "multiprocessing-fork" in (p / "cmdline").read_text():
                out.append(int(p.name))
        except OSError:
            pass
    return out


def _alive(pid: int) -> bool:
    from pathlib import Path

    try:
        return "State:\tZ" not in (Path("/proc") / str(pid) / "status").read_text()
    except OSError:
        return False


@pytest.mark.skipif(not __import__("pathlib").Path("/proc/self/status").exists(), reason="reads /proc")
def test_sigterm_stops_the_parallel_workers(tmp_path):
    """`kill PID` of `baku experts --jobs 2` stops its workers too: left running, they would go on writing
    checkpoints into the folder a re-run resumes from."""
    import os
    import signal
    import subprocess
    import sys
    import time

    proc = subprocess.Popen([sys.executable, "-m", "baku", "experts", "dmc", "--tasks", "cartpole_balance,reacher_easy",
                             "--jobs", "2", "--budget", "1000000", "--hidden", "16", "--batch", "16", "--no-progress",
                             "--out", str(tmp_path)], env={**os.environ, "OMP_NUM_THREADS": "1"},
                            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    workers: list[int] = []
    try:
        for _ in range(600):  # until both workers are training (generous: a loaded machine imports slowly)
            workers = _children(proc.pid)
            if len(workers) == 2 and all((tmp_path / t).is_dir() for t in ("cartpole_balance", "reacher_easy")):
                break
            assert proc.poll() is None, "baku experts exited before its workers started"
            time.sleep(0.2)
        assert len(workers) == 2, workers
        proc.send_signal(signal.SIGTERM)
        proc.wait(timeout=120)
        for _ in range(300):
            if not any(_alive(w) for w in workers):
                break
            time.sleep(0.2)
        assert not any(_alive(w) for w in workers), [w for w in workers if _alive(w)]
    finally:
        if proc.poll() is None:
            proc.kill()
        for w in workers:
            if _alive(w):
                os.kill(w, signal.SIGKILL)


def test_missing_expert_says_how_to_train_it(tmp_path):
    from baku.experts.expert_files import ExpertFileError

    with pytest.raises(ExpertFileError, match="baku experts dmc --tasks walker_walk"):
        load_expert(tmp_path, "walker_walk")


def test_unknown_task_lists_valid_ones(tmp_path):
    from baku.suites.base import SuiteError

    with pytest.raises(SuiteError, match="Valid tasks: .*walker_run"):
        train_experts(ExpertConfig(tasks="walker_fly", out=str(tmp_path), progress=False))
