"""Which runtime a checkpoint's policy runs on, and its ONNX Runtime backend loaded through the export cache.

``runtime="auto"`` (the default) takes ONNX Runtime when all of these hold, else PyTorch, with a one-line
reason (``Choice.reason``) that the commands print:

- the device is the CPU (the export runs on ONNX Runtime's CPU provider);
- the onnx extra is installed (``onnx``, ``onnxruntime``, ``onnxscript``);
- the head exports as configured (not ``diffusion``, whose sampling loop draws noise at every step, nor a
  head configured to sample: ``gmm``/``bet``/``vqbet`` with ``sample``, which only export with
  ``--deterministic``, an argmax that would change the policy's behaviour);
- the export (cached or new) loads, its hash matches, and its actions match the PyTorch network's
  (``OnnxBackend.parity``, max abs difference <= ``PARITY_TOL``).

``runtime="onnx"`` takes ONNX Runtime or raises ``RuntimeUnavailable`` saying why.
"""

from __future__ import annotations

import sys
from dataclasses import dataclass
from pathlib import Path
from typing import Callable

from baku.export.cache import CacheEntry, ExportSettings, cache_key, discard, locate, user_cache_dir, write_export
from baku.export.runtime import ExportError, OnnxBackend, RuntimeUnavailable, ensure_export, missing_package


def _stderr(line: str) -> None:
    print(line, file=sys.stderr, flush=True)


@dataclass
class Choice:
    """The runtime picked for a checkpoint: ``backend`` None = PyTorch, and ``reason`` says why."""

    backend: OnnxBackend | None
    reason: str | None = None


def _load_checked(folder: Path, model, threads: int, solo_threads: int) -> OnnxBackend:
    """An OnnxBackend of ``folder`` whose hash (at load), sizes and actions agree with ``model``."""
    backend = OnnxBackend(folder, threads, solo_threads=solo_threads)
    backend.check_against(model)
    backend.parity(model)
    return backend


def onnx_backend(model, meta: dict, export_dir=None, settings: ExportSettings = ExportSettings(), threads: int = 0,
                 solo_threads: int = 0, log: Callable[[str], None] = _stderr) -> OnnxBackend:
    """The checkpoint's network on ONNX Runtime: the cached export when it passes every check (else it is
    exported again), or ``export_dir``'s. Raises RuntimeUnavailable / ExportError."""
    from baku.eval.shard import weights_hash
    from baku.export.onnx_export import export_onnx

    if export_dir is not None:
        folder = ensure_export(model, meta, export_dir, deterministic=settings.deterministic, log=log)
        return _load_checked(folder, model, threads, solo_threads)
    weights = weights_hash(meta["path"])
    key = cache_key(weights, settings)
    entry, found = locate(Path(meta["path"]), key, weights, log)
    if found:
        try:
            return _load_checked(entry.folder, model, threads, solo_threads)
        except ExportError as e:
            log(f"cached export {entry.folder} not used: {e}; exporting again")
            discard(entry.folder)
            if entry.folder.exists():  # not ours to remove (a read-only checkpoint folder): the per-user cache
                entry = CacheEntry(user_cache_dir() / key, key, weights, True)
                discard(entry.folder)

    def export(out: Path) -> Path:
        return export_onnx(model, meta, out, batch=settings.batch, deterministic=settings.deterministic,
                           opset=settings.opset, fuse=settings.fuse, log=log)

    try:
        folder = write_export(entry, export)
    except ExportError as e:
        raise RuntimeUnavailable(f"--runtime onnx: {e}") from None
    return _load_checked(folder, model, threads, solo_threads)


def _one_line(e: Exception, limit: int = 300) -> str:
    text = " ".join(str(e).split())
    return text if len(text) <= limit else text[:limit - 3] + "..."


def choose(model, meta: dict, device: str = "cpu", export_dir=None, threads: int = 0, solo_threads: int = 0,
           log: Callable[[str], None] = _stderr) -> Choice:
    """``runtime="auto"``: ONNX Runtime when the checkpoint exports and matches PyTorch, else torch with the
    reason (never raises for a checkpoint that cannot export)."""
    if str(device).split(":")[0] != "cpu":
        return Choice(None, f"device {device}: the ONNX export runs on the CPU")
    mod = missing_package()
    if mod is not None:
        from baku.install import install_hint

        return Choice(None, f"the onnx extra is not installed ({mod} missing; {install_hint('onnx')})")
    from baku.export.onnx_export import head_inference

    try:
        head_inference(model)
    except ExportError as e:
        return Choice(None, _one_line(e).split(". ")[0])
    try:
        return Choice(onnx_backend(model, meta, export_dir, threads=threads, solo_threads=solo_threads, log=log))
    except (RuntimeUnavailable, ExportError) as e:
        return Choice(None, _one_line(e))
