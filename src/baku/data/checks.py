"""Dataset checks run before training starts: every problem names its episode and key.

Reads only array headers and the low-dimensional arrays (never image pixels), so it is
cheap even for datasets far larger than memory.
"""

from __future__ import annotations

import numpy as np

from baku.data.store import DatasetError, EpisodeStore


def check_store(store: EpisodeStore, need: list[str]) -> None:
    """Raise DatasetError on the first malformed episode. ``need``: keys the config requires."""
    if len(store) == 0:
        raise DatasetError(f"{store.root}: the dataset has no episodes")
    for key in need:
        if key not in store.keys:
            raise DatasetError(f"{store.root}: key '{key}' is missing from the dataset (it has {sorted(store.keys)})")
    for e in store.episodes:
        where = f"{store.root}: episode {e['id']} (task {e.get('task', '?')})"
        if not str(e.get("instruction", "")).strip():
            raise DatasetError(f"{where}: key 'instruction' is empty")
        for key, spec in store.keys.items():
            f = store._file(e["id"], key)
            if not f.exists():
                raise DatasetError(f"{where}: key '{key}' is missing (no {f.name})")
            try:
                _, dtype, shape = store._header(e["id"], key)
            except Exception as err:  # a corrupt header
                raise DatasetError(f"{where}: key '{key}' is unreadable ({err})") from None
            if str(dtype) != spec["dtype"]:
                raise DatasetError(f"{where}: key '{key}' has dtype {dtype}, the dataset declares {spec['dtype']}")
            if list(shape[1:]) != spec["shape"]:
                what = "action dimension" if key == "actions" else "shape"
                raise DatasetError(f"{where}: key '{key}' {what} {list(shape[1:])} differs from the dataset's "
                                   f"{spec['shape']}")
            if shape[0] != e["length"]:
                raise DatasetError(f"{where}: key '{key}' has {shape[0]} steps, the episode has {e['length']}")
            if not key.startswith("images."):
                x = store.read(e["id"], key)
                if not np.isfinite(x).all():
                    raise DatasetError(f"{where}: key '{key}' contains NaN or inf")
