"""The process settings a training run resolves before its first step: compute threads, kept memory, the
precision ``train.precision`` means on this device and whether the fused CPU kernels run.

:func:`configure_runtime` applies them to this process and returns what it chose; the config it reads is
left as it was given (the trainer records the resolved precision in the run's own copy, config.json).
"""

from __future__ import annotations

import os
from dataclasses import dataclass

import torch

from baku import kernels
from baku.config import Config
from baku.train.memory import retain_freed_memory
from baku.train.precision import Precision, resolve_precision


@dataclass(frozen=True)
class RuntimeChoices:
    threads: int
    """Torch compute threads: ``train.threads``, or (0) this rank's share of the cores minus data workers."""
    precision: Precision
    """``train.precision`` resolved for the device ('bf16' / 'fp32') and the fused kernels' mode."""
    retain_memory: bool
    """Freed memory stays in the process (CPU, ``train.retain_memory``)."""


def configure_runtime(cfg: Config, device: torch.device, world: int = 1) -> RuntimeChoices:
    """Set this process's threads, memory retention and kernels for training ``cfg`` on ``device`` with
    ``world`` ranks; returns the choices."""
    t = cfg.train
    threads = t.threads or max(1, (os.cpu_count() or 2) // world - cfg.data.num_workers)
    torch.set_num_threads(threads)
    retain = t.retain_memory and device.type == "cpu"
    if retain:
        retain_freed_memory()
    chosen = resolve_precision(t.precision, device, t.fused_kernels)  # 'auto' -> bf16 or fp32 for this CPU/GPU
    kernels.set_enabled(chosen.fused_kernels != "off")
    return RuntimeChoices(threads, chosen, retain)
