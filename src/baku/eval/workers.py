"""Environment workers for evaluation: processes that own envs and renderers, stepping on request.

The main process holds the policy. Each worker owns some env *slots*; one message to a
worker carries commands for all of its slots, one reply carries their observations.
With several workers the runner pipelines them (worker A renders while the policy acts
for worker B's slots), which is where parallelism pays on a small machine.

Commands (per slot): ``("reset", slot, task, seed[, record])`` or ``("step", slot, action float32[A])``.
``record`` (default False) asks a host of a state policy (``images=False``) to render that episode anyway,
at ``video_size``, for its video; the policy never sees those frames.
Reply (per slot): ``(slot, obs, success, reward)`` with ``obs`` one env's observation dict (``reward``: the
step's ``info["reward"]``, 0 for a reset; return-scored suites such as DMC sum it).
"""

from __future__ import annotations

import multiprocessing as mp
import os
import traceback
from typing import Any

import numpy as np


class EnvHost:
    """Envs of one worker, one per slot, rebuilt when a slot moves to another task."""

    def __init__(self, suite: str, image_size: int, render: str, camera: str | None, images: bool = True,
                 video_size: int = 0, starts: str | None = None):
        from baku.suites import get_suite

        self.suite = get_suite(suite)
        self.env_kwargs = self.suite.start_kwargs(starts)
        self.image_size, self.render, self.camera, self.images = image_size, render, camera, images
        self.video_size = int(video_size or image_size)
        self.envs: dict[int, Any] = {}
        self.tasks: dict[int, tuple[str, bool]] = {}
        """slot -> (task, renders): a state policy's slot is rebuilt rendering for a recorded episode."""

    def handle(self, commands: list[tuple]) -> list[tuple[int, dict, bool, float]]:
        out = []
        for cmd in commands:
            kind, slot = cmd[0], cmd[1]
            if kind == "reset":
                task, seed = cmd[2], cmd[3]
                renders = self.images or (len(cmd) > 4 and bool(cmd[4]))
                if self.tasks.get(slot) != (task, renders):
                    if slot in self.envs:
                        self.envs[slot].close()
                    size = self.image_size if self.images else self.video_size
                    self.envs[slot] = self.suite.make_env(task, image_size=size, render=self.render,
                                                          camera=self.camera, images=renders, **self.env_kwargs)
                    self.tasks[slot] = (task, renders)
                out.append((slot, self.envs[slot].reset(seed), False, 0.0))
            elif kind == "step":
                obs, ok, info = self.envs[slot].step(np.asarray(cmd[2], dtype=np.float32))
                out.append((slot, obs, ok, float(info.get("reward", 0.0))))
            else:
                raise ValueError(f"unknown worker command {kind!r}")
        return out

    def close(self) -> None:
        for env in self.envs.values():
            env.close()
        self.envs.clear()


def _serve(conn, args: tuple) -> None:
    from baku.lifetime import exit_with_parent

    exit_with_parent()  # the pipe's EOF stops an idle worker; this stops one mid-episode too
    os.environ.setdefault("OMP_NUM_THREADS", "1")
    host = None
    try:
        host = EnvHost(*args)
        conn.send(("ready", None))
        while True:
            msg = conn.recv()
            if msg is None:
                break
            conn.send(("ok", host.handle(msg)))
    except (EOFError, KeyboardInterrupt):
        pass
    except BaseException as e:  # noqa: BLE001  forwarded to the main process as a message
        user = type(e).__name__ in ("SuiteError", "RenderBackendError")
        try:
            conn.send(("error", {"message": f"{type(e).__name__}: {e}" if not user else str(e), "user": user,
                                 "trace": traceback.format_exc()}))
        except (BrokenPipeError, OSError):
            pass
    finally:
        if host is not None:
            host.close()


class WorkerError(RuntimeError):
    def __init__(self, message: str, user: bool = False):
        super().__init__(message)
        self.user = user


class LocalWorker:
    """Same interface as ProcessWorker, in this process (workers=0: tests, debugging)."""

    def __init__(self, *args):
        self.host = EnvHost(*args)
        self._pending: list | None = None

    def send(self, commands: list[tuple]) -> None:
        self._pending = self.host.handle(commands)

    def recv(self) -> list[tuple]:
        out, self._pending = self._pending, None
        return out

    def close(self) -> None:
        self.host.close()


class ProcessWorker:
    """A spawned process hosting envs (fresh interpreter: no inherited GL context or torch threads)."""

    def __init__(self, *args):
        ctx = mp.get_context("spawn")
        self.conn, child = ctx.Pipe()
        self.proc = ctx.Process(target=_serve, args=(child, args), daemon=True)
        self.proc.start()
        child.close()
        self._check(self._get())

    def _get(self):
        while not self.conn.poll(1.0):
            if not self.proc.is_alive():
                raise WorkerError(f"evaluation worker exited unexpectedly (exit code {self.proc.exitcode})")
        try:
            return self.conn.recv()
        except EOFError:
            raise WorkerError("evaluation worker closed its pipe unexpectedly") from None

    @staticmethod
    def _check(reply):
        kind, payload = reply
        if kind == "error":
            raise WorkerError(payload["message"] + ("" if payload["user"] else "\n" + payload["trace"]),
                              user=payload["user"])
        return payload

    def send(self, commands: list[tuple]) -> None:
        self.conn.send(commands)

    def recv(self) -> list[tuple]:
        return self._check(self._get())

    def close(self) -> None:
        try:
            self.conn.send(None)
        except (BrokenPipeError, OSError):
            pass
        self.proc.join(timeout=10)
        if self.proc.is_alive():
            self.proc.terminate()
            self.proc.join(timeout=5)
