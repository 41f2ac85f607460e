"""Exponential temporal ensembling over overlapping action chunks (numpy only).

The policy is queried every step. The chunk predicted at step s proposes actions for
steps s … s+q-1. At step t the candidates are the chunks of steps t-q+1 … t that exist
(an explicit validity mask; the reference instead drops any chunk containing an exact 0),
ordered oldest first with i = 0 the oldest, weighted w_i = exp(-m i) / sum_j exp(-m j)
(paper, m = 0.01). State is a ring buffer of q chunks per environment, O(q^2 A) memory
however long the episode (the reference keeps an L x (L+q) buffer and overflows past the
longest demo).
"""

from __future__ import annotations

import numpy as np


class TemporalEnsembler:
    """Per-environment ensembling state.

    update(chunks [N, q, A], env_ids [N]) -> actions [N, A] for the current step, then advances
    those environments by one step. ``reset(env_ids)`` starts new episodes.
    """

    def __init__(self, num_envs: int, chunk: int, action_dim: int, m: float = 0.01):
        self.n, self.q, self.a, self.m = num_envs, chunk, action_dim, float(m)
        self.buf = np.zeros((num_envs, chunk, chunk, action_dim), np.float64)
        self.slot_step = np.full((num_envs, chunk), -1, np.int64)
        self.valid = np.zeros((num_envs, chunk), bool)
        self.t = np.zeros(num_envs, np.int64)

    def reset(self, env_ids=None) -> None:
        ids = slice(None) if env_ids is None else np.asarray(env_ids)
        self.valid[ids] = False
        self.slot_step[ids] = -1
        self.t[ids] = 0

    def update(self, chunks: np.ndarray, env_ids=None) -> np.ndarray:
        ids = np.arange(self.n) if env_ids is None else np.asarray(env_ids)
        chunks = np.asarray(chunks, np.float64)
        if chunks.shape != (len(ids), self.q, self.a):
            raise ValueError(f"chunks have shape {chunks.shape}, expected {(len(ids), self.q, self.a)}")
        t = self.t[ids]
        slot = t % self.q
        self.buf[ids, slot] = chunks
        self.slot_step[ids, slot] = t
        self.valid[ids, slot] = True
        age = t[:, None] - self.slot_step[ids]                                   # [N, q]
        cand = self.valid[ids] & (age >= 0) & (age < self.q)
        # Rank candidates oldest first: i = number of candidates strictly older.
        older = cand[:, None, :] & (age[:, None, :] > age[:, :, None])            # [N, q(self), q(other)]
        rank = older.sum(-1)
        w = np.where(cand, np.exp(-self.m * rank), 0.0)
        w /= w.sum(-1, keepdims=True)
        rows = self.buf[ids[:, None], np.arange(self.q)[None, :], np.clip(age, 0, self.q - 1)]  # [N, q, A]
        self.t[ids] += 1
        return (w[..., None] * rows).sum(1).astype(np.float32)


class ChunkExecutor:
    """Open-loop chunk execution: a new chunk is needed every q steps (``needs_query``)."""

    def __init__(self, num_envs: int, chunk: int, action_dim: int):
        self.q = chunk
        self.buf = np.zeros((num_envs, chunk, action_dim), np.float32)
        self.pos = np.full(num_envs, chunk, np.int64)

    def reset(self, env_ids=None) -> None:
        self.pos[slice(None) if env_ids is None else np.asarray(env_ids)] = self.q

    def needs_query(self) -> np.ndarray:
        return self.pos >= self.q

    def update(self, chunks: np.ndarray | None, query_ids=None, step_ids=None) -> np.ndarray:
        """Store new chunks [len(query_ids), q, A] for the envs that needed one, then return the actions
        [len(step_ids), A] of the envs stepped now (default all) and advance only those."""
        if chunks is not None and len(chunks):
            ids = np.asarray(query_ids)
            self.buf[ids] = chunks
            self.pos[ids] = 0
        ids = np.arange(len(self.pos)) if step_ids is None else np.asarray(step_ids)
        out = self.buf[ids, np.minimum(self.pos[ids], self.q - 1)].copy()
        self.pos[ids] += 1
        return out
