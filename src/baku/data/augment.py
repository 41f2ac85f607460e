"""Training-time image augmentation: random shift (pad, then crop back), as DrQ and Diffusion Policy do.

The paper trains without augmentation in simulation; ``data.augment=shift`` is a lever measured with
``baku ablate`` (README says where the default differs). Only the training sampler applies it, so
validation, evaluation and ``baku serve`` see the images as they are.

The shift of one sample's camera is the same for every step of its history window: the policy
sees one consistent viewpoint across time, and a shifted history is still a plausible history.
Shifts are drawn from ``default_rng([seed, step, 3])`` for the whole global batch before it is
split across DDP ranks, so a batch is a pure function of (seed, step) as before: resume stays exact
and N ranks see the augmentation one process would.
"""

from __future__ import annotations

import numpy as np

AUGMENTS = ("none", "shift")


def draw_shifts(rng: np.random.Generator, batch: int, views: int, pad: int) -> np.ndarray:
    """int64[batch, views, 2]: (dy, dx) offsets in [0, 2 * pad] of the crop inside the padded image."""
    return rng.integers(0, 2 * pad + 1, size=(batch, views, 2))


def random_shift(images: np.ndarray, shifts: np.ndarray, pad: int) -> np.ndarray:
    """Shift uint8[B, T, V, H, W, 3] images by ``shifts`` [B, V, 2] with edge padding ``pad``.

    Returns a new uint8 array of the same shape. A shift of (pad, pad) is the identity.
    """
    if pad == 0:
        return images
    B, T, V, H, W, C = images.shape
    padded = np.pad(images, ((0, 0), (0, 0), (0, 0), (pad, pad), (pad, pad), (0, 0)), mode="edge")
    out = np.empty_like(images)
    for b in range(B):
        for v in range(V):
            dy, dx = int(shifts[b, v, 0]), int(shifts[b, v, 1])
            out[b, :, v] = padded[b, :, v, dy:dy + H, dx:dx + W]
    return out


def check(augment: str, pad: int, image_size: int | None = None) -> None:
    """ValueError naming the key for settings that cannot work."""
    if augment not in AUGMENTS:
        raise ValueError(f"data.augment={augment!r}: choose one of {', '.join(AUGMENTS)}")
    if pad < 0:
        raise ValueError(f"data.augment_pad={pad} must be >= 0")
    if image_size and augment == "shift" and 2 * pad >= image_size:
        raise ValueError(f"data.augment_pad={pad} is too large for {image_size}px images (needs 2 * pad < size)")
