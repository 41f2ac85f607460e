"""Instruction -> embedding for the server: bounded in memory, computed off the request path.

A policy knows the instructions it was trained on (their embeddings ship in the checkpoint).
A new instruction must go through MiniLM, which takes tens of milliseconds per string (and
seconds to load the first time). Two things could go wrong on a server shared by robots:

- **Memory.** Every distinct string a client sends would otherwise be kept forever (the
  policy's table and the text encoder's cache). Here the trained instructions are fixed and
  new ones live in an LRU of ``capacity`` entries; strings longer than ``max_chars`` are
  refused (MiniLM reads only its first 128 word pieces anyway).
- **Latency.** Embedding on the threads that decode every robot's request lets one client's
  new instructions stall another robot. Here one dedicated worker embeds, with a queue of at
  most ``max_pending`` strings; when it is full the request is refused with ``busy`` (the
  client retries) rather than queued without bound. A robot whose instruction is known or
  cached is never behind that worker.

``embed_fn(texts) -> float32[len(texts), D]`` is injectable (tests pass a slow or fake one).
"""

from __future__ import annotations

import threading
from collections import OrderedDict
from concurrent.futures import Future
from typing import Callable

import numpy as np

from baku.serve.protocol import ProtocolError, short


def embed_uncached(texts: list[str]) -> np.ndarray:
    """MiniLM embeddings float32[N, 384] that the text encoder does not keep (this module's LRU does)."""
    from baku.models import text

    return text.embed(texts, cache=False)


class InstructionTable:
    """known: {instruction: float32[D]} (never evicted); embed_fn: None = new instructions are refused."""

    def __init__(self, known: dict[str, np.ndarray], embed_fn: Callable[[list[str]], np.ndarray] | None,
                 capacity: int = 32, max_chars: int = 1000, max_pending: int = 2):
        if capacity < 0 or max_chars < 1 or max_pending < 1:
            raise ValueError("capacity must be >= 0, max_chars and max_pending >= 1")
        self.known = {k: np.asarray(v, np.float32) for k, v in known.items()}
        self.embed_fn = embed_fn
        self.capacity, self.max_chars, self.max_pending = int(capacity), int(max_chars), int(max_pending)
        self._lru: OrderedDict[str, np.ndarray] = OrderedDict()
        self._pending: dict[str, Future] = {}     # text -> future, in the order they were asked for
        self._lock = threading.Lock()
        self._wake = threading.Condition(self._lock)
        self._stop = False
        self.embedded = 0                         # how many strings the worker embedded (stats, tests)
        self._thread: threading.Thread | None = None

    @property
    def accepts_new(self) -> bool:
        return self.embed_fn is not None

    def __len__(self) -> int:
        """Entries held besides the trained instructions (at most ``capacity``)."""
        return len(self._lru)

    def check(self, text) -> str:
        """The instruction as the policy will see it (stripped); ProtocolError if it can never be served."""
        if not isinstance(text, str):
            raise ProtocolError("bad_observation", f"key 'instruction' must be a string, got {type(text).__name__}")
        text = text.strip()
        if not text:
            raise ProtocolError("bad_observation", "key 'instruction' is empty")
        if len(text) > self.max_chars:
            raise ProtocolError("bad_observation", f"key 'instruction' is {len(text)} characters long, more than "
                                                   f"this server's limit of {self.max_chars}")
        if text not in self.known and not self.accepts_new:
            known = sorted(self.known)
            raise ProtocolError("bad_observation", f"instruction {short(text)} is not one this policy was trained "
                                                   f"on and the server refuses new ones; known: {short(known, 400)}")
        return text

    def get(self, text: str) -> np.ndarray | None:
        """The embedding if it is at hand (trained or cached), else None. Never blocks on the worker."""
        v = self.known.get(text)
        if v is not None:
            return v
        with self._lock:
            v = self._lru.get(text)
            if v is not None:
                self._lru.move_to_end(text)
            return v

    def request(self, text: str) -> Future:
        """A future of the embedding of a checked, not-at-hand instruction; ProtocolError("busy") when
        ``max_pending`` other strings already wait for the worker."""
        fut: Future = Future()
        with self._wake:
            v = self._lru.get(text)
            if v is not None or text in self.known:
                fut.set_result(v if v is not None else self.known[text])
                return fut
            if text in self._pending:     # another robot asked for the same string: share its future
                return self._pending[text]
            if len(self._pending) >= self.max_pending:
                raise ProtocolError("busy", f"the server is embedding {len(self._pending)} other new instructions; "
                                            "retry shortly (or use an instruction the policy knows)")
            self._pending[text] = fut
            if self._thread is None:
                self._thread = threading.Thread(target=self._run, name="baku-embed", daemon=True)
                self._thread.start()
            self._wake.notify()
        return fut

    def close(self) -> None:
        with self._wake:
            self._stop = True
            self._wake.notify()

    def _run(self) -> None:
        while True:
            with self._wake:
                while not self._pending and not self._stop:
                    self._wake.wait()
                if self._stop:
                    for f in self._pending.values():
                        f.cancel()
                    return
                text, fut = next(iter(self._pending.items()))
            try:
                v = np.asarray(self.embed_fn([text]), np.float32)[0]
                if not np.isfinite(v).all():
                    raise ProtocolError("internal", "the text encoder returned a non-finite embedding")
            except Exception as e:  # noqa: BLE001 - handed to whoever waits for this string
                with self._lock:
                    self._pending.pop(text, None)
                fut.set_exception(e if isinstance(e, ProtocolError) else
                                  ProtocolError("internal", f"embedding the instruction failed: {type(e).__name__}: "
                                                            f"{short(str(e))}"))
                continue
            with self._lock:
                self._pending.pop(text, None)
                if self.capacity:
                    self._lru[text] = v
                    while len(self._lru) > self.capacity:
                        self._lru.popitem(last=False)
                self.embedded += 1
            fut.set_result(v)
