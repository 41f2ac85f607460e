"""The action-head interface.

A head maps trunk features at the action tokens to a whole action chunk, flattened
time-major into one vector of q*A numbers (the paper's chunk-as-one-vector). Targets are
normalized actions; ``mask`` marks the chunk steps that exist (False = past the episode
end or a padded history step) so that no loss is taken on padding. Every loss term is a mean over
the real entries of the *global* batch (``masked_mean`` / ``global_mean``), so N DDP ranks take the
step one process would take on the whole batch.

Adding a head = one file with a subclass plus ``@register_head("name")``, imported in
``baku/models/heads/__init__.py``.
"""

from __future__ import annotations

import numpy as np
import torch
import torch.distributed as dist
import torch.nn as nn

HEADS: dict[str, type["ActionHead"]] = {}


def register_head(name: str):
    def deco(cls):
        HEADS[name] = cls
        cls.name = name
        return cls
    return deco


class ActionHead(nn.Module):
    """Base class. Subclasses implement ``loss`` and ``predict``.

    in_dim: trunk feature width D;  action_dim: A;  chunk: q.
    """

    name = "base"

    def __init__(self, in_dim: int, action_dim: int, chunk: int, cfg):
        super().__init__()
        self.in_dim, self.action_dim, self.chunk = in_dim, action_dim, chunk
        self.out_dim = action_dim * chunk

    def loss(self, feat: torch.Tensor, target: torch.Tensor, mask: torch.Tensor) -> dict[str, torch.Tensor]:
        """feat [B, T, D], target [B, T, q*A], mask bool [B, T, q] -> {"loss": scalar, ...}."""
        raise NotImplementedError

    def predict(self, feat: torch.Tensor) -> torch.Tensor:
        """feat [B, T, D] -> normalized action chunks [B, T, q*A]."""
        raise NotImplementedError

    def init_own_weights(self) -> None:
        """Initialization the model's shared rules (``baku.models.init``: orthogonal Linear, LayerNorm) do not
        cover; called after them. Default: none."""

    def needs_fit(self) -> bool:
        """True when the head has a pre-training stage on the action chunks (k-means, VQ-VAE)."""
        return False

    def fit(self, chunks: np.ndarray, masks: np.ndarray, log=print) -> None:
        """Pre-training stage on normalized chunks [N, q*A] with masks [N, q]; default: nothing to do."""


def _global(count: torch.Tensor) -> tuple[torch.Tensor, int]:
    """(count summed over the DDP ranks, world size) while a distributed *training* loss is computed;
    (count, 1) otherwise. The sum carries no gradient. Losses evaluated without gradients (validation,
    which runs on rank 0 alone) stay local: an all-reduce there would wait for ranks that never call it."""
    count = count.detach().float()
    if torch.is_grad_enabled() and dist.is_available() and dist.is_initialized() and dist.get_world_size() > 1:
        count = count.clone()
        dist.all_reduce(count)
        return count, dist.get_world_size()
    return count, 1


def global_mean(total: torch.Tensor, count: torch.Tensor) -> torch.Tensor:
    """``total / count`` with the count of the whole global batch: scalar sum of this rank's terms, scalar count.

    Under DDP (N ranks, each with its shard) the rank's loss is N * total / (global count): DDP averages
    the ranks' gradients, so the step follows the gradient of (sum over all ranks' terms) / (global count),
    exactly what one process computes on the whole batch, whatever the number of real (unpadded) terms
    each shard happens to hold. In one process this is plain ``total / count``. Every head's loss goes
    through here (tested against one process in ``tests/test_ddp.py``).
    """
    den, world = _global(count)
    return total * (world / den.clamp_min(1.0))


def masked_mean(x: torch.Tensor, mask: torch.Tensor, repeat: int = 1) -> torch.Tensor:
    """Mean of x over the real entries: x [..., n * repeat], mask [..., n] (bool or 0/1; each entry of
    the mask covers ``repeat`` consecutive entries of x, e.g. a chunk step covers its A action numbers).

    Padded entries (mask False: chunk steps past the episode end, padded history steps) count neither in
    the numerator nor in the denominator; the denominator is that of the global batch (``global_mean``).
    """
    m = mask.to(x.dtype)
    if repeat > 1:
        m = m.repeat_interleave(repeat, dim=-1)
    return global_mean((x * m).sum(), mask.float().sum() * repeat)
