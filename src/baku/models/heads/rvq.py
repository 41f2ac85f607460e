"""Residual VQ-VAE over whole action chunks, the tokenizer of VQ-BeT (Lee et al. 2024).

Per the BAKU paper: 2 residual quantizers x 16 codes, latent 256. Encoder and decoder are
MLPs q*A -> 128 -> 128 -> 256 and back (as the reference). Codebooks are buffers updated
by an exponential moving average of the residuals assigned to them (decay 0.8, as the
reference), initialized from data and with unused codes re-seeded, so no codebook loss is
needed and no code stays dead. Everything here is plain torch on whatever device the
module is on (the reference hard-codes ``.cuda()``).
"""

from __future__ import annotations

from typing import Callable

import numpy as np
import torch
import torch.nn as nn
from tqdm.auto import tqdm

from baku.models.mlp import mlp


def nearest(r: torch.Tensor, codebook: torch.Tensor) -> torch.Tensor:
    """Index of the nearest code: r [N, L], codebook [K, L] -> long [N] (no N x K x L tensor)."""
    d = (r * r).sum(1, keepdim=True) - 2.0 * r @ codebook.T + (codebook * codebook).sum(1)
    return d.argmin(1)


class ResidualVQVAE(nn.Module):
    def __init__(self, in_dim: int, latent: int = 256, hidden: int = 128, quantizers: int = 2, codes: int = 16):
        super().__init__()
        self.in_dim, self.latent, self.quantizers, self.codes = in_dim, latent, quantizers, codes
        self.encoder = mlp([in_dim, hidden, hidden, latent])
        self.decoder = mlp([latent, hidden, hidden, in_dim])
        self.register_buffer("codebooks", torch.zeros(quantizers, codes, latent))

    def quantize(self, z: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, list[torch.Tensor]]:
        """z [N, L] -> (quantized [N, L], codes long [N, n_q], residual entering each level [N, L] x n_q)."""
        r, zq, codes, residuals = z, torch.zeros_like(z), [], []
        for j in range(self.quantizers):
            cb = self.codebooks[j]
            idx = nearest(r, cb)
            residuals.append(r)
            q = cb[idx]
            zq, r = zq + q, r - q
            codes.append(idx)
        return zq, torch.stack(codes, 1), residuals

    def embed(self, codes: torch.Tensor) -> torch.Tensor:
        """codes long [..., n_q] -> summed code vectors [..., L]."""
        return sum(self.codebooks[j][codes[..., j]] for j in range(self.quantizers))

    @torch.no_grad()
    def codes_of(self, x: torch.Tensor) -> torch.Tensor:
        """chunks [..., q*A] -> codes long [..., n_q] (fp32, outside autocast)."""
        with torch.autocast(x.device.type, enabled=False):
            z = self.encoder(x.float().reshape(-1, self.in_dim))
            return self.quantize(z)[1].reshape(*x.shape[:-1], self.quantizers)

    @torch.no_grad()
    def decode_codes(self, codes: torch.Tensor) -> torch.Tensor:
        """codes long [..., n_q] -> decoded chunks [..., q*A] (fp32)."""
        with torch.autocast(codes.device.type, enabled=False):
            return self.decoder(self.embed(codes).float())


def _l1(x: torch.Tensor, y: torch.Tensor, m: torch.Tensor) -> torch.Tensor:
    return ((x - y).abs() * m).sum() / m.sum().clamp_min(1.0)


def train_vqvae(vq: ResidualVQVAE, chunks: np.ndarray, elem_mask: np.ndarray, steps: int = 3000, batch: int = 2048,
                lr: float = 1e-3, weight_decay: float = 1e-4, decay: float = 0.8, commitment: float = 5.0,
                seed: int = 0, log: Callable[[str], None] = print, progress: bool = True) -> dict[str, float]:
    """Fit ``vq`` on canonicalized chunks [N, q*A] with element mask [N, q*A] (1 = real step).

    Loss: masked L1 reconstruction + ``commitment`` x |z - sg(z_q)|^2 (the reference's
    weights); the decoder sees z_q through a straight-through estimator. Returns the last
    metrics. Parameters are left frozen (requires_grad False) afterwards.
    """
    device = vq.codebooks.device
    x_all = torch.as_tensor(chunks, dtype=torch.float32, device=device)
    m_all = torch.as_tensor(elem_mask, dtype=torch.float32, device=device)
    n = len(x_all)
    gen = torch.Generator(device="cpu").manual_seed(seed)
    params = list(vq.encoder.parameters()) + list(vq.decoder.parameters())
    for p in params:
        p.requires_grad_(True)
    opt = torch.optim.Adam(params, lr=lr, weight_decay=weight_decay)
    K, L = vq.codes, vq.latent
    size = torch.zeros(vq.quantizers, K, device=device)
    total = torch.zeros(vq.quantizers, K, L, device=device)
    metrics: dict[str, float] = {}
    every = max(1, steps // 10)
    # disable=None: a bar only when stderr is a terminal (no carriage-return noise in log files).
    bar = tqdm(range(steps), desc=f"VQ-VAE ({vq.quantizers}x{K} codes, N={n})", disable=None if progress else True, leave=False)
    with torch.enable_grad():
        for step in bar:
            idx = torch.randint(n, (min(batch, n),), generator=gen).to(device)
            x, m = x_all[idx], m_all[idx]
            z = vq.encoder(x)
            with torch.no_grad():
                if step == 0:  # data init, level by level (level j sees the residual after levels < j)
                    r = z.detach()
                    for j in range(vq.quantizers):
                        pick = torch.randint(len(r), (K,), generator=gen).to(device)
                        vq.codebooks[j].copy_(r[pick])
                        size[j], total[j] = 1.0, r[pick]
                        r = r - vq.codebooks[j][nearest(r, vq.codebooks[j])]
                zq, codes, residuals = vq.quantize(z.detach())
            recon = vq.decoder(z + (zq - z).detach())
            rec = _l1(recon, x, m)
            commit = ((z - zq) ** 2).mean()
            loss = rec + commitment * commit
            opt.zero_grad(set_to_none=True)
            loss.backward()
            opt.step()
            with torch.no_grad():  # EMA codebook update + re-seeding of unused codes
                for j in range(vq.quantizers):
                    r = residuals[j]
                    onehot = torch.nn.functional.one_hot(codes[:, j], K).float()
                    size[j].mul_(decay).add_(onehot.sum(0), alpha=1 - decay)
                    total[j].mul_(decay).add_(onehot.T @ r, alpha=1 - decay)
                    dead = size[j] < 1e-3 * len(r) / K
                    if dead.any():
                        pick = torch.randint(len(r), (int(dead.sum()),), generator=gen).to(device)
                        size[j][dead], total[j][dead] = 1.0, r[pick]
                    vq.codebooks[j].copy_(total[j] / size[j].clamp_min(1e-5).unsqueeze(1))
            rec, commit = rec.detach(), commit.detach()
            if step % every == 0 or step == steps - 1:
                usage = [int(torch.unique(codes[:, j]).numel()) for j in range(vq.quantizers)]
                metrics = {"step": step, "recon_l1": float(rec), "commit": float(commit), "codes_used": usage}
                bar.set_postfix(l1=f"{float(rec):.4f}", used=usage, refresh=False)
                log(f"vqvae step {step + 1}/{steps}: recon L1 {float(rec):.4f}, commitment {float(commit):.4g}, "
                    f"codes used per level {usage}")
    bar.close()
    for p in params:  # frozen, and no stale .grad: the trainer's AdamW would otherwise step (and decay) them
        p.grad = None
        p.requires_grad_(False)
    return metrics
