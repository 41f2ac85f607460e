"""Episodic on-disk dataset store.

Layout of a dataset folder::

    dataset/
      meta.json              format version, key specs, suite, fps, free-form metadata
      index.json             committed episodes: id, length, instruction, task, metadata
      stats.json             normalization statistics (written by ``DatasetWriter.close``)
      episodes/000000/       one folder per episode, one ``.npy`` file per key:
          actions.npy        float32[T, A]
          proprio.npy        float32[T, P]           (optional)
          state.npy          float32[T, S]           (optional)
          rewards.npy        float32[T, 1]           (optional: RL-expert demonstrations)
          images.<cam>.npy   uint8[T, H, W, 3]       (any number of cameras)

Why plain ``.npy`` files read by offset: a training window is a contiguous run of
rows of one episode, so each key costs exactly one ``pread`` into a fresh buffer.
Nothing is memory-mapped or cached by the process, so resident memory is bounded
by the batch, whatever the dataset size (the OS page cache, which the kernel can
reclaim, does the caching). The files open with ``numpy.load`` anywhere, need no
extra dependency, and an episode is the unit of atomic commit.

Atomicity: an episode is written into ``episodes/.tmp-*`` and renamed into place;
``index.json`` is then replaced with ``os.replace``. A new dataset is built in
``<path>.partial`` and renamed to ``<path>`` only by ``close()``, so a killed
write never leaves a dataset that loads; an existing dataset opened for append
is valid after every committed episode.

This module is numpy-only (no torch): it loads in tiny processes and tools.
"""

from __future__ import annotations

import contextlib
import json
import os
import shutil
import uuid
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Iterator

import numpy as np

from baku.errors import BakuError

FORMAT = "baku-episodes"
FORMAT_VERSION = 1
LOWDIM_KEYS = ("actions", "proprio", "state")


class DatasetError(BakuError, ValueError):
    """A dataset (or an episode offered to one) is malformed; the message names the episode and key."""


@dataclass
class Episode:
    """One demonstration.

    images: camera name -> uint8[T, H, W, 3]
    actions: float32[T, A]
    proprio / state: float32[T, P] / float32[T, S], optional
    instruction: the task's natural-language instruction (non-empty)
    """

    actions: np.ndarray
    instruction: str
    images: dict[str, np.ndarray] = field(default_factory=dict)
    proprio: np.ndarray | None = None
    state: np.ndarray | None = None
    task: str = ""
    meta: dict[str, Any] = field(default_factory=dict)
    rewards: np.ndarray | None = None
    """float32[T, 1] per-step rewards, optional (demonstrations of RL experts, DMC); never a model input."""

    def arrays(self) -> dict[str, np.ndarray]:
        out = {"actions": self.actions}
        if self.proprio is not None:
            out["proprio"] = self.proprio
        if self.state is not None:
            out["state"] = self.state
        if self.rewards is not None:
            out["rewards"] = np.asarray(self.rewards).reshape(len(self.rewards), -1)
        for cam, frames in self.images.items():
            out[f"images.{cam}"] = frames
        return out


def _atomic_write_json(path: Path, obj: Any) -> None:
    tmp = path.with_name(f".{path.name}.{uuid.uuid4().hex}.tmp")
    with open(tmp, "w") as f:
        json.dump(obj, f, indent=1, sort_keys=True)
        f.flush()
        os.fsync(f.fileno())
    os.replace(tmp, path)


def _spec_of(name: str, arr: np.ndarray) -> dict:
    return {"dtype": str(arr.dtype), "shape": list(arr.shape[1:])}


