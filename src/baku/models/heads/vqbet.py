"""VQ-BeT head (Lee et al. 2024; BAKU appendix A.2): residual-VQ codes of the chunk + offsets.

Pre-fit stage: a residual VQ-VAE (``vqbet_quantizers`` = 2 x ``vqbet_codes`` = 16 codes,
latent ``vqbet_latent`` = 256) trained on the training chunks by ``baku.train.prefit``,
with progress and logs, cached across runs and resumes. Its weights are frozen
parameters/buffers of this head (``vq.*``), so checkpoints carry them; the trainer's
optimizer never updates them (requires_grad is False outside the fit).

Network (the reference's ``sequentially_select``, three separate MLPs on the trunk feature,
no shared layers): code-1 logits from the feature (``head_layers`` (2) Linear-ReLU layers,
then Linear to K); code-j logits from the feature and one-hot codes < j (one hidden layer);
offsets [n_q, K, q*A] (``head_layers`` hidden layers), one per (level, code), summed over
the selected codes. 916,960 trainable parameters at the LIBERO config, as the reference.

Training: the true codes are the VQ-VAE codes of the target chunk. Focal losses on every
level (weights 5 and 0.5 as the reference; level j conditioned on the TRUE codes < j);
the offsets of the true codes are regressed so that decode(true codes) + offset matches
the target (masked L1, weight ``vqbet_offset_weight``).

Inference: pick codes level by level (``vqbet_inference``: ``sample`` (default, as the
reference) or ``argmax``), decode them and add their offsets.
"""

from __future__ import annotations

import numpy as np
import torch
import torch.nn as nn
import torch.nn.functional as F

from baku.models.heads.base import masked_mean, register_head
from baku.models.heads.bet import BET_INFERENCE, pick
from baku.models.heads.chunks import fill_masked, fill_masked_np, row_valid
from baku.models.heads.fitted import FittedHead
from baku.models.heads.focal import focal_loss
from baku.models.heads.rvq import ResidualVQVAE, train_vqvae
from baku.models.mlp import mlp


@register_head("vqbet")
class VQBeTHead(FittedHead):
    fit_prefixes = ("vq.",)

    def __init__(self, in_dim: int, action_dim: int, chunk: int, cfg):
        super().__init__(in_dim, action_dim, chunk, cfg)
        self.quantizers, self.codes = int(cfg.vqbet_quantizers), int(cfg.vqbet_codes)
        self.vq_cfg = {"latent": int(cfg.vqbet_latent), "hidden": int(cfg.vqbet_vqvae_hidden),
                       "steps": int(cfg.vqbet_vqvae_steps), "batch": int(cfg.vqbet_vqvae_batch),
                       "lr": float(cfg.vqbet_vqvae_lr), "decay": 0.8, "commitment": 5.0, "seed": 0}
        self.offset_weight = float(cfg.vqbet_offset_weight)
        self.gamma = float(cfg.focal_gamma)
        # Reference weights: 5 for the primary code, 0.5 for the secondary (and any further) code.
        self.code_weights = [5.0] + [0.5] * (self.quantizers - 1)
        self.inference = str(cfg.vqbet_inference)
        if self.inference not in BET_INFERENCE:
            raise ValueError(f"vqbet_inference={self.inference!r}: choose one of {list(BET_INFERENCE)}")
        self.vq = ResidualVQVAE(self.out_dim, self.vq_cfg["latent"], self.vq_cfg["hidden"], self.quantizers,
                                self.codes)
        self.vq.requires_grad_(False)
        h, K = cfg.head_hidden, self.codes
        hidden = [h] * cfg.head_layers
        # As the reference: MLP(D, [h, h, K]), MLP(D + K, [h, K]) and MLP(D, [h, h, n_q*K*q*A]).
        self.code_heads = nn.ModuleList(
            [mlp([in_dim, *hidden, K])] + [mlp([in_dim + j * K, h, K]) for j in range(1, self.quantizers)])
        self.offset_head = mlp([in_dim, *hidden, self.quantizers * K * self.out_dim])

    def fit_config(self) -> dict:
        return {**super().fit_config(), "quantizers": self.quantizers, "codes": self.codes, **self.vq_cfg}

    def _fit(self, chunks: np.ndarray, masks: np.ndarray, log) -> None:
        x = fill_masked_np(chunks, masks, self.action_dim)
        elem = np.repeat(masks.astype(np.float32), self.action_dim, axis=1)
        c = self.vq_cfg
        m = train_vqvae(self.vq, x, elem, steps=c["steps"], batch=c["batch"], lr=c["lr"], decay=c["decay"],
                        commitment=c["commitment"], seed=c["seed"], log=log)
        log(f"vqvae done: {m}")
        self.vq.requires_grad_(False)

    # ------------------------------------------------------------------------------------------
    def _logits(self, z: torch.Tensor, j: int, prev: torch.Tensor) -> torch.Tensor:
        """Level-j code logits [..., K] from the feature z [..., D] and codes < j (long [..., j])."""
        if j == 0:
            return self.code_heads[0](z).float()
        onehot = F.one_hot(prev[..., :j], self.codes).flatten(-2).to(z.dtype)
        return self.code_heads[j](torch.cat([z, onehot], dim=-1)).float()

    def _chunk_of(self, codes: torch.Tensor, offsets: torch.Tensor) -> torch.Tensor:
        """decode(codes) + sum_j offset[j, code_j]: codes [B, T, n_q], offsets [B, T, n_q, K, q*A] -> [B, T, q*A]."""
        idx = codes[..., None, None].expand(*codes.shape, 1, self.out_dim)
        off = offsets.gather(-2, idx).squeeze(-2).sum(-2)
        return self.vq.decode_codes(codes) + off

    def _offsets(self, z: torch.Tensor) -> torch.Tensor:
        return self.offset_head(z).float().reshape(*z.shape[:-1], self.quantizers, self.codes, self.out_dim)

    def loss(self, feat, target, mask):
        z = feat
        true = self.vq.codes_of(fill_masked(target.float(), mask, self.action_dim))  # [B, T, n_q]
        valid = row_valid(mask)
        out: dict[str, torch.Tensor] = {}
        total = 0.0
        for j in range(self.quantizers):
            logits = self._logits(z, j, true)  # conditioned on the TRUE earlier codes
            f = focal_loss(logits, true[..., j], self.gamma, weight=valid)
            total = total + self.code_weights[j] * f
            out[f"focal{j + 1}"] = f.detach()
            with torch.no_grad():
                out[f"code{j + 1}_acc"] = ((logits.argmax(-1) == true[..., j]).float() * valid).sum() / \
                    valid.sum().clamp_min(1.0)
        pred = self._chunk_of(true, self._offsets(z))  # offsets of the TRUE codes
        l1 = masked_mean((pred - target.float()).abs(), mask, self.action_dim)
        out.update(loss=total + self.offset_weight * l1, offset_l1=l1.detach())
        return out

    @torch.no_grad()
    def predict(self, feat: torch.Tensor, inference: str | None = None) -> torch.Tensor:
        """feat [B, T, D] -> chunks [B, T, q*A] from the PREDICTED codes, chosen level by level."""
        how = inference or self.inference
        z = feat
        codes = torch.zeros(*feat.shape[:-1], self.quantizers, dtype=torch.long, device=feat.device)
        for j in range(self.quantizers):
            codes[..., j] = pick(self._logits(z, j, codes), how)
        return self._chunk_of(codes, self._offsets(z))
