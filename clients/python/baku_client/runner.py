"""Run an exported BAKU policy in-process on the robot computer: no server, no PyTorch (onnxruntime + numpy).

    from baku_client.runner import LocalPolicy
    policy = LocalPolicy("exports/xarm", threads=2)          # checked at load (baku_client.exported)
    policy.reset()
    action = policy.act({"images": {"front": rgb_u8_HxWx3}, "proprio": p, "instruction": "pick up the cup"})[0]

Observations are those ``baku.policy.Policy.act`` takes (a leading env dimension N is optional). The
action for each step comes out of the same temporal ensembling as baku's (``Ensembler`` below is
``baku.ensemble.TemporalEnsembler`` re-written in numpy, tested equal on the same chunk sequence),
or open-loop chunk execution, or the first action (metadata "ensemble", or ``ensemble=``).
An observation that does not fit the export (camera missing, wrong size, unknown instruction) raises
``InputError`` naming the key, at the first request.
"""

from __future__ import annotations

from collections import deque

import numpy as np

from baku_client.exported import ExportedNetwork, InputError

ENSEMBLE_MODES = ("exp", "open_loop", "first")


class Ensembler:
    """Exponential temporal ensembling (weights exp(-m i), i = 0 the oldest chunk still covering the step).

    State per env: the last q chunks in a ring (float64, as baku's), the step each was predicted at, and the
    env's step counter. update(chunks [N, q, A], env_ids [N]) -> actions float32 [N, A], then steps those envs.
    """

    def __init__(self, num_envs: int, chunk: int, action_dim: int, m: float = 0.01):
        self.q, self.m = chunk, float(m)
        self.buf = np.zeros((num_envs, chunk, chunk, action_dim), np.float64)
        self.slot_step = np.full((num_envs, chunk), -1, np.int64)
        self.valid = np.zeros((num_envs, chunk), bool)
        self.t = np.zeros(num_envs, np.int64)

    def reset(self, env_ids=None) -> None:
        ids = slice(None) if env_ids is None else np.asarray(env_ids)
        self.valid[ids], self.slot_step[ids], self.t[ids] = False, -1, 0

    def update(self, chunks: np.ndarray, env_ids) -> np.ndarray:
        ids = np.asarray(env_ids)
        t = self.t[ids]
        slot = t % self.q
        self.buf[ids, slot] = np.asarray(chunks, np.float64)
        self.slot_step[ids, slot], self.valid[ids, slot] = t, True
        age = t[:, None] - self.slot_step[ids]                       # steps since each slot's chunk, [N, q]
        live = self.valid[ids] & (age >= 0) & (age < self.q)
        # rank = how many live chunks are older (larger age) than this one: 0 for the oldest
        rank = (live[:, None, :] & (age[:, None, :] > age[:, :, None])).sum(-1)
        w = np.where(live, np.exp(-self.m * rank), 0.0)
        w /= w.sum(-1, keepdims=True)
        rows = self.buf[ids[:, None], np.arange(self.q)[None, :], np.clip(age, 0, self.q - 1)]  # [N, q, A]
        self.t[ids] += 1
        return np.einsum("nq,nqa->na", w, rows).astype(np.float32)