def validate_episode(ep: Episode, spec: dict[str, dict] | None, where: str) -> dict[str, np.ndarray]:
    """Check one episode against the dataset's key spec; returns its arrays (float keys as float32).

    Raises DatasetError naming ``where`` (the episode) and the key on the first problem.
    """
    try:
        json.dumps(ep.meta)
    except (TypeError, ValueError) as e:
        raise DatasetError(f"{where}: key 'meta' is not JSON-serializable ({e}); use plain int/float/str/list/dict")
    if not isinstance(ep.instruction, str) or not ep.instruction.strip():
        raise DatasetError(f"{where}: key 'instruction' is empty; every episode needs an instruction sentence")
    if ep.actions is None:
        raise DatasetError(f"{where}: key 'actions' is missing")
    arrays = {}
    for key, arr in ep.arrays().items():
        arr = np.asarray(arr)
        if key.startswith("images."):
            if arr.dtype != np.uint8:
                raise DatasetError(f"{where}: key '{key}' has dtype {arr.dtype}, expected uint8 images")
            if arr.ndim != 4 or arr.shape[-1] != 3:
                raise DatasetError(f"{where}: key '{key}' has shape {arr.shape}, expected [T, H, W, 3]")
        else:
            if not np.issubdtype(arr.dtype, np.floating) and not np.issubdtype(arr.dtype, np.integer):
                raise DatasetError(f"{where}: key '{key}' has dtype {arr.dtype}, expected a numeric array")
            if arr.ndim != 2:
                raise DatasetError(f"{where}: key '{key}' has shape {arr.shape}, expected [T, D]")
            arr = arr.astype(np.float32, copy=False)
            if not np.isfinite(arr).all():
                bad = int(np.argwhere(~np.isfinite(arr))[0][0])
                raise DatasetError(f"{where}: key '{key}' contains NaN or inf (first at step {bad})")
        arrays[key] = arr
    lengths = {k: len(v) for k, v in arrays.items()}
    if len(set(lengths.values())) != 1:
        raise DatasetError(f"{where}: keys have mismatched lengths {lengths}")
    if lengths["actions"] == 0:
        raise DatasetError(f"{where}: key 'actions' is empty (episode of length 0)")
    if spec is not None:
        missing = sorted(set(spec) - set(arrays))
        extra = sorted(set(arrays) - set(spec))
        if missing:
            raise DatasetError(f"{where}: key '{missing[0]}' is missing (the dataset has {sorted(spec)})")
        if extra:
            raise DatasetError(f"{where}: key '{extra[0]}' is not in the dataset's keys {sorted(spec)}")
        for key, arr in arrays.items():
            want = spec[key]
            if str(arr.dtype) != want["dtype"] or list(arr.shape[1:]) != want["shape"]:
                what = "action dimension" if key == "actions" else "shape/dtype"
                raise DatasetError(
                    f"{where}: key '{key}' {what} differs from the dataset: got {arr.dtype}{list(arr.shape[1:])}, "
                    f"expected {want['dtype']}{want['shape']}"
                )
    return arrays


