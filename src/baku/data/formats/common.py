"""Pieces shared by the importers: image orientation and size, key mappings, resume bookkeeping.

Every importer streams one source episode at a time into a ``DatasetWriter`` and tags it
with ``meta={"source_file": ..., "source_demo": ...}``. Re-running the same import on the
same output (after a crash, a Ctrl-C, or because new files were added to the source
folder) skips the episodes already committed, so an import is resumable and idempotent.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Iterable

import numpy as np

from baku.data.store import DatasetError, DatasetWriter

# How a source image is turned upright. LIBERO (robosuite's OpenGL convention) stores frames
# bottom row first: "vertical" flips the rows, which is what BAKU's generate_libero.py does.
# "rotate180" flips rows and columns (the OpenVLA / LeRobot-LIBERO convention).
FLIPS = ("none", "vertical", "horizontal", "rotate180")


def orient(frames: np.ndarray, flip: str) -> np.ndarray:
    """Flip uint8[T, H, W, 3] frames; returns a contiguous array (a view would pin the source)."""
    if flip == "none":
        return frames
    if flip == "vertical":
        out = frames[:, ::-1]
    elif flip == "horizontal":
        out = frames[:, :, ::-1]
    elif flip == "rotate180":
        out = frames[:, ::-1, ::-1]
    else:
        raise DatasetError(f"unknown flip {flip!r}; choose one of {', '.join(FLIPS)}")
    return np.ascontiguousarray(out)


def resize(frames: np.ndarray, size: int | None) -> np.ndarray:
    """Resize uint8[T, H, W, 3] to uint8[T, size, size, 3] (PIL bilinear, antialiased when shrinking).

    ``size`` None or equal to the current square size returns the frames unchanged.
    """
    if not size or (frames.shape[1] == size and frames.shape[2] == size):
        return frames
    from PIL import Image  # pillow comes with imageio, a base dependency

    out = np.empty((len(frames), size, size, 3), dtype=np.uint8)
    for i, f in enumerate(frames):
        out[i] = np.asarray(Image.fromarray(f).resize((size, size), Image.BILINEAR))
    return out


def parse_mapping(text: str | None) -> dict[str, str] | None:
    """``"a=x,b"`` -> ``{"a": "x", "b": "b"}``; None or "" -> None (use the importer's default)."""
    if text is None or not text.strip():
        return None
    out: dict[str, str] = {}
    for part in text.split(","):
        part = part.strip()
        if not part:
            continue
        src, _, dst = part.partition("=")
        src, dst = src.strip(), (dst.strip() or src.strip())
        if "." in dst or "/" in dst:
            raise DatasetError(f"camera name {dst!r} may not contain '.' or '/' (name it with --cameras KEY=NAME)")
        out[src] = dst
    return out


def parse_list(text: str | None) -> list[str] | None:
    """``"a,b"`` -> ``["a", "b"]``; ``"none"`` or ``""`` -> ``[]``; None -> None (default)."""
    if text is None:
        return None
    if text.strip().lower() in ("", "none"):
        return []
    return [p.strip() for p in text.split(",") if p.strip()]


def camera_name(key: str) -> str:
    """Default camera name for a source image key: the last dotted part, less a ``_rgb``/``_image`` suffix."""
    name = key.rsplit(".", 1)[-1].replace("/", "_")
    for suffix in ("_rgb", "_image"):
        if name.endswith(suffix) and len(name) > len(suffix):
            name = name[: -len(suffix)]
    return name


def unknown_key(what: str, key: str, valid: Iterable[str], where: str, flag: str) -> DatasetError:
    valid = sorted(valid)
    return DatasetError(f"{where}: {what} {key!r} (from {flag}) does not exist; valid {what}s: "
                        f"{', '.join(valid) if valid else '(none)'}")


def concat_lowdim(parts: list[np.ndarray], T: int, names: list[str], where: str) -> np.ndarray | None:
    """Concatenate low-dim arrays ([T] or [T, D]) into float32[T, sum D]; None when no parts."""
    if not parts:
        return None
    cols = []
    for name, arr in zip(names, parts):
        arr = np.asarray(arr)
        if arr.ndim == 1:
            arr = arr[:, None]
        if arr.ndim != 2 or len(arr) != T:
            raise DatasetError(f"{where}: key {name!r} has shape {arr.shape}, expected [{T}, D] like the actions")
        cols.append(arr.astype(np.float32, copy=False))
    return np.concatenate(cols, axis=1)


def existing_info(out: Path) -> dict:
    """``meta.info`` of the dataset at ``out`` (or of its unfinished ``.partial``); {} when there is none.

    Importers merge into it what they would otherwise replace (``tasks_info`` of earlier runs)."""
    for root in (out, out.with_name(out.name + ".partial")):
        meta = root / "meta.json"
        if meta.exists():
            return json.loads(meta.read_text()).get("info", {})
    return {}


def check_resume(out: Path, settings: dict) -> None:
    """Refuse to continue a dataset imported with other options (its episodes would not match)."""
    for root in (out, out.with_name(out.name + ".partial")):
        meta = root / "meta.json"
        if meta.exists():
            old = json.loads(meta.read_text()).get("info", {}).get("import")
            if old is not None and old != settings:
                diff = {k: (old.get(k), v) for k, v in settings.items() if old.get(k) != v}
                raise DatasetError(f"{root} was imported with other options {diff} (old, new); "
                                   "re-run with the same options or choose another --out")


class ResumeIndex:
    """Which (source_file, source_demo) pairs an output dataset already holds."""

    def __init__(self, writer: DatasetWriter):
        self.done = {(e.get("meta", {}).get("source_file"), str(e.get("meta", {}).get("source_demo")))
                     for e in writer.episode_metas()}

    def __contains__(self, key: tuple[str, str | int]) -> bool:
        return (key[0], str(key[1])) in self.done

    def __len__(self) -> int:
        return len(self.done)


def progress(total: int, desc: str, enabled: bool | None = None):
    """A tqdm bar (shown on a terminal unless ``enabled`` is False; ``None`` = auto)."""
    from tqdm import tqdm

    return tqdm(total=total, desc=desc, unit="ep", dynamic_ncols=True,
                disable=True if enabled is False else (None if enabled is None else False))
