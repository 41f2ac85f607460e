"""Uniform per-dimension action bins (RT-1): fitted on the training actions, kept as buffers in the checkpoint.

Dimension a has ``bins`` values lo_a + k (hi_a - lo_a) / (bins - 1), k = 0 .. bins-1 (both ends included, as
the authors' RT1Head: target bin round((x - lo) / (hi - lo) * (bins - 1)), decoded lo + k / (bins - 1) *
(hi - lo)). A dimension the training actions never vary (hi = lo) gets every action into bin 0 and decodes
to lo, where the authors' code divides by zero.
"""

from __future__ import annotations

import numpy as np
import torch
import torch.nn as nn

EPS = 1e-8


class ActionBins(nn.Module):
    """encode: x [..., A] -> bin indices long [..., A]; decode: indices [..., A] -> values [..., A];
    expected: logits [..., A, bins] -> the probability-weighted mean of the bin values [..., A]."""

    def __init__(self, action_dim: int, bins: int):
        super().__init__()
        self.bins = bins
        # Before fit: [-1, 1], the range of min/max-normalized actions.
        self.register_buffer("lo", -torch.ones(action_dim))
        self.register_buffer("hi", torch.ones(action_dim))

    @torch.no_grad()
    def fit(self, actions: np.ndarray) -> None:
        """actions [N, A] (normalized training actions) -> per-dimension lo / hi."""
        a = torch.as_tensor(np.asarray(actions, np.float32)).reshape(-1, self.lo.numel())
        self.lo.copy_(a.min(0).values)
        self.hi.copy_(a.max(0).values)

    def _width(self) -> torch.Tensor:
        w = self.hi - self.lo
        return torch.where(w > EPS, w, torch.ones_like(w))  # constant dimension: any finite width

    def _constant(self) -> torch.Tensor:
        return (self.hi - self.lo) <= EPS

    def encode(self, x: torch.Tensor) -> torch.Tensor:
        k = torch.round((x.float() - self.lo) / self._width() * (self.bins - 1)).clamp_(0, self.bins - 1).long()
        return torch.where(self._constant(), torch.zeros_like(k), k)

    def values(self) -> torch.Tensor:
        """[A, bins]: the value of every bin."""
        k = torch.arange(self.bins, device=self.lo.device, dtype=torch.float32) / (self.bins - 1)
        return self.lo[:, None] + k[None] * (self.hi - self.lo)[:, None]

    def decode(self, k: torch.Tensor) -> torch.Tensor:
        return self.lo + k.float() / (self.bins - 1) * (self.hi - self.lo)

    def expected(self, logits: torch.Tensor) -> torch.Tensor:
        return (logits.float().softmax(-1) * self.values()).sum(-1)