class DatasetWriter:
    """Write episodes atomically. Use as a context manager; ``close()`` computes statistics and commits.

    A new dataset is assembled in ``<path>.partial`` (resumable: reopening continues it);
    an existing dataset is appended to in place, valid after every episode.
    """

    def __init__(self, path: str | os.PathLike, meta: dict[str, Any] | None = None):
        self.final = Path(path)
        self.appending = (self.final / "index.json").exists()
        self.root = self.final if self.appending else self.final.with_name(self.final.name + ".partial")
        (self.root / "episodes").mkdir(parents=True, exist_ok=True)
        for stale in (self.root / "episodes").glob(".tmp-*"):
            shutil.rmtree(stale, ignore_errors=True)  # left by a killed write
        meta_path = self.root / "meta.json"
        # What rollback() restores: the metadata and episode count before this writer changed them.
        self._meta_at_open = meta_path.read_text() if meta_path.exists() else None
        if meta_path.exists():
            self.meta = json.loads(meta_path.read_text())
            if meta:
                self.meta.setdefault("info", {}).update(meta)
        else:
            self.meta = {"format": FORMAT, "version": FORMAT_VERSION, "keys": None, "info": dict(meta or {})}
        _atomic_write_json(meta_path, self.meta)
        index_path = self.root / "index.json"
        self.index = json.loads(index_path.read_text()) if index_path.exists() else {"episodes": []}
        self._count_at_open = len(self.index["episodes"])

    def __len__(self) -> int:
        return len(self.index["episodes"])

    def episode_metas(self) -> list[dict]:
        return list(self.index["episodes"])

    def add(self, ep: Episode) -> int:
        """Validate and commit one episode; returns its id. Nothing is written if validation fails."""
        ep_id = len(self.index["episodes"])
        arrays = validate_episode(ep, self.meta["keys"], f"episode {ep_id} (task {ep.task or '?'})")
        tmp = self.root / "episodes" / f".tmp-{uuid.uuid4().hex}"
        tmp.mkdir()
        for key, arr in arrays.items():
            with open(tmp / f"{key}.npy", "wb") as f:
                np.save(f, np.ascontiguousarray(arr))
                f.flush()
                os.fsync(f.fileno())
        final = self.root / "episodes" / f"{ep_id:06d}"
        if final.exists():  # renamed into place by a write killed before its index update: not committed
            shutil.rmtree(final)
        os.rename(tmp, final)
        if self.meta["keys"] is None:
            self.meta["keys"] = {k: _spec_of(k, v) for k, v in arrays.items()}
            _atomic_write_json(self.root / "meta.json", self.meta)
        entry = {"id": ep_id, "length": int(len(ep.actions)), "instruction": ep.instruction.strip(),
                 "task": ep.task or ep.instruction.strip(), "meta": ep.meta}
        index = {**self.index, "episodes": self.index["episodes"] + [entry]}
        _atomic_write_json(self.root / "index.json", index)
        self.index = index  # only once committed on disk
        return ep_id

    def rollback(self) -> int:
        """Remove the episodes this writer committed and restore meta.json as it was when opened.

        For an append that failed part-way: the dataset's index then matches its stats.json again
        (``close`` never ran, so the statistics are still those of the old episodes). The index is
        uncommitted first; an episode folder left by a killed rollback is overwritten by the next ``add``.
        Returns the number of episodes removed.
        """
        added = self.index["episodes"][self._count_at_open:]
        index = {**self.index, "episodes": self.index["episodes"][: self._count_at_open]}
        _atomic_write_json(self.root / "index.json", index)
        self.index = index
        for e in added:
            shutil.rmtree(self.root / "episodes" / f"{e['id']:06d}", ignore_errors=True)
        if self._meta_at_open is not None:
            self.meta = json.loads(self._meta_at_open)
            _atomic_write_json(self.root / "meta.json", self.meta)
        return len(added)

    def close(self) -> Path:
        """Compute statistics, then make the dataset visible at its final path."""
        if not self.index["episodes"]:
            raise DatasetError(f"{self.final}: no episodes were written")
        from baku.data.normalize import compute_stats

        ds = EpisodeStore(self.root, _allow_partial=True)
        _atomic_write_json(self.root / "stats.json", compute_stats(ds))
        if not self.appending:
            if self.final.exists():
                raise DatasetError(f"{self.final} appeared while writing; the new data is kept at {self.root}")
            os.rename(self.root, self.final)
        return self.final

    @contextlib.contextmanager
    def rollback_on_error(self):
        """Inside this block, a failure while appending to an existing dataset rolls back (``rollback``)
        before it propagates: importers use it so a failed append never leaves stale statistics. A new
        dataset keeps its partial folder instead (a re-run resumes it)."""
        try:
            yield self
        except BaseException:
            if self.appending:
                self.rollback()
            raise

    def __enter__(self) -> "DatasetWriter":
        return self

    def __exit__(self, exc_type, *_):
        if exc_type is None:
            self.close()


