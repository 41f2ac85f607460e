"""Behavior Transformer head (Shafiullah et al. 2022; BAKU appendix A.2): k-means bins + offsets.

Pre-fit stage: k-means with ``bet_bins`` (64) centers on the training chunks (whole q*A
vectors, masked steps canonicalized), computed once before training by
``baku.train.prefit`` and stored as the ``centers`` buffer, so it is in every checkpoint.

Network: the reference's shared trunk (``head_layers`` (2) Linear-ReLU layers and one more
Linear with no activation), a bin classifier (K logits) and an offset regressor with one
q*A offset per bin ([K, q*A], as in the original BeT).

Training: the true bin is the center nearest to the target chunk; the classifier gets a
focal loss (gamma = ``focal_gamma``) on it, and the offset *of the true bin* is regressed
to target - center[true] (masked MSE, weight ``bet_offset_weight``). The reference picks
the offset of the argmax-predicted bin while regressing to the true bin's residual; here
the offset is always conditioned on the bin it is relative to.

Inference: pick a bin (``bet_inference``: ``sample`` from the softmax (default, as BeT),
or ``argmax``) and return center[predicted] + offset[predicted].
"""

from __future__ import annotations

import numpy as np
import torch
import torch.nn as nn

from baku.models.heads.base import masked_mean, register_head
from baku.models.heads.chunks import fill_masked, fill_masked_np, row_valid
from baku.models.heads.fitted import FittedHead
from baku.models.heads.focal import focal_loss
from baku.models.heads.kmeans import assign, kmeans
from baku.models.mlp import mlp

BET_INFERENCE = ("sample", "argmax")


def pick(logits: torch.Tensor, how: str) -> torch.Tensor:
    """Class index per row of logits [..., K] -> long [...] by ``sample`` or ``argmax``."""
    if how == "argmax":
        return logits.argmax(-1)
    if how == "sample":
        flat = torch.softmax(logits.float().reshape(-1, logits.shape[-1]), dim=-1)
        return torch.multinomial(flat, 1).reshape(logits.shape[:-1])
    raise ValueError(f"unknown inference {how!r}; choose one of {list(BET_INFERENCE)}")


@register_head("bet")
class BeTHead(FittedHead):
    fit_prefixes = ("centers",)

    def __init__(self, in_dim: int, action_dim: int, chunk: int, cfg):
        super().__init__(in_dim, action_dim, chunk, cfg)
        self.bins = int(cfg.bet_bins)
        self.kmeans_iters = int(cfg.bet_kmeans_iters)
        self.offset_weight = float(cfg.bet_offset_weight)
        self.gamma = float(cfg.focal_gamma)
        self.inference = str(cfg.bet_inference)
        if self.inference not in BET_INFERENCE:
            raise ValueError(f"bet_inference={self.inference!r}: choose one of {list(BET_INFERENCE)}")
        h = cfg.head_hidden
        # As the reference: Linear-ReLU x head_layers, then Linear(h, h) with no activation.
        self.trunk = mlp([in_dim] + [h] * (cfg.head_layers + 1))
        self.bin_head = nn.Linear(h, self.bins)
        self.offset_head = nn.Linear(h, self.bins * self.out_dim)
        self.register_buffer("centers", torch.zeros(self.bins, self.out_dim))

    def fit_config(self) -> dict:
        return {**super().fit_config(), "bins": self.bins, "kmeans_iters": self.kmeans_iters, "seed": 0}

    def _fit(self, chunks: np.ndarray, masks: np.ndarray, log) -> None:
        x = fill_masked_np(chunks, masks, self.action_dim)
        centers = kmeans(x, self.bins, iters=self.kmeans_iters, seed=0, log=log)
        self.centers.copy_(centers.to(self.centers.device))

    def true_bin(self, target: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
        """Nearest center of each (canonicalized) target chunk: [B, T, q*A], [B, T, q] -> long [B, T]."""
        x = fill_masked(target.float(), mask, self.action_dim)
        with torch.autocast(x.device.type, enabled=False):
            idx, _ = assign(x.reshape(-1, self.out_dim), self.centers.float())
        return idx.reshape(x.shape[:-1])

    def forward_parts(self, feat: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """feat [B, T, D] -> (bin logits [B, T, K], offsets [B, T, K, q*A]), fp32."""
        z = self.trunk(feat)
        logits = self.bin_head(z).float()
        offsets = self.offset_head(z).float().reshape(*feat.shape[:-1], self.bins, self.out_dim)
        return logits, offsets

    def _chunk_of(self, bins: torch.Tensor, offsets: torch.Tensor) -> torch.Tensor:
        """center[bin] + offset[bin]: bins long [B, T], offsets [B, T, K, q*A] -> [B, T, q*A]."""
        off = offsets.gather(-2, bins[..., None, None].expand(*bins.shape, 1, self.out_dim)).squeeze(-2)
        return self.centers.float()[bins] + off

    def loss(self, feat, target, mask):
        logits, offsets = self.forward_parts(feat)
        with torch.no_grad():
            true = self.true_bin(target, mask)
        valid = row_valid(mask)
        focal = focal_loss(logits, true, self.gamma, weight=valid)
        pred = self._chunk_of(true, offsets)  # offset conditioned on the TRUE bin
        mse = masked_mean((pred - target.float()) ** 2, mask, self.action_dim)
        with torch.no_grad():
            acc = ((logits.argmax(-1) == true).float() * valid).sum() / valid.sum().clamp_min(1.0)
        return {"loss": focal + self.offset_weight * mse, "focal": focal.detach(), "offset_mse": mse.detach(),
                "bin_acc": acc}

    @torch.no_grad()
    def predict(self, feat: torch.Tensor, inference: str | None = None) -> torch.Tensor:
        """feat [B, T, D] -> chunks [B, T, q*A]: the offset of the PREDICTED bin added to its center."""
        logits, offsets = self.forward_parts(feat)
        return self._chunk_of(pick(logits, inference or self.inference), offsets)
