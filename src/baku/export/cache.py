"""Exports cached beside the checkpoint, so only the first start of a checkpoint pays for the export.

    folder = cached_export(model, meta, ExportSettings())   # <checkpoint>/export/<key>/ (model.onnx, ...)

The key is a hash of what the graph depends on: the checkpoint's ``model.safetensors`` (weights and the
config stored with them), the export settings (``ExportSettings``), the export format and baku's version.
A checkpoint retrained in place, or exported with other settings, gets another key; nothing is ever
overwritten in place.

Where an export is kept, in the order looked up:

- ``<checkpoint>/export/<key>``: beside the weights it was made from (it moves and is deleted with them);
- when the checkpoint folder is read-only (a shared model store), a per-user cache checked as the kernel
  cache is (``baku.kernels.cache``): ``$BAKU_EXPORT_CACHE``, else ``$XDG_CACHE_HOME/baku/exports``
  (``~/.cache/baku/exports``), else ``<tmp>/baku-exports-<uid>``, each created 0700 and refused when it is a
  symlink, another user's, or writable by group or others (then a private temporary folder, removed at exit).

What is checked before a cached export is used (any failure means "rebuild", never "load"):

- the folder and its files pass ``unsafe_reason`` (per-user cache only: beside the checkpoint, whoever can
  write the export can already replace the weights, so ownership there proves nothing more);
- its metadata is readable and records this key and this checkpoint's weights sha256;
- ``model.onnx``'s sha256 matches the metadata (``ExportedNetwork`` checks it on the bytes it loads);
- the loaded graph's actions match the PyTorch network's on fixed random inputs (``runtime.parity``).

An export is written into a hidden sibling folder and renamed into place, so a reader sees no folder or a
complete one; of two processes exporting the same key at once, the second rename fails and that process
uses (and checks) the first one's folder.
"""

from __future__ import annotations

import atexit
import hashlib
import json
import os
import shutil
import tempfile
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Callable

EXPORT_SUBDIR = "export"
ENV = "BAKU_EXPORT_CACHE"
_private: Path | None = None  # this process's mkdtemp fallback, once made


@dataclass(frozen=True)
class ExportSettings:
    """What, besides the weights, changes the exported graph (each is part of the cache key)."""

    deterministic: bool = False  # sampling heads export their argmax / mode
    batch: int | None = None     # None = dynamic batch
    opset: int = 18
    fuse: bool = True            # ONNX Runtime's fused GELU / residual LayerNorm (baku.export.fuse)


def cache_key(weights_sha256: str, settings: ExportSettings) -> str:
    """24 hex characters naming one export of one checkpoint with one set of settings."""
    from baku import __version__
    from baku.export.onnx_export import FORMAT

    what = {"weights_sha256": weights_sha256, "settings": asdict(settings), "format": FORMAT, "baku": __version__}
    return hashlib.sha256(json.dumps(what, sort_keys=True).encode()).hexdigest()[:24]


def user_cache_dir() -> Path:
    """A per-user export cache only this user can write (the kernel cache's rules, its own folders)."""
    import warnings

    from baku.kernels.cache import unsafe_reason

    base = os.environ.get("XDG_CACHE_HOME") or os.path.join(os.path.expanduser("~"), ".cache")
    candidates = [Path(os.environ[ENV])] if os.environ.get(ENV) else [Path(base) / "baku" / "exports"]
    candidates.append(Path(tempfile.gettempdir()) / f"baku-exports-{os.getuid()}")
    for path in candidates:
        try:
            path.mkdir(mode=0o700, parents=True, exist_ok=True)
        except OSError:
            continue  # read-only home: try the next
        reason = unsafe_reason(path, want_dir=True)
        if reason is None:
            return path
        warnings.warn(f"baku: not using export cache {path}: {reason}; exporting into a private temporary "
                      f"folder instead (fix the folder's owner/mode, or set {ENV})", stacklevel=3)
        break  # a refused folder is not silently replaced by the predictable /tmp one
    global _private
    if _private is None:
        _private = Path(tempfile.mkdtemp(prefix="baku-exports-"))
        atexit.register(shutil.rmtree, _private, True)
    return _private