class EpisodeStore:
    """Lazy read access to a dataset folder. Nothing but the index is held in memory."""

    def __init__(self, path: str | os.PathLike, _allow_partial: bool = False):
        self.root = Path(path)
        if not (self.root / "index.json").exists():
            partial = self.root.with_name(self.root.name + ".partial")
            if partial.exists() and not _allow_partial:
                raise DatasetError(
                    f"{self.root}: dataset is incomplete (its write was interrupted; the partial data is at "
                    f"{partial}). Re-run the same collect/import command to resume it."
                )
            raise DatasetError(f"{self.root}: not a baku dataset (no index.json)")
        self.meta = json.loads((self.root / "meta.json").read_text())
        if self.meta.get("format") != FORMAT:
            raise DatasetError(f"{self.root}: unknown format {self.meta.get('format')!r}")
        self.episodes: list[dict] = json.loads((self.root / "index.json").read_text())["episodes"]
        self.keys: dict[str, dict] = self.meta["keys"] or {}
        self._headers: dict[tuple[int, str], tuple[int, np.dtype, tuple]] = {}
        stats_path = self.root / "stats.json"
        self.stats: dict | None = json.loads(stats_path.read_text()) if stats_path.exists() else None

    # --- description -------------------------------------------------------------------------
    def __len__(self) -> int:
        return len(self.episodes)

    @property
    def info(self) -> dict:
        return self.meta.get("info", {})

    @property
    def cameras(self) -> list[str]:
        return sorted(k.split(".", 1)[1] for k in self.keys if k.startswith("images."))

    def dim(self, key: str) -> int:
        return int(self.keys[key]["shape"][0]) if key in self.keys else 0

    @property
    def lengths(self) -> np.ndarray:
        return np.array([e["length"] for e in self.episodes], dtype=np.int64)

    @property
    def instructions(self) -> list[str]:
        """Distinct instructions in first-seen order."""
        return list(dict.fromkeys(e["instruction"] for e in self.episodes))

    @property
    def tasks(self) -> list[str]:
        return list(dict.fromkeys(e["task"] for e in self.episodes))

    # --- reading -----------------------------------------------------------------------------
    def _file(self, ep: int, key: str) -> Path:
        return self.root / "episodes" / f"{ep:06d}" / f"{key}.npy"

    def _header(self, ep: int, key: str) -> tuple[int, np.dtype, tuple]:
        hit = self._headers.get((ep, key))
        if hit is None:
            with open(self._file(ep, key), "rb") as f:
                version = np.lib.format.read_magic(f)
                read_header = (np.lib.format.read_array_header_1_0 if version == (1, 0)
                               else np.lib.format.read_array_header_2_0)
                shape, fortran, dtype = read_header(f)
                if fortran:
                    raise DatasetError(f"episode {ep}: key '{key}' is Fortran-ordered")
                hit = (f.tell(), dtype, shape)
            if len(self._headers) < 100_000:
                self._headers[(ep, key)] = hit
        return hit

    def read(self, ep: int, key: str, start: int = 0, stop: int | None = None) -> np.ndarray:
        """Rows ``start:stop`` of one key of one episode: one positioned read, a fresh array."""
        offset, dtype, shape = self._header(ep, key)
        stop = shape[0] if stop is None else min(stop, shape[0])
        start = max(0, min(start, stop))
        row = int(np.prod(shape[1:], dtype=np.int64)) * dtype.itemsize
        out = np.empty((stop - start, *shape[1:]), dtype=dtype)
        with open(self._file(ep, key), "rb", buffering=0) as f:
            f.seek(offset + start * row)
            n = f.readinto(memoryview(out.reshape(-1).view(np.uint8)))
        if n != out.nbytes:
            raise DatasetError(f"episode {ep}: key '{key}' is truncated on disk")
        return out

    def read_rows(self, ep: int, key: str, rows: np.ndarray) -> np.ndarray:
        """Arbitrary (sorted or not) rows of one key: reads the covering range once."""
        lo, hi = int(rows.min()), int(rows.max()) + 1
        return self.read(ep, key, lo, hi)[rows - lo]

    def episode(self, ep: int) -> Episode:
        """Load one whole episode into memory."""
        e = self.episodes[ep]
        get = lambda k: self.read(ep, k) if k in self.keys else None  # noqa: E731
        images = {cam: self.read(ep, f"images.{cam}") for cam in self.cameras}
        return Episode(actions=self.read(ep, "actions"), instruction=e["instruction"], images=images,
                       proprio=get("proprio"), state=get("state"), task=e["task"], meta=e.get("meta", {}),
                       rewards=get("rewards"))

    def iter_episodes(self) -> Iterator[Episode]:
        for i in range(len(self)):
            yield self.episode(i)

    def describe(self) -> dict:
        return {
            "path": str(self.root), "episodes": len(self), "frames": int(self.lengths.sum()),
            "tasks": len(self.tasks), "instructions": self.instructions, "keys": self.keys,
            "info": self.info, "stats": self.stats,
        }
