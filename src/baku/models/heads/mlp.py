"""Deterministic MLP head (base BAKU): Linear-ReLU x2 then Linear to q*A with tanh.

The reference trains it with a fixed-sigma Gaussian NLL, which is 50 * MSE - 1.38; we use
the masked MSE directly (same gradients up to scale, a loss that is >= 0). ``model.mlp_loss=l1``
trains the masked mean absolute error instead (ACT's loss); ``mse`` is logged either way so runs
compare on one scale.
"""

from __future__ import annotations

import torch
import torch.nn as nn

from baku.models.heads.base import ActionHead, masked_mean, register_head
from baku.models.mlp import mlp


@register_head("mlp")
class MLPHead(ActionHead):
    def __init__(self, in_dim: int, action_dim: int, chunk: int, cfg):
        super().__init__(in_dim, action_dim, chunk, cfg)
        self.l1 = cfg.mlp_loss == "l1"
        sizes = [in_dim] + [cfg.head_hidden] * cfg.head_layers + [self.out_dim]
        self.net = mlp(sizes, out_act=nn.Tanh())

    def predict(self, feat: torch.Tensor) -> torch.Tensor:
        return self.net(feat)

    def loss(self, feat, target, mask):
        """feat (B, T, in_dim), target (B, T, q*A), mask (B, T) -> scalar losses."""
        diff = self.net(feat).float() - target
        mse = masked_mean(diff ** 2, mask, self.action_dim)
        if not self.l1:
            return {"loss": mse, "mse": mse.detach()}
        l1 = masked_mean(diff.abs(), mask, self.action_dim)
        return {"loss": l1, "l1": l1.detach(), "mse": mse.detach()}
