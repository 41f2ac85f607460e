"""FiLM-conditioned ResNet-18 image encoder (stem + layer1-2, GroupNorm, spatial softmax).

As in the paper and the authors' code: ResNet-18 trained from scratch, only the stem and
the first two stages kept (layer3/4 discarded), every BatchNorm replaced by GroupNorm(8),
FiLM ``h <- (1 + gamma) * h + beta`` after each of the four BasicBlocks, then a 1x1 conv to
256 keypoint maps, a spatial softmax to 256 expected (x, y) pairs and a Linear to 512.
1,372,736 parameters with FiLM (978,752 without). The GroupNorm groups (with their ReLU, residual
add, max-pool and FiLM) and the spatial softmax go through ``baku.models.fused_layers``: fused CPU
kernels for bf16 channels-last training, the same PyTorch layers everywhere else.
"""

from __future__ import annotations

import torch
import torch.nn as nn

from baku.models.fused_layers import norm_act, norm_pool_relu, spatial_expectation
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

    def forward(self, x: torch.Tensor, film: tuple[torch.Tensor, torch.Tensor] | None = None) -> torch.Tensor:
        """[N, Cin, H, W] -> [N, Cout, H/stride, W/stride]; ``film`` = (beta, gamma) [N, Cout] each, applied
        after the block's final ReLU."""
        out = norm_act(self.conv1(x), self.norm1)
        res = x if self.downsample is None else norm_act(self.downsample[0](x), self.downsample[1], relu=False)
        return norm_act(self.conv2(out), self.norm2, residual=res, film=film)


class SpatialSoftmax(nn.Module):
    """[N, C, H, W] -> [N, 2K]: expected (x, y) in [-1, 1] of K learned keypoint maps."""

    def __init__(self, cin: int, keypoints: int = 256):
        super().__init__()
        self.conv = nn.Conv2d(cin, keypoints, 1)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        x = self.conv(x)
        return spatial_expectation(x).reshape(x.shape[0], -1).to(x.dtype)  # [N, K, 2] -> [N, 2K]: x0 y0 x1 ...


class FiLMResNet(nn.Module):
    """uint8-free image encoder: float [N, 3, H, W] in [0, 1] and condition [N, cond_dim] -> [N, out_dim]."""

    def __init__(self, cond_dim: int = 512, out_dim: int = 512, film: bool = True, pool: bool = True,
                 width: int = 64):
        """``width``: the stem's and layer1's channels, layer2 has twice as many (ResNet-18: 64; the
        ``tiny`` preset narrows it, ``model.encoder_width``)."""
        super().__init__()
        w = width
        self.widths = (w, w, 2 * w, 2 * w)
        self.out_channels = 2 * w
        # Applied as conv, then norm_pool_relu (GN -> max-pool -> ReLU, see baku.models.fused_layers);
        # a Sequential only to keep the reference's parameter names.
        self.stem = nn.Sequential(nn.Conv2d(3, w, 7, 2, 3, bias=False), _gn(w), nn.MaxPool2d(3, 2, 1), nn.ReLU())
        self.blocks = nn.ModuleList([BasicBlock(w, w), BasicBlock(w, w), BasicBlock(w, 2 * w, 2),
                                     BasicBlock(2 * w, 2 * w)])
        self.film = nn.ModuleList([nn.Linear(cond_dim, 2 * c) for c in self.widths]) if film else None
        # pool=False: the feature map is the output (RT-1's TokenLearner reads it), no unused head layers.
        self.pool = SpatialSoftmax(2 * w, 256) if pool else None
        self.proj = nn.Linear(512, out_dim) if pool else None
        # PyTorch's default init here; BakuModel applies the reference's rules (baku.models.init).

    def forward(self, x: torch.Tensor, cond: torch.Tensor | None = None) -> torch.Tensor:
        return self.proj(self.pool(self.feature_map(x, cond)))

    def feature_map(self, x: torch.Tensor, cond: torch.Tensor | None = None) -> torch.Tensor:
        """[N, 3, H, W] -> the FiLM'd map after the last block, [N, 2 * width, H/8, W/8]."""
        x = norm_pool_relu(self.stem[0](x), self.stem[1])
        for i, block in enumerate(self.blocks):
            film = None
            if self.film is not None and cond is not None:
                beta, gamma = self.film[i](cond).chunk(2, dim=-1)  # [N, C] each; order as in the reference
                film = (beta, gamma)
            x = block(x, film)
        return x
