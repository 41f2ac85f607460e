"""Deterministic MLP head (base BAKU): Linear-ReLU x2 then Linear to q*A with tanh.

The reference trains it with a fixed-sigma Gaussian NLL, which is 50 * MSE - 1.38; we use
the masked MSE directly (same gradients up to scale, a loss that is >= 0).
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
        sizes = [in_dim] + [cfg.head_hidden] * cfg.head_layers + [self.out_dim]
        self.net = mlp(sizes, out_act=nn.Tanh())

    def predict(self, feat: torch.Tensor) -> torch.Tensor:
        return self.net(feat)

    def loss(self, feat, target, mask):
        err = (self.net(feat).float() - target) ** 2
        mse = masked_mean(err, mask, self.action_dim)
        return {"loss": mse, "mse": mse.detach()}
