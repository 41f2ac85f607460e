"""Replay buffer of n-step transitions, built as transitions arrive.

Each stored row is ``(obs_t, a_t, R, gamma^k, obs_{t+k})`` with ``R = sum_{i<k} gamma^i r_{t+i}``,
``k = n`` inside an episode and ``k < n`` for the last steps before a time-limit end. DMC
episodes end only by the time limit (no terminal state), so every row bootstraps from
``obs_{t+k}`` with discount ``gamma^k`` (DrQ-v2 does the same: its discount is 1 at the end).

Arrays: obs / next_obs float32[C, S], action float32[C, A], reward / discount float32[C, 1].
"""

from __future__ import annotations

from collections import deque

import numpy as np
import torch


class NStepReplay:
    def __init__(self, state_dim: int, action_dim: int, capacity: int, nstep: int = 3, gamma: float = 0.99):
        self.capacity, self.nstep, self.gamma = int(capacity), int(nstep), float(gamma)
        self.obs = np.zeros((self.capacity, state_dim), np.float32)
        self.next_obs = np.zeros((self.capacity, state_dim), np.float32)
        self.action = np.zeros((self.capacity, action_dim), np.float32)
        self.reward = np.zeros((self.capacity, 1), np.float32)
        self.discount = np.zeros((self.capacity, 1), np.float32)
        self.size = self.pos = 0
        self._pending: deque = deque()

    def __len__(self) -> int:
        return self.size

    def _put(self, obs, act, ret, disc, nxt) -> None:
        i = self.pos
        self.obs[i], self.action[i], self.reward[i, 0], self.discount[i, 0], self.next_obs[i] = obs, act, ret, disc, nxt
        self.pos = (self.pos + 1) % self.capacity
        self.size = min(self.size + 1, self.capacity)

    def _emit_front(self, nxt) -> None:
        ret, g = 0.0, 1.0
        for (_, _, r) in self._pending:
            ret += g * r
            g *= self.gamma
        obs, act, _ = self._pending.popleft()
        self._put(obs, act, ret, g, nxt)

    def add(self, obs: np.ndarray, action: np.ndarray, reward: float, next_obs: np.ndarray, last: bool) -> None:
        """One step ``obs --action--> next_obs`` with ``reward``; ``last`` = the episode's time limit was hit."""
        self._pending.append((np.asarray(obs, np.float32), np.asarray(action, np.float32), float(reward)))
        if len(self._pending) == self.nstep:
            self._emit_front(next_obs)
        if last:
            while self._pending:
                self._emit_front(next_obs)

    def sample(self, batch: int, rng: np.random.Generator) -> dict[str, torch.Tensor]:
        idx = rng.integers(0, self.size, size=batch)
        return {"obs": torch.from_numpy(self.obs[idx]), "action": torch.from_numpy(self.action[idx]),
                "reward": torch.from_numpy(self.reward[idx]), "discount": torch.from_numpy(self.discount[idx]),
                "next_obs": torch.from_numpy(self.next_obs[idx])}

    # --- checkpoint (filled rows only) ------------------------------------------------------
    def tensors(self) -> dict[str, torch.Tensor]:
        n = self.size
        out = {f"replay.{k}": torch.from_numpy(getattr(self, k)[:n].copy())
               for k in ("obs", "next_obs", "action", "reward", "discount")}
        out["replay.pos"] = torch.tensor([self.pos], dtype=torch.int64)
        return out

    def load_tensors(self, t: dict[str, torch.Tensor]) -> None:
        n = int(t["replay.obs"].shape[0])
        for k in ("obs", "next_obs", "action", "reward", "discount"):
            getattr(self, k)[:n] = t[f"replay.{k}"].numpy()
        self.size, self.pos = n, int(t["replay.pos"][0])
        self._pending.clear()  # a checkpoint is taken at an episode boundary: nothing pending
