"""Checkpoint -> actions. ``Policy.from_checkpoint(path)`` needs nothing but the checkpoint.

Observations are raw and batched over N environments::

    obs = {"images": {camera: uint8[N, H, W, 3]},   # pixel policies
           "proprio": float32[N, P],                # if the policy uses proprioception
           "state": float32[N, S],                  # state policies (DMC)
           "instruction": str | list[str],          # one per env, or one for all
           "goal_images": {camera: uint8[N, H, W, 3]}}  # goal-image policies (see baku.goals)

``act(obs)`` returns unnormalized float32[N, A] actions for the current step, after
temporal ensembling (or open-loop chunk execution, or first action; ``policy.ensemble``).
Call ``reset()`` (or ``reset(env_ids)``) at the start of each episode.

``from_checkpoint`` runs the network on ONNX Runtime wherever the checkpoint exports (``runtime="auto"``,
the default: ``baku.export.select``; the export is made once and cached beside the checkpoint,
``baku.export.cache``), else on PyTorch with the reason in ``runtime_note``; ``runtime="torch"`` or
``"onnx"`` forces one. ``from_export(folder)`` runs an export alone. Everything around the forward
(checks, history, ensembling) is this same code on both.
"""

from __future__ import annotations

import sys
from collections import deque

import numpy as np
import torch

from baku.config import from_dict
from baku.ensemble import ChunkExecutor, TemporalEnsembler
from baku.models.baku import BakuModel, ModelSpec
from baku.models.arch import make_model
from baku.train.checkpoint import load_weights, read_meta


_PER_ENV = ("lang", "instruction", "goal_images")  # one per env, not one per history step


class ObservationError(ValueError):
    """An observation does not match what the policy was trained on; the message names the key."""


