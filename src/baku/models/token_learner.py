"""TokenLearner (Ryoo et al. 2021, v1.1 with an MLP attention map), as RT-1 and the authors' rt1.py use it.

A feature map [N, C, H, W] becomes G tokens [N, G, C]: each token has its own two-layer MLP (1x1 convs, GELU,
hidden C * ff_mult) that computes an attention map [H, W] from the features; the token is the mean over the
map's positions of features x attention. The G MLPs run as one grouped convolution.

The authors build it and never give its parameters to any optimizer (and do not restore it from a
checkpoint), so their RT-1 runs on a random TokenLearner. Here it is an ordinary submodule of the model:
trained, saved and loaded with everything else (tests/test_rt1.py checks that a step changes it).
"""

from __future__ import annotations

import torch
import torch.nn as nn


class TokenLearner(nn.Module):
    """[N, C, H, W] -> [N, tokens, C]."""

    def __init__(self, dim: int, ff_mult: int = 2, tokens: int = 8):
        super().__init__()
        self.tokens = tokens
        inner = dim * ff_mult * tokens
        self.net = nn.Sequential(nn.Conv2d(dim * tokens, inner, 1, groups=tokens), nn.GELU(),
                                 nn.Conv2d(inner, tokens, 1, groups=tokens))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        n, c, h, w = x.shape
        attn = self.net(x.repeat(1, self.tokens, 1, 1))  # [N, G, H, W]: one map per token (group g sees all C)
        # mean over positions of x * attn, for each token: [N, G, HW] @ [N, HW, C] / HW -> [N, G, C]
        return torch.bmm(attn.flatten(2), x.flatten(2).transpose(1, 2)) / (h * w)
