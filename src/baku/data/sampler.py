"""Training windows: observation history h, action chunk q, explicit padding masks.

A window is anchored at step t of an episode of length L (t is the *current* step, the
last of the history). It holds

- observations at steps t-h+1 … t; steps before 0 repeat frame 0 and are flagged in
  ``obs_mask`` (False = padding),
- for each of those h steps s, the chunk of actions s … s+q-1; steps past L-1 repeat the
  last action and are flagged in ``action_mask`` so that the loss ignores them (the
  reference trains on zero-padding instead, teaching "gripper 0" at episode ends).

Batches are a pure function of (seed, step): a resumed run, or a run on N ranks that
each take their shard of the global batch, sees exactly the samples of a single
uninterrupted run.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from baku.data.augment import check as augment_check, draw_shifts, random_shift
from baku.data.store import EpisodeStore


def split_episodes(store: EpisodeStore, val_fraction: float, seed: int = 0,
                   episodes: list[int] | None = None) -> tuple[list[int], list[int]]:
    """Split episode ids (``episodes``, default all) into train / validation: round(val_fraction x n) of each
    task's n episodes, drawn with ``seed``, keeping at least one training episode per task (0 = no split)."""
    rng = np.random.default_rng(seed)
    by_task: dict[str, list[int]] = {}
    for i in (range(len(store)) if episodes is None else episodes):
        by_task.setdefault(store.episodes[i]["task"], []).append(int(i))
    train, val = [], []
    for ids in by_task.values():
        ids = list(rng.permutation(ids))
        n_val = min(int(round(val_fraction * len(ids))), len(ids) - 1)
        val += ids[:n_val]
        train += ids[n_val:]
    return sorted(int(i) for i in train), sorted(int(i) for i in val)


@dataclass
class Batch:
    """A batch of windows as numpy arrays (uint8 images until they reach the model).

    images: uint8[B, T, V, H, W, 3] (V cameras in ``WindowSampler.cameras`` order), or None
    proprio: float32[B, T, P] or None;  state: float32[B, T, S] or None
    actions: float32[B, T, q, A];  action_mask: bool[B, T, q];  obs_mask: bool[B, T]
    instruction: int64[B], index into ``store.instructions``;  task: int64[B]
    goal_images: uint8[B, V, H, W, 3] or None (goal-image prompts)
    """

    images: np.ndarray | None
    proprio: np.ndarray | None
    state: np.ndarray | None
    actions: np.ndarray
    action_mask: np.ndarray
    obs_mask: np.ndarray
    instruction: np.ndarray
    task: np.ndarray
    goal_images: np.ndarray | None = None

    def as_dict(self) -> dict[str, np.ndarray]:
        return {k: v for k, v in self.__dict__.items() if v is not None}


