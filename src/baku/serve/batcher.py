"""Micro-batching: requests of different sessions that arrive together run as one forward pass.

One ``Policy`` holds a slot per session (``Policy.reset(num_envs=max_sessions)``); its
temporal-ensembling buffers and observation histories are per slot, so every session
keeps its own episode state exactly as if it had a Policy of its own (the tests compare
the two). The single inference thread takes *everything* queued when it becomes free and
calls ``policy.act(stacked_obs, env_ids=slots)`` once: with N robots the server does one
batched forward instead of N sequential ones, which cuts the per-call overhead (kernel
launches, Python, small-GEMM inefficiency) that dominates small models. A lone robot
never waits for company: a request starts as soon as the thread is idle. With ``inline`` (opt-in: off by
default, since it measured a worse median for a slightly better tail) such a request does not even change
threads: ``run_or_submit``, called by the server's decode worker, runs it right there when nothing is
queued or running, which saves the hand-over to the inference thread and back (a wake-up of each; the 1-robot tail is where it shows). Requests that
arrive meanwhile queue and run together on the inference thread once it is done, as before.

Two guarantees the server relies on:
- **Instructions arrive embedded.** ``submit(..., embedding=...)`` carries the instruction's
  embedding (the server's bounded ``InstructionTable`` computed it off this thread), so the
  policy's own embed-and-cache-forever path never runs here and the inference thread never
  waits for the text encoder.
- **A non-finite result changes nothing.** A finite but extreme input (proprio 1e30) can give
  NaN actions; the slot's ensembling buffer, chunk executor and history are copied before the
  forward and restored for every row whose chunk or action is not finite, and that request
  fails with ``non_finite_output``; the next request sees the state as it was before.
"""

from __future__ import annotations

import contextlib
import threading
import time
from concurrent.futures import Future

import numpy as np
import torch

from baku.policy import ObservationError, Policy
from baku.serve.protocol import ProtocolError


class _RetryAlone(Exception):
    """A batch whose failing row cannot be told apart: its requests are run one by one."""


