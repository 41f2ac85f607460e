"""Diffusion head (Chi et al. 2023 / Pearce et al. 2023; BAKU appendix A.2): a 2-layer transformer denoiser.

The head denoises the whole q*A chunk of one step at a time. Inside the denoiser the
chunk is read as q action tokens of A numbers (+ learned positions); they self-attend
(no causal mask: the chunk is denoised jointly) and cross-attend to a memory of two
tokens, the diffusion time step and the trunk feature of that step. ``diffusion_layers``
(2, the paper) decoder layers of width ``head_hidden`` with ``diffusion_heads`` (2) heads.

Every history step is an independent sample (T is folded into the batch), so the head
works with any history length, 1 included (the reference's masks only fit exactly 10),
and training (T steps) matches inference (the policy predicts from the last step only).

Training: DDPM with ``diffusion_train_steps`` (100) cosine-schedule steps, epsilon
prediction, MSE on the real chunk elements only; masked steps are canonicalized before
noising so their values cannot leak in. Inference: DDIM with ``diffusion_inference_steps``
(10) steps (``diffusion_sampler=ddpm`` runs the full 100-step chain as the reference).

EMA: the reference keeps an EMA of the denoiser; here the trainer's whole-model EMA
(``train.ema``) serves, since the denoiser is part of the model's state dict.
"""

from __future__ import annotations

import math

import torch
import torch.nn as nn
from einops import rearrange

from baku.models.heads.base import ActionHead, masked_mean, register_head
from baku.models.heads.chunks import fill_masked
from baku.models.heads.ddpm import NoiseSchedule
from baku.models.init import init_diffusion_denoiser


def timestep_embedding(t: torch.Tensor, dim: int) -> torch.Tensor:
    """Sinusoidal embedding of integer time steps t [N] -> [N, dim]."""
    half = dim // 2
    freqs = torch.exp(-math.log(10000.0) * torch.arange(half, device=t.device, dtype=torch.float32) / half)
    ang = t.float()[:, None] * freqs[None]
    emb = torch.cat([ang.sin(), ang.cos()], dim=-1)
    return emb if dim % 2 == 0 else torch.cat([emb, torch.zeros_like(emb[:, :1])], dim=-1)


class Denoiser(nn.Module):
    """eps(x_t, t, feat): x_t [N, q, A], t long [N], feat [N, D] -> [N, q, A]."""

    def __init__(self, action_dim: int, chunk: int, in_dim: int, width: int, layers: int, heads: int,
                 dropout: float):
        super().__init__()
        self.width = width
        self.inp = nn.Linear(action_dim, width)
        self.pos = nn.Parameter(torch.zeros(1, chunk, width))
        self.time = nn.Sequential(nn.Linear(width, 4 * width), nn.Mish(), nn.Linear(4 * width, width))
        self.cond = nn.Linear(in_dim, width)
        self.mem_pos = nn.Parameter(torch.zeros(1, 2, width))
        layer = nn.TransformerDecoderLayer(width, heads, 4 * width, dropout, activation="gelu", batch_first=True,
                                           norm_first=True)
        self.decoder = nn.TransformerDecoder(layer, layers)
        self.norm = nn.LayerNorm(width)
        self.out = nn.Linear(width, action_dim)  # pos, mem_pos, in_proj: initialized by baku.models.init

    def forward(self, x: torch.Tensor, t: torch.Tensor, feat: torch.Tensor) -> torch.Tensor:
        h = self.inp(x) + self.pos
        te = self.time(timestep_embedding(t, self.width).to(h.dtype))
        mem = torch.stack([te, self.cond(feat).to(te.dtype)], dim=1) + self.mem_pos
        return self.out(self.norm(self.decoder(h, mem)))


@register_head("diffusion")
class DiffusionHead(ActionHead):
    def __init__(self, in_dim: int, action_dim: int, chunk: int, cfg):
        super().__init__(in_dim, action_dim, chunk, cfg)
        self.inference_steps = int(cfg.diffusion_inference_steps)
        self.sampler = str(cfg.diffusion_sampler)
        if self.sampler not in ("ddim", "ddpm"):
            raise ValueError(f"diffusion_sampler={self.sampler!r}: choose 'ddim' or 'ddpm'")
        self.schedule = NoiseSchedule(int(cfg.diffusion_train_steps), float(cfg.diffusion_clip))
        self.net = Denoiser(action_dim, chunk, in_dim, cfg.head_hidden, int(cfg.diffusion_layers),
                            int(cfg.diffusion_heads), float(cfg.diffusion_dropout))

    def init_own_weights(self) -> None:
        init_diffusion_denoiser(self.net)

    def _eps(self, x: torch.Tensor, t: torch.Tensor, feat: torch.Tensor) -> torch.Tensor:
        """Flat chunks x [N, q*A] -> predicted noise [N, q*A] (fp32)."""
        xs = rearrange(x, "n (q a) -> n q a", q=self.chunk)
        return rearrange(self.net(xs.to(feat.dtype), t, feat).float(), "n q a -> n (q a)")

    def draw_noise(self, x0: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Training noise [N, q*A] and time steps long [N] for chunks x0 [N, q*A], from torch's generator."""
        noise = torch.randn_like(x0)
        return noise, torch.randint(0, self.schedule.train_steps, (len(x0),), device=x0.device)

    def loss(self, feat, target, mask):
        B, T = feat.shape[:2]
        x0 = fill_masked(target.float(), mask, self.action_dim).reshape(B * T, self.out_dim)
        f = feat.reshape(B * T, -1)
        noise, t = self.draw_noise(x0)
        eps = self._eps(self.schedule.add_noise(x0, noise, t), t, f)
        mse = masked_mean(((eps - noise) ** 2).reshape(B, T, -1), mask, self.action_dim)
        return {"loss": mse, "eps_mse": mse.detach()}

    @torch.no_grad()
    def predict(self, feat: torch.Tensor, steps: int | None = None, sampler: str | None = None) -> torch.Tensor:
        """feat [B, T, D] -> sampled chunks [B, T, q*A] (``steps`` DDIM steps by default)."""
        B, T = feat.shape[:2]
        f = feat.reshape(B * T, -1)
        x = self.schedule.sample(lambda xt, t: self._eps(xt, t, f), (B * T, self.out_dim), feat.device,
                                 steps=steps or self.inference_steps, sampler=sampler or self.sampler)
        return x.reshape(B, T, self.out_dim)