def _writable(root: Path) -> bool:
    """True if exports can be created under ``root`` (made if missing)."""
    try:
        root.mkdir(exist_ok=True)
    except OSError:
        return False
    return os.access(root, os.W_OK | os.X_OK)


def _unsafe(folder: Path) -> str | None:
    """Why a per-user cache entry must not be trusted (the folder or a file in it), else None."""
    from baku.kernels.cache import unsafe_reason

    reason = unsafe_reason(folder, want_dir=True)
    if reason is not None:
        return f"{folder}: {reason}"
    for f in folder.iterdir():
        reason = unsafe_reason(f, want_dir=False)
        if reason is not None:
            return f"{f}: {reason}"
    return None


def stale_reason(folder: Path, key: str, weights_sha256: str, check_owner: bool) -> str | None:
    """Why the export in ``folder`` must not be loaded as key ``key`` (None: it may, pending the hash and
    parity checks at load)."""
    from baku.export.onnx_export import META_NAME

    if check_owner:
        reason = _unsafe(folder)
        if reason is not None:
            return reason
    try:
        md = json.loads((folder / META_NAME).read_text())
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as e:
        return f"its metadata is unreadable ({type(e).__name__})"
    if not isinstance(md, dict) or md.get("export_key") != key:
        return "its metadata records another export key"
    if md.get("weights_sha256") != weights_sha256:
        return "its metadata records other weights"
    return None


def discard(folder: Path) -> None:
    """Remove a cached export: renamed aside first, so no reader ever sees it half deleted."""
    aside = folder.with_name(f".{folder.name}-stale-{os.getpid()}-{os.urandom(4).hex()}")
    try:
        os.rename(folder, aside)
    except OSError:
        return  # already gone (another process discarded it)
    shutil.rmtree(aside, ignore_errors=True)


@dataclass
class CacheEntry:
    """Where an export of ``key`` lives or will be written; ``check_owner`` for the per-user cache."""

    folder: Path
    key: str
    weights_sha256: str
    check_owner: bool


def locate(checkpoint: Path, key: str, weights_sha256: str, log: Callable[[str], None]) -> tuple[CacheEntry, bool]:
    """(entry, found): the cached export to load (found) or the place to write one (a stale entry found on
    the way is discarded and logged)."""
    entries = [CacheEntry(checkpoint / EXPORT_SUBDIR / key, key, weights_sha256, False)]
    write = entries[0] if _writable(checkpoint / EXPORT_SUBDIR) else None
    if write is None:
        entries.append(CacheEntry(user_cache_dir() / key, key, weights_sha256, True))
        write = entries[1]
    for e in entries:
        if not e.folder.exists():
            continue
        reason = stale_reason(e.folder, key, weights_sha256, e.check_owner)
        if reason is None:
            return e, True
        log(f"cached export {e.folder} not used: {reason}; exporting again")
        discard(e.folder)
    return write, False


def write_export(entry: CacheEntry, export: Callable[[Path], Path]) -> Path:
    """Run ``export(staging_folder)`` and rename the result into ``entry.folder``; returns the folder.
    ``export`` writes a complete export folder (``export_onnx``) at the path it is given."""
    from baku.export.onnx_export import META_NAME

    parent = entry.folder.parent
    parent.mkdir(parents=True, exist_ok=True)
    staging = Path(tempfile.mkdtemp(prefix=f".{entry.key}-", dir=parent))
    try:
        export(staging / "out")
        md_path = staging / "out" / META_NAME
        md = json.loads(md_path.read_text())
        md["export_key"] = entry.key
        md_path.write_text(json.dumps(md, indent=1))
        if entry.check_owner:
            for f in (staging / "out").iterdir():
                f.chmod(0o600)
            (staging / "out").chmod(0o700)
        try:
            os.rename(staging / "out", entry.folder)
        except OSError:
            if not entry.folder.is_dir():
                raise
            # another process published the same key first: keep theirs (it is checked like any cache entry)
    finally:
        shutil.rmtree(staging, ignore_errors=True)
    return entry.folder
