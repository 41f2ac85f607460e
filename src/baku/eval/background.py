"""Evaluation during training, in a separate process so the training loop never waits for it.

The trainer calls ``BackgroundEval.maybe_start(step, checkpoint)`` after writing a
checkpoint and ``BackgroundEval.poll()`` at each log step; ``poll`` returns finished
results as flat log rows (``eval_success``, ``eval_ci_low``, ``eval_ci_high``,
``eval_success/<task>``, under the run's success rule ``eval_success_rule``; with rule
``last`` also ``eval_success_any`` and ``eval_success_last`` from the same episodes) for the
step they were evaluated at. At most one evaluation runs
at a time; a checkpoint that arrives while one runs is skipped (the next one is taken).

The child is ``python -m baku eval CKPT --json ...`` with 1 torch thread and in-process envs,
so it costs about one core: on a 2-core machine expect training to slow down by up to half
while it runs; use a subset of tasks and few episodes (e.g. 3 tasks x 2 episodes).
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path


class BackgroundEval:
    def __init__(self, run_dir: str | os.PathLike, every: int, tasks: str = "", episodes: int = 2,
                 videos: int = 0, workers: int = 0, horizon: int = 0, success: str = "any"):
        self.run_dir, self.every = Path(run_dir), int(every)
        self.tasks, self.episodes, self.videos, self.workers = tasks, episodes, videos, workers
        self.horizon, self.success = horizon, success
        self._proc: subprocess.Popen | None = None
        self._step = -1
        self._out: Path | None = None

    def maybe_start(self, step: int, checkpoint: str | os.PathLike) -> bool:
        """Start evaluating ``checkpoint`` if ``step`` is a multiple of ``every`` and none is running."""
        from baku.commands.options import cli_workers  # workers as EvalConfig counts them -> --workers

        if self.every <= 0 or step % self.every or self.running:
            return False
        self._out = self.run_dir / "evals" / f"step_{step:08d}"
        cmd = [sys.executable, "-m", "baku", "eval", str(checkpoint), "--episodes", str(self.episodes),
               "--videos", str(self.videos), "--workers", str(cli_workers(self.workers)), "--threads", "1", "--out",
               str(self._out), "--success", self.success, "--no-progress", "--json"]
        if self.tasks:
            cmd += ["--tasks", self.tasks]
        if self.horizon:
            cmd += ["--horizon", str(self.horizon)]
        env = {**os.environ, "OMP_NUM_THREADS": "1"}
        self._out.mkdir(parents=True, exist_ok=True)
        log = open(self._out / "eval.log", "w")
        self._proc = subprocess.Popen(cmd, stdout=log, stderr=subprocess.STDOUT, env=env)
        log.close()
        self._step = step
        return True

    @property
    def running(self) -> bool:
        return self._proc is not None and self._proc.poll() is None

    def poll(self, wait: bool = False) -> dict | None:
        """A finished evaluation's log row (keys prefixed ``eval_``), or None."""
        if self._proc is None or (self.running and not wait):
            return None
        rc = self._proc.wait()
        self._proc, out = None, self._out
        results = out / "results.json"
        if rc != 0 or not results.exists():
            tail = (out / "eval.log").read_text()[-500:] if (out / "eval.log").exists() else ""
            return {"eval_step": self._step, "eval_error": f"exit code {rc}: {tail.strip()}"}
        return to_log_row(json.loads(results.read_text()), self._step)

    def close(self) -> None:
        if self.running:
            self._proc.terminate()
            self._proc.wait(timeout=10)


def to_log_row(results: dict, step: int) -> dict:
    m = results["mean"]
    row = {"eval_step": step, "eval_success": m["rate"], "eval_ci_low": m["ci95"][0], "eval_ci_high": m["ci95"][1],
           "eval_episodes": m["episodes"], "eval_success_rule": results.get("success_rule", "any")}
    by_rule = results.get("by_rule") or {}
    if len(by_rule) > 1:  # the episodes ran to the horizon: both rules, from the same episodes
        row.update({f"eval_success_{k}": v["rate"] for k, v in by_rule.items()})
    row.update({f"eval_success/{t}": r["rate"] for t, r in results["tasks"].items()})
    return row