class LocalPolicy:
    """folder: an export folder; threads: ONNX Runtime threads (0 = its default); ensemble / ensemble_m:
    override the metadata's action execution."""

    def __init__(self, folder, threads: int = 0, ensemble: str | None = None, ensemble_m: float | None = None):
        self.net = ExportedNetwork(folder, threads=threads)
        md = self.meta = self.net.meta
        self.mode = ensemble or md["ensemble"]
        if self.mode not in ENSEMBLE_MODES:
            raise ValueError(f"ensemble={self.mode!r}: choose one of {list(ENSEMBLE_MODES)}")
        self.m = float(md["ensemble_m"] if ensemble_m is None else ensemble_m)
        self.cameras, self.size = list(md["cameras"]), int(md["image_size"])
        self.chunk, self.action_dim, self.history = int(md["chunk"]), int(md["action_dim"]), int(md["history"])
        self.num_envs = 0
        self.last_chunk: np.ndarray | None = None

    def describe(self) -> dict:
        md = self.meta
        return {k: md.get(k) for k in ("cameras", "image_size", "proprio_dim", "state_dim", "action_dim",
                                       "action_meaning", "chunk", "history", "control_hz", "instructions",
                                       "suite", "step", "head")} | {"ensemble": self.mode, "runtime": "onnx"}

    def reset(self, num_envs: int | None = None, env_ids=None) -> None:
        """Start new episodes: all envs (optionally changing their number) or just ``env_ids``."""
        if num_envs is not None or self.num_envs == 0 or env_ids is None:
            self.num_envs = n = num_envs or self.num_envs or 1
            self._ens = Ensembler(n, self.chunk, self.action_dim, self.m)
            self._plan = np.zeros((n, self.chunk, self.action_dim), np.float32)
            self._pos = np.full(n, self.chunk)
            self._hist = [deque(maxlen=self.history) for _ in range(n)]
            return
        self._ens.reset(env_ids)
        for i in np.atleast_1d(env_ids):
            self._pos[int(i)] = self.chunk
            self._hist[int(i)].clear()

    # --- observations -> graph inputs ----------------------------------------------------------
    def _frames(self, group: dict, key: str) -> np.ndarray:
        if not isinstance(group, dict):
            raise InputError(f"key {key!r} must map camera names {self.cameras} to uint8 [N, H, W, 3] arrays")
        views = []
        for cam in self.cameras:
            if cam not in group:
                raise InputError(f"key '{key}.{cam}' is missing (cameras: {self.cameras})")
            x = np.asarray(group[cam])
            x = x[None] if x.ndim == 3 else x
            if x.dtype != np.uint8 or x.ndim != 4 or x.shape[-1] != 3:
                raise InputError(f"key '{key}.{cam}' must be uint8 [N, H, W, 3], got {x.dtype}{list(x.shape)}")
            if x.shape[1:3] != (self.size, self.size):
                raise InputError(f"key '{key}.{cam}' is {x.shape[1]}x{x.shape[2]}, the export takes "
                                 f"{self.size}x{self.size} (metadata image_size)")
            views.append(x)
        if len({len(v) for v in views}) > 1:
            raise InputError(f"key {key!r}: cameras have different numbers of envs")
        return np.stack(views, axis=1)  # [N, V, H, W, 3]

    def _step_inputs(self, obs: dict) -> tuple[dict, dict]:
        """(per-step arrays [N, ...] to stack over history, per-env arrays [N, ...])."""
        if not isinstance(obs, dict):
            raise InputError(f"observation must be a dict, got {type(obs).__name__}")
        md, step, per_env = self.meta, {}, {}
        if self.cameras:
            step["images"] = self._frames(obs.get("images"), "images")
        for key in ("proprio", "state"):
            dim = int(md[f"{key}_dim"])
            if not dim:
                continue
            if key not in obs:
                raise InputError(f"key {key!r} is missing (float32 [N, {dim}])")
            x = np.asarray(obs[key], np.float32)
            x = x[None] if x.ndim == 1 else x
            if x.ndim != 2 or x.shape[1] != dim:
                raise InputError(f"key {key!r} must be [N, {dim}] (metadata {key}_dim), got {list(x.shape)}")
            if not np.isfinite(x).all():
                raise InputError(f"key {key!r} contains NaN or inf")
            step[key] = x
        if not step:
            raise InputError("observation holds no images, proprio or state")
        n = len(next(iter(step.values())))
        if any(len(v) != n for v in step.values()):
            raise InputError(f"observation keys have different numbers of envs: { {k: len(v) for k, v in step.items()} }")
        if "instruction" in self.net.input_names:
            instr = obs.get("instruction")
            instr = [instr] * n if isinstance(instr, str) else instr
            if not isinstance(instr, (list, tuple)) or len(instr) != n or not all(isinstance(t, str) for t in instr):
                raise InputError(f"key 'instruction' must be a string or a list of {n} strings")
            per_env["instruction"] = self.net.instruction_index(list(instr))
        if "goal_images" in self.net.input_names:
            per_env["goal_images"] = self._frames(obs.get("goal_images"), "goal_images")
        return step, per_env

    def predict_chunk(self, obs: dict) -> np.ndarray:
        """Stateless: action chunks float32 [N, q, A] with these observations as the only history."""
        step, per_env = self._step_inputs(obs)
        feed = {k: np.repeat(v[:, None], self.history, axis=1) for k, v in step.items()}
        return self.net.run({**feed, **per_env})

    def act(self, obs: dict, env_ids=None) -> np.ndarray:
        """Actions float32 [N, A] for the current step of each env (``env_ids`` = a subset of envs)."""
        step, per_env = self._step_inputs(obs)
        n = len(next(iter(step.values())))
        if self.num_envs == 0:
            self.reset(num_envs=n)
        ids = np.arange(n) if env_ids is None else np.asarray(env_ids)
        if len(ids) != n or (n and ids.max() >= self.num_envs):
            raise InputError(f"got {n} observations for env ids {ids.tolist()} of {self.num_envs} envs")
        feed = {}
        for j, i in enumerate(ids.tolist()):
            self._hist[i].append({k: v[j] for k, v in step.items()})
        for k in step:  # before step h-1 the first observation is repeated, as in training
            rows = []
            for i in ids.tolist():
                h = list(self._hist[i])
                rows.append(np.stack([o[k] for o in [h[0]] * (self.history - len(h)) + h]))
            feed[k] = np.stack(rows)
        feed.update(per_env)
        if self.mode == "open_loop":
            need = self._pos[ids] >= self.chunk
            self.last_chunk = None
            if need.any():
                self.last_chunk = self.net.run({k: v[need] for k, v in feed.items()})
                self._plan[ids[need]], self._pos[ids[need]] = self.last_chunk, 0
            out = self._plan[ids, np.minimum(self._pos[ids], self.chunk - 1)].copy()
            self._pos[ids] += 1
            return out
        self.last_chunk = chunks = self.net.run(feed)
        if self.mode == "first":
            return chunks[:, 0].astype(np.float32)
        return self._ens.update(chunks, ids)