class BatchedPolicy:
    """policy: a Policy used only by this object (its model may be shared). max_batch: requests per forward.
    inline: ``run_or_submit`` runs a request that finds the policy idle on the caller's thread."""

    def __init__(self, policy: Policy, max_sessions: int = 64, max_batch: int = 32, precision: str = "fp32",
                 inline: bool = False):
        if precision not in ("fp32", "bf16"):
            raise ValueError(f"precision {precision!r} is not fp32 or bf16")
        self.policy, self.max_batch, self.precision = policy, int(max_batch), precision
        self.inline = bool(inline)
        self._busy = False  # a batch is being computed (on the inference thread or inline)
        policy.reset(num_envs=int(max_sessions))
        self._free = list(range(int(max_sessions)))[::-1]
        self._lock = threading.Lock()       # guards the queue and the free list
        self._compute = threading.Lock()    # guards the policy's state (act / reset)
        self._queue: list[tuple[int, dict, bool, Future]] = []
        self._wake = threading.Condition(self._lock)
        self._stop = False
        self.batches: list[int] = []  # sizes of the batches run (for stats and tests)
        self._policy_embed = policy.embed_instructions  # used only for requests that carry no embedding
        self._batch_emb: dict[str, np.ndarray] = {}
        policy.embed_instructions = self._embeddings  # see the module docstring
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
    def submit(self, slot: int, obs: dict, return_chunk: bool = False, embedding: np.ndarray | None = None) -> Future:
        """obs: one robot's observation with batch dimension 1 (as Session.decode makes it); embedding:
        float32[D] of ``obs["instruction"]`` (the server always passes it).
        The future resolves to (action float32[A], chunk float32[q, A] or None, start time, batch size,
        whether it ran inline)."""
        item = self._item(slot, obs, return_chunk, embedding)
        with self._wake:
            self._queue.append(item)
            self._wake.notify()
        return item[3]

    @staticmethod
    def _item(slot: int, obs: dict, return_chunk: bool, embedding: np.ndarray | None) -> tuple:
        """A queue entry (slot, obs carrying its embedding, return_chunk, future)."""
        if embedding is not None:
            obs = {**obs, "_embedding": np.asarray(embedding, np.float32)}
        return slot, obs, return_chunk, Future()

    def run_or_submit(self, slot: int, obs: dict, return_chunk: bool = False,
                      embedding: np.ndarray | None = None) -> Future:
        """``submit``, except that a request finding nothing queued or running is computed on the calling
        thread before this returns (its future is then done). Call it from a worker thread, never from an
        event loop: it may take a forward pass's time."""
        if not self.inline:
            return self.submit(slot, obs, return_chunk, embedding)
        item = self._item(slot, obs, return_chunk, embedding)
        fut = item[3]
        with self._wake:
            if self._queue or self._busy or self._stop:
                self._queue.append(item)
                self._wake.notify()
                return fut
            self._busy = True
        try:
            self._finish([item], inline=True)
        finally:
            with self._wake:
                self._busy = False
                if self._queue:  # arrived during this forward: the inference thread takes them together
                    self._wake.notify()
        return fut

    def shutdown(self) -> None:
        with self._wake:
            self._stop = True
            self._wake.notify()

    def _run(self) -> None:
        while True:
            with self._wake:
                while (not self._queue or self._busy) and not self._stop:
                    self._wake.wait()
                if self._stop:
                    for *_, fut in self._queue:
                        fut.cancel()
                    return
                batch, self._queue = self._queue[:self.max_batch], self._queue[self.max_batch:]
                self._busy = True
            try:
                self._finish(batch)
            finally:
                with self._wake:
                    self._busy = False

    def _finish(self, batch: list, inline: bool = False) -> None:
        """Compute one batch and resolve its futures (inline: on the thread that submitted it)."""
        t0 = time.perf_counter()
        try:
            results = self._act(batch)
        except Exception:  # one bad observation must not fail the others: run them one by one
            results = []
            for item in batch:
                try:
                    results.append(self._act([item])[0])
                except Exception as e:  # noqa: PERF203
                    results.append(e)
            n = 1
        else:
            n = len(batch)
            self.batches.append(n)
        for (_, _, want_chunk, fut), r in zip(batch, results):
            if isinstance(r, Exception):
                fut.set_exception(r)
            else:
                fut.set_result((r[0], r[1] if want_chunk else None, t0, n, inline))

    def _embeddings(self, texts: list[str]) -> np.ndarray:
        """Policy.embed_instructions while a batch runs: the embeddings its requests carried."""
        if all(t in self._batch_emb for t in texts):
            return np.stack([self._batch_emb[t] for t in texts])
        return self._policy_embed(texts)

    def _act(self, batch) -> list:
        """Run one batch; per request (action float32[A], chunk float32[q, A] | None) or the exception."""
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
            snaps = [self.policy.env_state(int(s)) for s in slots]
            self._batch_emb = {o["instruction"].strip(): o["_embedding"] for o in obs
                               if "_embedding" in o and isinstance(o.get("instruction"), str)}
            try:
                actions = np.asarray(self.policy.act(stacked, env_ids=slots), np.float32)
            except Exception as e:  # whatever failed, the slots are as before (the rows are retried alone)
                for s, snap in zip(slots, snaps):
                    self.policy.restore_env_state(int(s), snap)
                if isinstance(e, ObservationError):
                    raise ProtocolError("bad_observation", str(e)) from None
                raise
            finally:
                self._batch_emb = {}
            chunk = self.policy.last_chunk
            # In open-loop mode only the slots that re-planned have a chunk; the rows then do not map 1:1.
            rows = chunk is not None and len(chunk) == len(batch) and self.policy.mode != "open_loop"
            chunks = np.asarray(chunk, np.float32) if rows else None
            ok = np.isfinite(actions).all(axis=1)
            if chunks is not None:
                ok &= np.isfinite(chunks).all(axis=(1, 2))
            elif chunk is not None and not np.isfinite(chunk).all():
                if len(batch) > 1:  # open loop: which re-planned row was it? Undo all, retry them one by one
                    for s, snap in zip(slots, snaps):
                        self.policy.restore_env_state(int(s), snap)
                    raise _RetryAlone
                ok[:] = False
            for j in np.flatnonzero(~ok):
                self.policy.restore_env_state(int(slots[j]), snaps[j])
        out: list = []
        for j in range(len(batch)):
            if ok[j]:
                out.append((actions[j], None if chunks is None else chunks[j]))
            else:
                out.append(ProtocolError("non_finite_output", "the policy's action for this observation is not "
                                         "finite (an input far outside the training range?); the session's state is "
                                         "unchanged"))
        return out
