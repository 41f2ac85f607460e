"""Gaussian-mixture head (Lynch et al. 2020; BAKU appendix A.2): 5 modes over the whole chunk.

Network: the reference's shared trunk, ``head_layers`` (2) Linear-ReLU layers of ``head_hidden``
and one more Linear with no activation (three Linear layers in all), then three linear
maps: mode means (tanh, since min/max-normalized targets live in [-1, 1]), per-element
scales (softplus + ``gmm_min_std``) and mode logits. Each mode is a diagonal Gaussian over
the q*A chunk vector. The loss is the mixture's negative log-likelihood of the real chunk
elements only (masked elements are left out of every mode's density, so their values are
irrelevant), divided by the number of real elements of the global batch.

Inference (``gmm_inference``):
- ``mode`` (default): the mean of the most likely mode, a chunk that some demonstrator did;
- ``sample``: draw a mode from the mixture weights, then a chunk from that Gaussian;
- ``mean``: the mixture mean sum_k pi_k mu_k, what the reference does, which averages the
  modes into an action nobody demonstrated.
"""

from __future__ import annotations

import math

import torch
import torch.nn as nn
import torch.nn.functional as F

from baku.models.heads.base import ActionHead, global_mean, register_head
from baku.models.mlp import mlp

GMM_INFERENCE = ("mode", "sample", "mean")


@register_head("gmm")
class GMMHead(ActionHead):
    def __init__(self, in_dim: int, action_dim: int, chunk: int, cfg):
        super().__init__(in_dim, action_dim, chunk, cfg)
        self.modes = int(cfg.gmm_modes)
        self.min_std = float(cfg.gmm_min_std)
        self.inference = str(cfg.gmm_inference)
        if self.inference not in GMM_INFERENCE:
            raise ValueError(f"gmm_inference={self.inference!r}: choose one of {list(GMM_INFERENCE)}")
        h = cfg.head_hidden
        # As the reference: Linear-ReLU x head_layers, then Linear(h, h) with no activation.
        self.trunk = mlp([in_dim] + [h] * (cfg.head_layers + 1))
        self.mean = nn.Linear(h, self.modes * self.out_dim)
        self.scale = nn.Linear(h, self.modes * self.out_dim)
        self.logits = nn.Linear(h, self.modes)

    def params(self, feat: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """feat [B, T, D] -> (means [B, T, K, q*A], stds [B, T, K, q*A], log weights [B, T, K]), fp32."""
        z = self.trunk(feat)
        shape = (*feat.shape[:-1], self.modes, self.out_dim)
        mu = torch.tanh(self.mean(z).float()).reshape(shape)
        std = F.softplus(self.scale(z).float()).reshape(shape) + self.min_std
        logw = F.log_softmax(self.logits(z).float(), dim=-1)
        return mu, std, logw

    def log_prob(self, feat: torch.Tensor, target: torch.Tensor, mask: torch.Tensor) -> tuple[torch.Tensor,
                                                                                                torch.Tensor]:
        """Mixture log-density of the real elements of each chunk: ([B, T], log weights [B, T, K])."""
        mu, std, logw = self.params(feat)
        m = mask.to(mu.dtype).repeat_interleave(self.action_dim, dim=-1).unsqueeze(-2)  # [B, T, 1, q*A]
        z = (target.float().unsqueeze(-2) - mu) / std
        # Masked elements get density 1 (log 0) in every mode, so their values cannot matter.
        elem = -0.5 * z * z - std.log() - 0.5 * math.log(2 * math.pi)
        per_mode = (torch.where(m > 0, elem, torch.zeros_like(elem))).sum(-1)  # [B, T, K]
        return torch.logsumexp(logw + per_mode, dim=-1), logw

    def loss(self, feat, target, mask):
        lp, logw = self.log_prob(feat, target, mask)
        # Per real element of the global batch (DDP ranks included), see heads.base.global_mean.
        nll = global_mean(-lp.sum(), mask.float().sum() * self.action_dim)
        with torch.no_grad():
            # Effective number of modes in use (exp of the mixture-weight entropy): 1 = collapsed.
            used = torch.exp(-(logw.exp() * logw).sum(-1)).mean()
        return {"loss": nll, "nll": nll.detach(), "modes_used": used}

    @torch.no_grad()
    def predict(self, feat: torch.Tensor, inference: str | None = None) -> torch.Tensor:
        """feat [B, T, D] -> chunks [B, T, q*A] by ``inference`` (default: the configured one)."""
        how = inference or self.inference
        mu, std, logw = self.params(feat)
        if how == "mean":
            return (logw.exp().unsqueeze(-1) * mu).sum(-2)
        if how == "mode":
            k = logw.argmax(-1)
        elif how == "sample":
            k = torch.multinomial(logw.exp().reshape(-1, self.modes), 1).reshape(logw.shape[:-1])
        else:
            raise ValueError(f"unknown GMM inference {how!r}; choose one of {list(GMM_INFERENCE)}")
        idx = k[..., None, None].expand(*k.shape, 1, self.out_dim)
        mu_k = mu.gather(-2, idx).squeeze(-2)
        if how == "mode":
            return mu_k
        return mu_k + std.gather(-2, idx).squeeze(-2) * torch.randn_like(mu_k)
