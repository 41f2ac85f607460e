"""FiLM-conditioned ResNet-18 image encoder (stem + layer1-2, GroupNorm, spatial softmax).

As in the paper and the authors' code: ResNet-18 trained from scratch, only the stem and
the first two stages kept (layer3/4 discarded), every BatchNorm replaced by GroupNorm(8),
FiLM ``h <- (1 + gamma) * h + beta`` after each of the four BasicBlocks, then a 1x1 conv to
256 keypoint maps, a spatial softmax to 256 expected (x, y) pairs and a Linear to 512.
1,372,736 parameters with FiLM (978,752 without).
"""

from __future__ import annotations

import torch
import torch.nn as nn
import torch.nn.functional as F

from baku.models.group_norm import GroupNorm


def _gn(c: int) -> nn.GroupNorm:
    return GroupNorm(8, c)


class BasicBlock(nn.Module):
    def __init__(self, cin: int, cout: int, stride: int = 1):
        super().__init__()
        self.conv1 = nn.Conv2d(cin, cout, 3, stride, 1, bias=False)
        self.norm1 = _gn(cout)
        self.conv2 = nn.Conv2d(cout, cout, 3, 1, 1, bias=False)
        self.norm2 = _gn(cout)
        self.downsample = None
        if stride != 1 or cin != cout:
            self.downsample = nn.Sequential(nn.Conv2d(cin, cout, 1, stride, bias=False), _gn(cout))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        out = F.relu(self.norm1(self.conv1(x)))
        out = self.norm2(self.conv2(out))
        return F.relu(out + (x if self.downsample is None else self.downsample(x)))


class SpatialSoftmax(nn.Module):
    """[N, C, H, W] -> [N, 2K]: expected (x, y) in [-1, 1] of K learned keypoint maps."""

    def __init__(self, cin: int, keypoints: int = 256):
        super().__init__()
        self.conv = nn.Conv2d(cin, keypoints, 1)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        x = self.conv(x)
        n, k, h, w = x.shape
        # Softmax in fp32: bf16 over 121-256 positions loses the peak's sharpness.
        attn = torch.softmax(x.float().reshape(n, k, h * w), dim=-1)
        ys = torch.linspace(-1, 1, h, device=x.device)
        xs = torch.linspace(-1, 1, w, device=x.device)
        gy, gx = torch.meshgrid(ys, xs, indexing="ij")
        ex = (attn * gx.reshape(1, 1, -1)).sum(-1)
        ey = (attn * gy.reshape(1, 1, -1)).sum(-1)
        return torch.stack([ex, ey], dim=-1).reshape(n, 2 * k).to(x.dtype)


class FiLMResNet(nn.Module):
    """uint8-free image encoder: float [N, 3, H, W] in [0, 1] and condition [N, cond_dim] -> [N, out_dim]."""

    widths = (64, 64, 128, 128)

    def __init__(self, cond_dim: int = 512, out_dim: int = 512, film: bool = True):
        super().__init__()
        # ReLU after the max-pool, not before: max commutes with the monotone ReLU, so the output and
        # gradients are the reference's, and ReLU touches a 4x smaller map.
        self.stem = nn.Sequential(nn.Conv2d(3, 64, 7, 2, 3, bias=False), _gn(64), nn.MaxPool2d(3, 2, 1), nn.ReLU())
        self.blocks = nn.ModuleList([BasicBlock(64, 64), BasicBlock(64, 64), BasicBlock(64, 128, 2),
                                     BasicBlock(128, 128)])
        self.film = nn.ModuleList([nn.Linear(cond_dim, 2 * c) for c in self.widths]) if film else None
        self.pool = SpatialSoftmax(128, 256)
        self.proj = nn.Linear(512, out_dim)
        for m in self.modules():
            if isinstance(m, nn.Conv2d):
                nn.init.kaiming_normal_(m.weight, mode="fan_out", nonlinearity="relu")

    def forward(self, x: torch.Tensor, cond: torch.Tensor | None = None) -> torch.Tensor:
        x = self.stem(x)
        for i, block in enumerate(self.blocks):
            x = block(x)
            if self.film is not None and cond is not None:
                beta, gamma = self.film[i](cond).chunk(2, dim=-1)  # [N, C] each; order as in the reference
                x = torch.addcmul(beta[:, :, None, None], x, 1 + gamma[:, :, None, None])
        return self.proj(self.pool(x))
