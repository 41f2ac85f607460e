"""The action-head interface.

A head maps trunk features at the action tokens to a whole action chunk, flattened
time-major into one vector of q*A numbers (the paper's chunk-as-one-vector). Targets are
normalized actions; ``mask`` marks the chunk steps that exist (False = past the episode
end or a padded history step) so that no loss is taken on padding.

Adding a head = one file with a subclass plus ``@register_head("name")``, imported in
``baku/models/heads/__init__.py``.
"""

from __future__ import annotations

import numpy as np
import torch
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

    def needs_fit(self) -> bool:
        """True when the head has a pre-training stage on the action chunks (k-means, VQ-VAE)."""
        return False

    def fit(self, chunks: np.ndarray, masks: np.ndarray, log=print) -> None:
        """Pre-training stage on normalized chunks [N, q*A] with masks [N, q]; default: nothing to do."""


def masked_mean(x: torch.Tensor, mask: torch.Tensor, action_dim: int) -> torch.Tensor:
    """Mean of per-element values x [B, T, q*A] with padded elements (mask [B, T, q] False) zeroed.

    The denominator is the number of element slots, not of valid ones: the loss of a batch is
    then a plain sum over samples, so N DDP ranks averaging their gradients compute exactly the
    gradient of one process on the whole batch (a per-rank valid count would not), and a
    padded step contributes nothing.
    """
    m = mask.to(x.dtype).repeat_interleave(action_dim, dim=-1)
    return (x * m).sum() / m.numel()
