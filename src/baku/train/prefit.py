"""Pre-fit stage of heads with one (BeT k-means, VQ-BeT VQ-VAE), cached across runs and resumes.

``prefit_head`` runs ``head.fit`` on the normalized training chunks, or restores the fitted
tensors from ``<cache_dir>/<head>-<key>.safetensors``. The key hashes the head's
``fit_config()`` (bins, codes, steps, ...), the trainer's data fingerprint (which episodes)
and the chunks themselves (so a change of normalization or chunk length also invalidates
it). A second run on the same data, or a resume, restores in milliseconds; changed data
refits. Cache files are safetensors (never pickle), written to a temporary name and
renamed, so a crash never leaves a half-written cache behind.
"""

from __future__ import annotations

import hashlib
import json
import os
import time
import uuid
from pathlib import Path
from typing import Callable

import numpy as np
from safetensors import safe_open
from safetensors.torch import load_file, save_file

CACHE_FORMAT = "baku-prefit-1"


def cache_key(head, chunks: np.ndarray, masks: np.ndarray, data_fingerprint: str) -> str:
    """Hex digest identifying the fitted state this head would compute on this data."""
    h = hashlib.sha256()
    h.update(json.dumps({"format": CACHE_FORMAT, "config": head.fit_config(), "data": data_fingerprint},
                        sort_keys=True).encode())
    for arr in (np.ascontiguousarray(chunks, dtype=np.float32), np.ascontiguousarray(masks, dtype=bool)):
        h.update(str(arr.shape).encode())
        h.update(arr.tobytes())
    return h.hexdigest()


def cache_path(cache_dir: Path, head, key: str) -> Path:
    return Path(cache_dir) / f"{head.name}-{key[:24]}.safetensors"


def _restore(head, path: Path, key: str, log: Callable) -> bool:
    try:
        with safe_open(str(path), "pt") as f:
            md = f.metadata() or {}
        if md.get("format") != CACHE_FORMAT or md.get("key") != key:
            log(f"prefit {head.name}: cache {path} is for other data or settings; refitting")
            return False
        head.load_fit_state(load_file(str(path)))
        return True
    except Exception as e:  # noqa: BLE001  unreadable (SafetensorError is no OSError) or stale layout: refit
        log(f"prefit {head.name}: cache {path} unusable ({e}); refitting")
        return False


def prefit_head(head, chunks: np.ndarray, masks: np.ndarray, cache_dir: Path, data_fingerprint: str,
                log: Callable[[str], None] = print) -> None:
    """Fit ``head`` on chunks [N, q*A] / masks [N, q], or restore its fitted state from the cache.

    Sets ``head.prefit_source`` to 'cache' or 'fit' (what happened, for logs and tests).
    """
    if not hasattr(head, "fit_state"):  # a head with a stage but no cacheable state: just fit
        head.fit(chunks, masks, log=log)
        head.prefit_source = "fit"
        return
    chunks = np.asarray(chunks, dtype=np.float32)
    masks = np.asarray(masks, dtype=bool)
    key = cache_key(head, chunks, masks, data_fingerprint)
    path = cache_path(cache_dir, head, key)
    if path.exists() and _restore(head, path, key, log):
        head.prefit_source = "cache"
        log(f"prefit {head.name}: restored fitted state from {path} (key {key[:12]})")
        return
    log(f"prefit {head.name}: fitting on {len(chunks)} chunks of {chunks.shape[1] if chunks.ndim > 1 else 0} "
        f"numbers ({json.dumps(head.fit_config(), sort_keys=True)})")
    t0 = time.perf_counter()
    head.fit(chunks, masks, log=log)
    seconds = time.perf_counter() - t0
    head.prefit_source = "fit"
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".tmp-{uuid.uuid4().hex[:8]}-{path.name}")
    md = {"format": CACHE_FORMAT, "key": key, "head": head.name, "data_fingerprint": str(data_fingerprint),
          "config": json.dumps(head.fit_config(), sort_keys=True), "chunks": str(len(chunks)),
          "fit_seconds": f"{seconds:.2f}"}
    save_file(head.fit_state(), str(tmp), metadata=md)
    os.replace(tmp, path)
    log(f"prefit {head.name}: fitted in {seconds:.1f} s, cached at {path}")
