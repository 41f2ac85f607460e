"""Micro-batching: requests of different sessions that arrive together run as one forward pass.

One ``Policy`` holds a slot per session (``Policy.reset(num_envs=max_sessions)``); its
temporal-ensembling buffers and observation histories are per slot, so every session
keeps its own episode state exactly as if it had a Policy of its own (the tests compare
the two). The single inference thread takes *everything* queued when it becomes free and
calls ``policy.act(stacked_obs, env_ids=slots)`` once: with N robots the server does one
batched forward instead of N sequential ones, which cuts the per-call overhead (kernel
launches, Python, small-GEMM inefficiency) that dominates small models. A lone robot
never waits for company: a request starts as soon as the thread is idle.
"""

from __future__ import annotations

import contextlib
import threading
from concurrent.futures import Future

import numpy as np
import torch

from baku.policy import ObservationError, Policy
from baku.serve.protocol import ProtocolError


class BatchedPolicy:
    """policy: a Policy used only by this object (its model may be shared). max_batch: requests per forward."""

    def __init__(self, policy: Policy, max_sessions: int = 64, max_batch: int = 32, precision: str = "fp32"):
        if precision not in ("fp32", "bf16"):
            raise ValueError(f"precision {precision!r} is not fp32 or bf16")
        self.policy, self.max_batch, self.precision = policy, int(max_batch), precision
        policy.reset(num_envs=int(max_sessions))
        self._free = list(range(int(max_sessions)))[::-1]
        self._lock = threading.Lock()       # guards the queue and the free list
        self._compute = threading.Lock()    # guards the policy's state (act / reset)
        self._queue: list[tuple[int, dict, bool, Future]] = []
        self._wake = threading.Condition(self._lock)
        self._stop = False
        self.batches: list[int] = []  # sizes of the batches run (for stats and tests)
        self._thread = threading.Thread(target=self._run, name="baku-infer", daemon=True)
        self._thread.start()

    # --- slots -----------------------------------------------------------------------------
    def open(self) -> int | None:
        """A fresh slot for a new session (None when all are taken)."""
        with self._lock:
            if not self._free:
                return None
            slot = self._free.pop()
        self.reset(slot)
        return slot

    def close(self, slot: int) -> None:
        with self._lock:
            self._free.append(slot)

    def reset(self, slot: int) -> None:
        """Start a new episode in ``slot`` (clears its ensembling buffer and history)."""
        with self._compute:
            self.policy.reset(env_ids=[slot])

    # --- requests --------------------------------------------------------------------------
    def submit(self, slot: int, obs: dict, return_chunk: bool = False) -> Future:
        """obs: one robot's observation with batch dimension 1 (as Session.decode makes it).
        The future resolves to (action float32[A], chunk float32[q, A] or None, start time, batch size)."""
        fut: Future = Future()
        with self._wake:
            self._queue.append((slot, obs, return_chunk, fut))
            self._wake.notify()
        return fut

    def shutdown(self) -> None:
        with self._wake:
            self._stop = True
            self._wake.notify()

    def _run(self) -> None:
        import time

        while True:
            with self._wake:
                while not self._queue and not self._stop:
                    self._wake.wait()
                if self._stop:
                    for *_, fut in self._queue:
                        fut.cancel()
                    return
                batch, self._queue = self._queue[:self.max_batch], self._queue[self.max_batch:]
            t0 = time.perf_counter()
            try:
                actions, chunks = self._act(batch)
            except Exception:  # one bad observation must not fail the others: run them one by one
                for item in batch:
                    try:
                        a, c = self._act([item])
                        item[3].set_result((a[0], None if c is None else c[0], t0, 1))
                    except Exception as e:  # noqa: PERF203
                        item[3].set_exception(e)
                continue
            self.batches.append(len(batch))
            for j, (_, _, want_chunk, fut) in enumerate(batch):
                fut.set_result((actions[j], chunks[j] if (want_chunk and chunks is not None) else None, t0,
                                len(batch)))

    def _act(self, batch) -> tuple[np.ndarray, np.ndarray | None]:
        obs = [b[1] for b in batch]
        stacked: dict = {}
        if "images" in obs[0]:
            stacked["images"] = {c: np.concatenate([o["images"][c] for o in obs]) for c in obs[0]["images"]}
        for key in ("proprio", "state"):
            if all(key in o for o in obs):
                stacked[key] = np.concatenate([o[key] for o in obs])
        if all("instruction" in o for o in obs):
            stacked["instruction"] = [o["instruction"] for o in obs]
        elif any("instruction" in o for o in obs):
            raise ObservationError("key 'instruction' is missing")
        slots = np.array([b[0] for b in batch])
        dev = str(self.policy.device).split(":")[0]
        ctx = torch.autocast(dev, dtype=torch.bfloat16) if self.precision == "bf16" else contextlib.nullcontext()
        with self._compute, ctx:
            try:
                actions = self.policy.act(stacked, env_ids=slots)
            except ObservationError as e:
                raise ProtocolError("bad_observation", str(e)) from None
            chunk = self.policy.last_chunk
        # In open-loop mode only the slots that re-planned have a chunk; the rows then do not map 1:1.
        chunks = chunk if chunk is not None and len(chunk) == len(batch) and self.policy.mode != "open_loop" else None
        return np.asarray(actions, np.float32), None if chunks is None else np.asarray(chunks, np.float32)
