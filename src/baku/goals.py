"""Goal images for goal-conditioned policies at evaluation time (``model.prompt=goal|intermediate_goal``).

As in training, and unlike the authors' evaluation (which re-samples the demonstration at every
step and feeds 0-255 pixels to a network trained on 0-1): the demonstration is chosen once per
episode, from the held-out (validation) demonstrations of the env's task when there are any,
and its frames go to the policy as uint8, scaled by the model exactly as in training.

- ``goal``: the demonstration's last frame, for the whole episode.
- ``intermediate_goal``: at step t, the demonstration's frame min(t + k, L - 1), k exactly (training
  jitters it by ``data.goal_jitter``; the reference evaluates with k exactly too).

The policy gets these frames after the instruction (both, as the reference) unless it was trained with
``model.language=false``.
"""

from __future__ import annotations

import numpy as np

from baku.data.store import DatasetError, EpisodeStore


class GoalProvider:
    """goal(env_id, t) -> uint8[V, H, W, 3] for the demonstration chosen by reset(env_id, task)."""

    def __init__(self, store: EpisodeStore, cameras: list[str], mode: str, k: int, episodes: list[int] | None = None,
                 seed: int = 0):
        if mode not in ("goal", "intermediate_goal"):
            raise ValueError(f"GoalProvider needs mode goal or intermediate_goal, got {mode!r}")
        self.store, self.cameras, self.mode, self.k = store, cameras, mode, k
        self.rng = np.random.default_rng(seed)
        pool = episodes if episodes else list(range(len(store)))
        self.by_task: dict[str, list[int]] = {}
        for i in pool:
            self.by_task.setdefault(store.episodes[i]["task"], []).append(i)
        self.chosen: dict[int, tuple[int, np.ndarray]] = {}

    @classmethod
    def from_policy(cls, policy, dataset: str | None = None, seed: int = 0) -> "GoalProvider":
        ds = (policy.meta.get("dataset") or {})
        path = dataset or ds.get("path")
        if not path:
            raise DatasetError("this goal-conditioned checkpoint records no dataset; pass the dataset that holds "
                               "its demonstrations")
        store = EpisodeStore(path)
        return cls(store, policy.model.cameras, policy.cfg.model.prompt, policy.cfg.data.goal_k,
                   ds.get("val_episode_ids") or None, seed)

    def has_task(self, task: str) -> bool:
        return bool(self._ids(task))

    def _ids(self, task: str) -> list[int]:
        return self.by_task.get(task) or [e["id"] for e in self.store.episodes if e["task"] == task]

    def reset(self, env_id: int, task: str, seed: int | None = None) -> int:
        """Choose this episode's demonstration for ``task`` (drawn from ``seed`` when given, so an
        evaluation episode gets the same goal whatever ran before it); returns its episode id."""
        ids = self._ids(task)
        if not ids:
            raise DatasetError(f"no demonstration of task {task!r} in {self.store.root} to take goal images from")
        rng = self.rng if seed is None else np.random.default_rng(seed)
        ep = int(ids[rng.integers(0, len(ids))])
        L = int(self.store.episodes[ep]["length"])
        # One read per episode: the goal frame (goal) or the whole demonstration (intermediate_goal),
        # so the policy step never touches the disk.
        lo = L - 1 if self.mode == "goal" else 0
        frames = np.stack([self.store.read(ep, f"images.{c}", lo, L) for c in self.cameras], 1)  # [n, V, H, W, 3]
        self.chosen[env_id] = (ep, frames)
        return ep

    def goal(self, env_id: int, t: int) -> np.ndarray:
        """uint8[V, H, W, 3]: the goal frame for step ``t`` of this env's episode."""
        _, frames = self.chosen[env_id]
        return frames[0] if self.mode == "goal" else frames[min(t + self.k, len(frames) - 1)]
