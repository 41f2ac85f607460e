"""Dataset checks run before training starts: every problem names its episode and key.

Reads only array headers and the low-dimensional arrays (never image pixels), so it is
cheap even for datasets far larger than memory.
"""

from __future__ import annotations

import numpy as np

from baku.data.store import DatasetError, EpisodeStore
from baku.suites import get_suite, is_simulated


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
    check_widths(store)


def check_widths(store: EpisodeStore) -> None:
    """Zero-padded mixed widths (DMC: states padded to 78, actions to 12) must be told apart.

    Applies to datasets of a suite that pads its widths (``Suite.padded_widths``: DMC) and to any dataset whose episodes record ``meta.state_dim``: every episode
    must record its true ``state_dim`` and ``action_dim``, the columns past them must be zero, and one
    instruction must not cover tasks of different widths (the policy could not tell which width it acts
    for). Raises DatasetError naming the episode."""
    metas = [e.get("meta") or {} for e in store.episodes]
    suite = store.info.get("suite")
    padded = is_simulated(suite) and get_suite(suite).padded_widths
    if not padded and not any("state_dim" in m for m in metas):
        return
    by_instr: dict[str, tuple[int, int, str]] = {}
    for e, m in zip(store.episodes, metas):
        where = f"{store.root}: episode {e['id']} (task {e.get('task', '?')})"
        if "state_dim" not in m or "action_dim" not in m:
            raise DatasetError(f"{where}: records no true state_dim / action_dim, so tasks of different widths "
                               "padded to one width cannot be told apart; re-collect it with `baku collect dmc`")
        widths = {"state": int(m["state_dim"]), "actions": int(m["action_dim"])}
        for key, w in widths.items():
            if key in store.keys:
                x = store.read(e["id"], key)
                if not 1 <= w <= x.shape[1] or np.any(x[:, w:] != 0):
                    raise DatasetError(f"{where}: key '{key}' is not zero past its recorded width {w} "
                                       f"(of {x.shape[1]}); the widths cannot be told apart")
        seen = by_instr.setdefault(e["instruction"], (widths["state"], widths["actions"], e.get("task", "?")))
        if seen[:2] != (widths["state"], widths["actions"]):
            raise DatasetError(f"{where}: instruction {e['instruction']!r} also names task {seen[2]} of widths "
                               f"state {seen[0]} / action {seen[1]}, this one has {widths['state']} / "
                               f"{widths['actions']}: give each width its own instruction")