class WindowSampler:
    """Draws windows from ``episodes`` of ``store``; task-balanced (paper) or frame-balanced."""

    def __init__(self, store: EpisodeStore, episodes: list[int] | None = None, history: int = 1, chunk: int = 10,
                 balance: str = "task", seed: int = 0, cameras: list[str] | None = None, goal: str = "text",
                 goal_k: int = 30, goal_jitter: int = 0, augment: str = "none", augment_pad: int = 4):
        if history < 1 or chunk < 1:
            raise ValueError(f"history and chunk must be >= 1, got history={history} chunk={chunk}")
        if balance not in ("task", "frame"):
            raise ValueError(f"balance must be 'task' or 'frame', got {balance!r}")
        if goal not in ("text", "goal", "intermediate_goal"):
            raise ValueError(f"goal must be text, goal or intermediate_goal, got {goal!r}")
        augment_check(augment, augment_pad)
        self.augment, self.augment_pad = augment, augment_pad
        self.store, self.h, self.q, self.balance, self.seed = store, history, chunk, balance, seed
        self.goal, self.goal_k, self.goal_jitter = goal, goal_k, goal_jitter
        self.episodes = np.array(sorted(episodes if episodes is not None else range(len(store))), dtype=np.int64)
        if len(self.episodes) == 0:
            raise ValueError("the sampler was given no episodes")
        self.cameras = cameras if cameras is not None else store.cameras
        self.lengths = store.lengths[self.episodes]
        self.instr_index = {s: i for i, s in enumerate(store.instructions)}
        self.task_index = {s: i for i, s in enumerate(store.tasks)}
        tasks = np.array([self.task_index[store.episodes[e]["task"]] for e in self.episodes])
        self.task_groups = [np.flatnonzero(tasks == t) for t in np.unique(tasks)]
        self.same_task = {int(e): self.episodes[g] for g in self.task_groups for e in self.episodes[g]}
        self.cum = np.cumsum(self.lengths)

    @property
    def num_frames(self) -> int:
        return int(self.cum[-1])

    def draw(self, step: int, batch_size: int) -> tuple[np.ndarray, np.ndarray]:
        """Episode ids [B] and anchor steps [B] of global batch ``step`` (deterministic)."""
        rng = np.random.default_rng([self.seed, step])
        if self.balance == "frame":
            flat = rng.integers(0, self.num_frames, batch_size)
            pos = np.searchsorted(self.cum, flat, side="right")
            anchors = flat - np.concatenate([[0], self.cum])[pos]
        else:
            groups = rng.integers(0, len(self.task_groups), batch_size)
            pos = np.array([g[rng.integers(0, len(g))] for g in (self.task_groups[i] for i in groups)])
            anchors = (rng.random(batch_size) * self.lengths[pos]).astype(np.int64)
        return self.episodes[pos], anchors

    def batch(self, step: int, batch_size: int, rank: int = 0, world: int = 1) -> Batch:
        """This rank's shard of global batch ``step`` (global size ``batch_size``, divisible by ``world``:
        the trainer refuses other sizes at start-up, since a remainder would be dropped silently)."""
        if batch_size % world:
            raise ValueError(f"a global batch of {batch_size} does not split into {world} equal shards")
        eps, anchors = self.draw(step, batch_size)
        goal_eps = self.draw_goal_episodes(eps, np.random.default_rng([self.seed, step, 1]))
        jitter = self.draw_goal_jitter(len(eps), np.random.default_rng([self.seed, step, 2]))
        per = batch_size // world
        sl = slice(rank * per, (rank + 1) * per)
        out = self.fetch(eps[sl], anchors[sl], None if goal_eps is None else goal_eps[sl],
                         None if jitter is None else jitter[sl])
        if self.augment == "shift" and out.images is not None:
            # drawn for the global batch, then sliced: the same shifts whatever the number of ranks
            shifts = draw_shifts(np.random.default_rng([self.seed, step, 3]), batch_size, len(self.cameras),
                                 self.augment_pad)
            out.images = random_shift(out.images, shifts[sl], self.augment_pad)
        return out

    def draw_goal_episodes(self, eps: np.ndarray, rng: np.random.Generator) -> np.ndarray | None:
        """For goal prompts: another demonstration of the same task (itself if it is the only one)."""
        if self.goal != "goal":
            return None
        out = []
        for e in eps.tolist():
            pool = self.same_task[e]
            others = pool[pool != e]
            out.append(int((others if len(others) else pool)[rng.integers(0, len(others) or len(pool))]))
        return np.array(out, np.int64)

    def draw_goal_jitter(self, n: int, rng: np.random.Generator) -> np.ndarray | None:
        """For intermediate goals: offsets [n] in [-J, J) added to goal_k (J = ``goal_jitter``, as the
        reference's ``randint(-30, 30)``), so the policy does not learn one fixed look-ahead."""
        if self.goal != "intermediate_goal":
            return None
        return rng.integers(-self.goal_jitter, self.goal_jitter, n) if self.goal_jitter else np.zeros(n, np.int64)

    def goal_frames(self, eps: np.ndarray, anchors: np.ndarray, goal_eps: np.ndarray | None,
                    jitter: np.ndarray | None = None) -> np.ndarray:
        """uint8[B, V, H, W, 3]: the last frame of ``goal_eps`` (goal) or, in the same demo, frame
        min(t + k + jitter, L - 1), never one before the current step t (jitter [B] or None = 0)."""
        st = self.store
        H, W, _ = st.keys[f"images.{self.cameras[0]}"]["shape"]
        out = np.empty((len(eps), len(self.cameras), H, W, 3), np.uint8)
        for b, (ep, t) in enumerate(zip(eps.tolist(), anchors.tolist())):
            if self.goal == "goal":
                src = int(goal_eps[b])
                row = int(st.episodes[src]["length"]) - 1
            else:
                ahead = max(0, self.goal_k + (0 if jitter is None else int(jitter[b])))
                src, row = ep, min(t + ahead, int(st.episodes[ep]["length"]) - 1)
            for v, cam in enumerate(self.cameras):
                out[b, v] = st.read(src, f"images.{cam}", row, row + 1)[0]
        return out

    def fetch(self, eps: np.ndarray, anchors: np.ndarray, goal_eps: np.ndarray | None = None,
              goal_jitter: np.ndarray | None = None) -> Batch:
        st, h, q = self.store, self.h, self.q
        B = len(eps)
        act_dim = st.dim("actions")
        actions = np.empty((B, h, q, act_dim), np.float32)
        action_mask = np.empty((B, h, q), bool)
        obs_mask = np.empty((B, h), bool)
        images = None
        if self.cameras:
            H, W, _ = st.keys[f"images.{self.cameras[0]}"]["shape"]
            images = np.empty((B, h, len(self.cameras), H, W, 3), np.uint8)
        low = {k: np.empty((B, h, st.dim(k)), np.float32) for k in ("proprio", "state") if k in st.keys}
        steps = np.arange(h)
        offs = np.arange(q)
        for b, (ep, t) in enumerate(zip(eps.tolist(), anchors.tolist())):
            L = int(st.episodes[ep]["length"])
            obs_t = t - h + 1 + steps  # [h]
            obs_mask[b] = obs_t >= 0
            obs_rows = np.clip(obs_t, 0, L - 1)
            act_t = obs_rows[:, None] + offs[None, :]  # [h, q]
            action_mask[b] = (act_t < L) & obs_mask[b][:, None]
            a = st.read_rows(ep, "actions", np.clip(act_t, 0, L - 1).reshape(-1))
            actions[b] = a.reshape(h, q, act_dim)
            for k, arr in low.items():
                arr[b] = st.read_rows(ep, k, obs_rows)
            for v, cam in enumerate(self.cameras):
                images[b, :, v] = st.read_rows(ep, f"images.{cam}", obs_rows)
        instr = np.array([self.instr_index[st.episodes[e]["instruction"]] for e in eps.tolist()], np.int64)
        task = np.array([self.task_index[st.episodes[e]["task"]] for e in eps.tolist()], np.int64)
        goal = None
        if self.goal != "text" and self.cameras:
            if self.goal == "goal" and goal_eps is None:
                goal_eps = self.draw_goal_episodes(eps, np.random.default_rng([self.seed, int(eps.sum())]))
            if self.goal == "intermediate_goal" and goal_jitter is None:
                goal_jitter = self.draw_goal_jitter(B, np.random.default_rng([self.seed, int(eps.sum()), 2]))
            goal = self.goal_frames(eps, anchors, goal_eps, goal_jitter)
        return Batch(images, low.get("proprio"), low.get("state"), actions, action_mask, obs_mask, instr, task,
                     goal)
