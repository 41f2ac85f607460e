"""Normalization statistics for the low-dimensional keys (actions, proprio, state).

Computed once, streaming over episodes, stored in the dataset's ``stats.json`` and copied
into every checkpoint. Images are not normalized here: they stay uint8 until the model
scales them to [0, 1].
"""

from __future__ import annotations

import numpy as np

from baku.data.store import LOWDIM_KEYS


def compute_stats(store) -> dict[str, dict[str, list[float]]]:
    """Per-key, per-dimension min / max / mean / std over every frame of ``store``.

    Returns ``{key: {"min": [D], "max": [D], "mean": [D], "std": [D], "count": N}}``.
    """
    acc: dict[str, list] = {}
    for i in range(len(store)):
        for key in LOWDIM_KEYS:
            if key not in store.keys:
                continue
            x = store.read(i, key).astype(np.float64)
            if key not in acc:
                acc[key] = [x.min(0), x.max(0), np.zeros(x.shape[1]), np.zeros(x.shape[1]), 0]
            a = acc[key]
            a[0] = np.minimum(a[0], x.min(0))
            a[1] = np.maximum(a[1], x.max(0))
            a[2] += x.sum(0)
            a[3] += (x * x).sum(0)
            a[4] += len(x)
    out = {}
    for key, (lo, hi, s, ss, n) in acc.items():
        mean = s / n
        std = np.sqrt(np.maximum(ss / n - mean * mean, 0.0))
        out[key] = {"min": lo.tolist(), "max": hi.tolist(), "mean": mean.tolist(), "std": std.tolist(), "count": int(n)}
    return out
