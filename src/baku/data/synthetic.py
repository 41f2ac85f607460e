"""A small synthetic multi-task dataset: the same observation needs opposite actions under two instructions.

A block sits on a line at position x; the image shows it as a bright square on a dark
background (its column gives x) and ``proprio`` is [x, 1 - x]. Under "push the block to
the left" the expert action is [-0.5 - 0.2 x, 0.4 (x - 0.5)]; under "push the block to the
right" the first component flips sign. A policy that ignores the instruction cannot do
better than predicting 0 for it. Used by the tests, the offline demo and the benchmarks.
"""

from __future__ import annotations

import numpy as np

from baku.data.store import DatasetWriter, Episode

INSTRUCTIONS = {"left": "push the block to the left", "right": "push the block to the right"}


def render_block(x: np.ndarray, size: int) -> np.ndarray:
    """uint8[T, size, size, 3] images of blocks at positions x [T] in [0, 1]."""
    img = np.full((len(x), size, size, 3), 20, np.uint8)
    half = max(1, size // 10)
    cols = np.clip((x * (size - 2 * half)).astype(int) + half, half, size - half - 1)
    for i, c in enumerate(cols):
        img[i, size // 2 - half:size // 2 + half, c - half:c + half] = (230, 200, 40)
    return img


def expert_action(x: np.ndarray, direction: float) -> np.ndarray:
    return np.stack([direction * (0.5 + 0.2 * x), 0.4 * (x - 0.5)], -1).astype(np.float32)


def make_toy_dataset(path, episodes_per_task: int = 20, image_size: int = 32, length: tuple[int, int] = (16, 28),
                     seed: int = 0, cameras: tuple[str, ...] = ("front",), with_proprio: bool = True) -> str:
    rng = np.random.default_rng(seed)
    with DatasetWriter(path, meta={"suite": "synthetic", "fps": 10, "source": "baku.data.synthetic"}) as w:
        for task, direction in (("left", -1.0), ("right", 1.0)):
            for _ in range(episodes_per_task):
                T = int(rng.integers(*length))
                x0 = rng.uniform(0.35, 0.65)
                x = np.clip(x0 + direction * 0.012 * np.arange(T), 0, 1)
                img = render_block(x, image_size)
                ep = Episode(actions=expert_action(x, direction), instruction=INSTRUCTIONS[task],
                             images={c: img for c in cameras}, task=task,
                             proprio=np.stack([x, 1 - x], -1).astype(np.float32) if with_proprio else None,
                             state=np.stack([x, 1 - x], -1).astype(np.float32), meta={"x0": float(x0)})
                w.add(ep)
    return str(path)
