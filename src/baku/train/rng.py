"""Random-number state of the training process: seeding, capture for checkpoints, isolation of side work.

Exact resume needs the RNG state a checkpoint stores to be the state an uninterrupted run
has at that step. The training step is the only thing allowed to draw from the global
generators (dropout, the diffusion head's noise and timesteps, GMM/BeT sampling in a
custom head). Everything else the trainer does between steps -- validation, the pre-fit
stage, starting DataLoader workers (whose iterator draws a base seed from the global
generator) -- runs inside ``isolated(...)``, which forks the generators and puts them back,
so it leaves no trace on the training stream whether or not it runs (a resume, a
pre-fit restored from the cache, a run extended to more steps).

Generators covered: torch's CPU generator, the CUDA generator of the device in use,
numpy's legacy global generator and Python's ``random``. baku's own code uses only
torch's; numpy and ``random`` are seeded and saved too so that a user's head that draws
from them resumes exactly as well.

DDP: every rank seeds with the same seed and draws the same amount (equal shards), so
rank 0's state is every rank's state; each rank restores it into its own CUDA device.
"""

from __future__ import annotations

import contextlib
import random

import numpy as np
import torch

_NP, _PY = "rng.numpy", "rng.python"


def seed_all(seed: int) -> None:
    """Seed torch (CPU and every CUDA device), numpy's global generator and ``random``."""
    torch.manual_seed(seed)
    np.random.seed(seed % 2**32)
    random.seed(seed)


def capture(device: torch.device | None = None) -> dict[str, torch.Tensor]:
    """The generators' state as tensors (for safetensors): torch CPU, ``device``'s CUDA, numpy, python."""
    out = {"rng.torch": torch.get_rng_state()}
    if device is not None and device.type == "cuda":
        out["rng.cuda"] = torch.cuda.get_rng_state(device)
    kind, keys, pos, has_gauss, gauss = np.random.get_state()
    assert kind == "MT19937"
    # MT19937: 624 uint32 words + position; the cached Gaussian is kept bit-exact as float64.
    out[_NP] = torch.from_numpy(np.concatenate([keys.astype(np.int64), [pos, has_gauss]]).astype(np.int64))
    out[_NP + ".gauss"] = torch.tensor([gauss], dtype=torch.float64)
    version, words, gauss_next = random.getstate()
    out[_PY] = torch.tensor([version, *words], dtype=torch.int64)
    out[_PY + ".gauss"] = torch.tensor([float("nan") if gauss_next is None else gauss_next], dtype=torch.float64)
    return out


def restore(state: dict[str, torch.Tensor], device: torch.device | None = None) -> None:
    """Put back what ``capture`` returned. Tolerates checkpoints from before numpy/python were saved
    (and the older per-device ``rng.cuda.<i>`` layout)."""
    torch.set_rng_state(state["rng.torch"])
    if device is not None and device.type == "cuda":
        if "rng.cuda" in state:
            torch.cuda.set_rng_state(state["rng.cuda"], device)
        else:
            old = [state[k] for k in sorted(state) if k.startswith("rng.cuda.")]
            if len(old) == torch.cuda.device_count():
                torch.cuda.set_rng_state_all(old)
    if _NP in state:
        v = state[_NP].numpy()
        np.random.set_state(("MT19937", v[:624].astype(np.uint32), int(v[624]), int(v[625]),
                             float(state[_NP + ".gauss"][0])))
    if _PY in state:
        v = state[_PY].tolist()
        g = float(state[_PY + ".gauss"][0])
        random.setstate((int(v[0]), tuple(int(x) for x in v[1:]), None if g != g else g))


@contextlib.contextmanager
def isolated(device: torch.device | None = None, seed: int | None = None):
    """Run side work without touching the training stream: fork every generator, seed them with
    ``seed`` if given (so the side work is itself reproducible), restore them on exit."""
    saved = capture(device)
    try:
        if seed is not None:
            torch.random.default_generator.manual_seed(seed)
            if device is not None and device.type == "cuda":
                with torch.cuda.device(device):
                    torch.cuda.manual_seed(seed)
            np.random.seed(seed % 2**32)
            random.seed(seed)
        yield
    finally:
        restore(saved, device)