class Policy:
    def __init__(self, model: BakuModel, meta: dict, device: str = "cpu", ensemble: str | None = None,
                 ensemble_m: float | None = None, allow_new_instructions: bool = True, backend=None,
                 torch_for_new_instructions: bool = False, runtime_note: str | None = None):
        self.model = model.to(device).eval()
        # backend: None = the PyTorch model's forward; else an object with predict(numpy inputs) -> chunks
        # (baku.export.runtime.OnnxBackend), which bakes in the trained instructions and nothing else.
        # torch_for_new_instructions: a batch with an instruction the graph lacks runs on the PyTorch model
        # (runtime auto: its weights are loaded); otherwise such an instruction is refused.
        self.backend = backend
        self.runtime = "torch" if backend is None else backend.name
        self.runtime_note = runtime_note  # why runtime auto chose torch (None: it did not, or was not asked)
        if backend is not None and not torch_for_new_instructions:
            allow_new_instructions = False
        if self.model.cfg.train.channels_last:  # the model feeds channels-last images; match the conv weights
            self.model.to(memory_format=torch.channels_last)
        self.device, self.meta = device, meta
        self.cfg, self.spec = model.cfg, model.spec
        self.step = meta.get("step", 0)
        self.mode = ensemble or self.cfg.policy.ensemble
        self.m = self.cfg.policy.ensemble_m if ensemble_m is None else ensemble_m
        self.allow_new_instructions = allow_new_instructions
        self._emb = {s: model.instr_emb[i].cpu().numpy() for i, s in enumerate(self.spec.instructions)}
        self.num_envs = 0
        self.last_chunk: np.ndarray | None = None

    @classmethod
    def from_checkpoint(cls, path, device: str = "cpu", runtime: str | None = None, export_dir=None,
                        threads: int = 0, deterministic: bool = False, solo_threads: int = 0, log=None,
                        **kw) -> "Policy":
        """runtime: "auto" (None = ``$BAKU_RUNTIME``, else auto): ONNX Runtime where the checkpoint exports,
        else torch, the reason logged in one line and kept in ``runtime_note``; "onnx": ONNX Runtime or
        ``RuntimeUnavailable``; "torch". The export is cached in ``<checkpoint>/export/`` (``export_dir``: a
        folder of your own). threads: ONNX Runtime's intra-op threads (0 = its default); ``solo_threads`` > 0
        runs batches of one row on a second session with that many threads (``OnnxBackend``). A path that is
        an export folder itself loads it (``from_export``). log: where the runtime's lines go (stderr)."""
        from baku.export.runtime import check_runtime, is_export

        runtime = check_runtime(runtime)
        log = log or (lambda line: print(line, file=sys.stderr, flush=True))
        if runtime != "torch" and is_export(path):
            return cls.from_export(path, threads=threads, solo_threads=solo_threads, **kw)
        meta = read_meta(path)
        cfg = from_dict(meta["config"])
        model = make_model(cfg, ModelSpec(**meta["spec"]), meta["stats"])  # model.arch: BAKU, RT-1 or MT-ACT
        missing, unexpected = model.load_state_dict(load_weights(path), strict=False)
        if missing or unexpected:
            raise ValueError(f"checkpoint {meta['path']} does not fit this baku version: missing {missing[:5]}, "
                             f"unexpected {unexpected[:5]}")
        if runtime == "onnx":
            from baku.export.cache import ExportSettings
            from baku.export.select import onnx_backend

            kw["backend"] = onnx_backend(model, meta, export_dir, ExportSettings(deterministic=deterministic),
                                         threads=threads, solo_threads=solo_threads, log=log)
        elif runtime == "auto":
            from baku.export.select import choose

            choice = choose(model, meta, device, export_dir, threads=threads, solo_threads=solo_threads, log=log)
            kw.update(backend=choice.backend, torch_for_new_instructions=True, runtime_note=choice.reason)
            if choice.reason:
                log(f"runtime torch: {choice.reason}")
        return cls(model, meta, device=device, **kw)

    @classmethod
    def from_export(cls, folder, threads: int = 0, solo_threads: int = 0, **kw) -> "Policy":
        """A policy from an export folder alone (``baku export CKPT --format onnx``), run on ONNX Runtime.
        The model object only describes the network (sizes, config); its weights are never used."""
        from baku.export.runtime import OnnxBackend

        backend = OnnxBackend(folder, threads, solo_threads=solo_threads)
        md = backend.meta
        model = make_model(from_dict(md["config"]), ModelSpec(**md["spec"]), md["stats"])
        backend.check_against(model)
        meta = {"config": md["config"], "spec": md["spec"], "stats": md["stats"], "step": md.get("step", 0),
                "path": str(folder), "export": md}
        return cls(model, meta, backend=backend, **kw)

    # --- description ---------------------------------------------------------------------------
    @property
    def chunk(self) -> int:
        return self.model.chunk

    @property
    def action_dim(self) -> int:
        return self.spec.action_dim

    def describe(self) -> dict:
        s = self.spec
        return {"cameras": self.model.cameras, "image_size": s.image_size, "proprio_dim": s.proprio_dim
                if self.model.use_proprio else 0, "state_dim": s.state_dim if self.model.use_state else 0,
                "action_dim": s.action_dim, "action_meaning": s.action_meaning, "chunk": self.chunk,
                "history": self.model.history, "control_hz": s.fps, "instructions": list(s.instructions),
                "suite": self.cfg.suite, "step": self.step, "ensemble": self.mode,
                "accepts_new_instructions": self.allow_new_instructions, "runtime": self.runtime}

    # --- episode state ---------------------------------------------------------------------------
    def reset(self, num_envs: int | None = None, env_ids=None) -> None:
        """Start new episodes: all envs (optionally changing their number) or just ``env_ids``."""
        if num_envs is not None or self.num_envs == 0 or env_ids is None:
            n = num_envs or self.num_envs or 1
            self.num_envs = n
            self._ens = TemporalEnsembler(n, self.chunk, self.action_dim, self.m)
            self._exec = ChunkExecutor(n, self.chunk, self.action_dim)
            self._hist = [deque(maxlen=self.model.history) for _ in range(n)]
            return
        self._ens.reset(env_ids)
        self._exec.reset(env_ids)
        for i in np.atleast_1d(env_ids):
            self._hist[int(i)].clear()

    def env_state(self, env: int) -> tuple:
        """A copy of one env's episode state (ensembling buffer, open-loop chunk, history), for
        ``restore_env_state``: a caller that rejects a step's result (the server, on a non-finite
        action) puts the env back as if the step had not happened."""
        e, x = self._ens, self._exec
        return (e.buf[env].copy(), e.slot_step[env].copy(), e.valid[env].copy(), e.t[env].copy(),
                x.buf[env].copy(), x.pos[env].copy(), list(self._hist[env]))

    def restore_env_state(self, env: int, state: tuple) -> None:
        e, x = self._ens, self._exec
        e.buf[env], e.slot_step[env], e.valid[env], e.t[env], x.buf[env], x.pos[env], hist = state
        self._hist[env].clear()
        self._hist[env].extend(hist)

    # --- inference ----------------------------------------------------------------------------
    def embed_instructions(self, texts: list[str]) -> np.ndarray:
        missing = [t for t in dict.fromkeys(texts) if t not in self._emb]
        if missing:
            if not self.allow_new_instructions:
                raise ObservationError(f"instruction {missing[0]!r} is not one this policy was trained on; known: "
                                       f"{self.spec.instructions}")
            from baku.models.text import embed
            for t, v in zip(missing, embed(missing)):
                self._emb[t] = v
        return np.stack([self._emb[t] for t in texts])

    def _check(self, obs: dict) -> tuple[int, dict]:
        if not isinstance(obs, dict):
            raise ObservationError(f"observation must be a dict, got {type(obs).__name__}")
        m, s, arrays = self.model, self.spec, {}
        n = None
        if m.cameras:
            imgs = obs.get("images")
            if not isinstance(imgs, dict):
                raise ObservationError(f"key 'images' must map camera names {m.cameras} to uint8 [N, H, W, 3] arrays")
            views = []
            for cam in m.cameras:
                if cam not in imgs:
                    raise ObservationError(f"key 'images.{cam}' is missing (cameras: {m.cameras})")
                x = np.asarray(imgs[cam])
                if x.ndim == 3:
                    x = x[None]
                if x.dtype != np.uint8 or x.ndim != 4 or x.shape[-1] != 3:
                    raise ObservationError(f"key 'images.{cam}' must be uint8 [N, H, W, 3], got {x.dtype}{list(x.shape)}")
                if s.image_size and x.shape[1:3] != (s.image_size, s.image_size):
                    raise ObservationError(f"key 'images.{cam}' is {x.shape[1]}x{x.shape[2]}, the policy was trained "
                                           f"on {s.image_size}x{s.image_size}")
                views.append(x)
            arrays["images"] = np.stack(views, axis=1)  # [N, V, H, W, 3]
            n = len(views[0])
        for key, dim, used in (("proprio", s.proprio_dim, m.use_proprio), ("state", s.state_dim, m.use_state)):
            if not used:
                continue
            if key not in obs:
                raise ObservationError(f"key '{key}' is missing (float32 [N, {dim}])")
            x = np.asarray(obs[key], dtype=np.float32)
            x = x[None] if x.ndim == 1 else x
            if x.ndim != 2 or x.shape[1] != dim:
                raise ObservationError(f"key '{key}' must be [N, {dim}], got {list(x.shape)}")
            if not np.isfinite(x).all():
                raise ObservationError(f"key '{key}' contains NaN or inf")
            arrays[key] = x
            n = n or len(x)
        if n is None:
            raise ObservationError("observation holds no images, proprio or state")
        for k, v in arrays.items():
            if len(v) != n:
                raise ObservationError(f"key '{k}' has {len(v)} envs, others have {n}")
        if m.goal:
            goals = obs.get("goal_images")
            if not isinstance(goals, dict) or any(c not in goals for c in m.cameras):
                raise ObservationError(f"key 'goal_images' must map cameras {m.cameras} to uint8 [N, H, W, 3] goal "
                                       f"frames (this policy is conditioned on {self.cfg.model.prompt}; "
                                       "see baku.goals.GoalProvider)")
            g = np.stack([np.asarray(goals[c]).reshape(-1, *arrays["images"].shape[2:]) for c in m.cameras], 1)
            if g.dtype != np.uint8 or len(g) != n:
                raise ObservationError(f"key 'goal_images' must be uint8 with {n} envs, got {g.dtype} {len(g)}")
            arrays["goal_images"] = g
        instr = obs.get("instruction")
        if m.use_lang:
            instr = [instr] * n if isinstance(instr, str) else instr
            if not isinstance(instr, (list, tuple)) or len(instr) != n or not all(isinstance(t, str) and t.strip()
                                                                                  for t in instr):
                raise ObservationError(f"key 'instruction' must be a non-empty string or a list of {n} strings")
            texts = [t.strip() for t in instr]
            if self.backend is not None:  # the graph holds the embedding table: it takes indices
                try:
                    arrays["instruction"] = self.backend.net.instruction_index(texts)
                except ValueError as e:
                    if not self.allow_new_instructions:
                        raise ObservationError(str(e)) from None
            if "instruction" not in arrays:  # torch, or an instruction the graph lacks (run on torch)
                arrays["lang"] = self.embed_instructions(texts)
        return n, arrays

    def predict_chunk(self, obs: dict, _arrays=None) -> np.ndarray:
        """Stateless: the action chunk [N, q, A] for these observations as the only history."""
        n, arrays = _arrays if _arrays is not None else self._check(obs)
        h = self.model.history if self.backend is not None else 1  # the graph has a fixed history length
        return self._forward(self._batch({k: np.repeat(v[:, None], h, axis=1) for k, v in arrays.items()
                                          if k not in _PER_ENV}, arrays))

    def _batch(self, per_step: dict[str, np.ndarray], arrays: dict) -> dict[str, np.ndarray]:
        batch = dict(per_step)
        for k in _PER_ENV:
            if k in arrays:
                batch[k] = arrays[k]
        return batch

    def _forward(self, batch: dict[str, np.ndarray]) -> np.ndarray:
        """Network inputs (numpy, [N, T, ...] per step, [N, ...] per env) -> action chunks float32 [N, q, A]."""
        if self.backend is not None and "lang" not in batch:
            return self.backend.predict(batch)
        with torch.inference_mode():
            return self.model.predict({k: torch.from_numpy(v).to(self.device) for k, v in batch.items()}).cpu().numpy()

    def act(self, obs: dict, env_ids=None) -> np.ndarray:
        """Actions float32[N, A] for the current step of each env (``env_ids`` = a subset of envs)."""
        n, arrays = self._check(obs)
        if self.num_envs == 0:
            self.reset(num_envs=n)
        ids = np.arange(n) if env_ids is None else np.asarray(env_ids)
        if len(ids) != n or (len(ids) and ids.max() >= self.num_envs):
            raise ObservationError(f"got {n} observations for env ids {ids.tolist()} of {self.num_envs} envs")
        h = self.model.history
        if h > 1:  # stack each env's last h observations; before step h-1, repeat the first (as in training)
            for j, i in enumerate(ids.tolist()):
                self._hist[i].append({k: v[j] for k, v in arrays.items() if k not in _PER_ENV})
            stacked = {}
            for k in arrays:
                if k in _PER_ENV:
                    continue
                rows = []
                for i in ids.tolist():
                    hist = list(self._hist[i])
                    hist = [hist[0]] * (h - len(hist)) + hist
                    rows.append(np.stack([o[k] for o in hist]))
                stacked[k] = np.stack(rows)
            batch = self._batch(stacked, arrays)
        else:
            batch = self._batch({k: v[:, None] for k, v in arrays.items() if k not in _PER_ENV}, arrays)
        if self.mode == "open_loop":
            need = self._exec.needs_query()[ids]
            chunks = None
            if need.any():
                chunks = self._forward({k: v[need] for k, v in batch.items()})
            self.last_chunk = chunks
            return self._exec.update(chunks, ids[need], ids)
        chunks = self._forward(batch)
        self.last_chunk = chunks
        if self.mode == "first":
            return chunks[:, 0].astype(np.float32)
        return self._ens.update(chunks, ids)
