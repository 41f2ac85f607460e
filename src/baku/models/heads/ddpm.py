"""DDPM noise schedule with DDPM and DDIM samplers (epsilon prediction), written out in torch.

Matches what the reference configures in ``diffusers.DDPMScheduler``: 100 training steps,
the ``squaredcos_cap_v2`` (cosine) beta schedule, epsilon prediction and x0 clipping to
[-clip, clip]. ``sample`` runs either the full DDPM chain or DDIM (eta = 0) on a subset of
``steps`` time steps ("leading" spacing as diffusers), which is what keeps inference
inside a control budget.
"""

from __future__ import annotations

import math
from typing import Callable

import torch
import torch.nn as nn


def cosine_betas(steps: int, max_beta: float = 0.999) -> torch.Tensor:
    """Betas of the cosine schedule (Nichol & Dhariwal 2021), float64 [steps]."""
    f = lambda t: math.cos((t + 0.008) / 1.008 * math.pi / 2) ** 2  # noqa: E731
    return torch.tensor([min(1 - f((i + 1) / steps) / f(i / steps), max_beta) for i in range(steps)],
                        dtype=torch.float64)


class NoiseSchedule(nn.Module):
    """Buffers are non-persistent: they are recomputed from ``train_steps`` and never stored."""

    def __init__(self, train_steps: int = 100, clip: float = 1.0):
        super().__init__()
        self.train_steps, self.clip = train_steps, clip
        betas = cosine_betas(train_steps)
        abar = torch.cumprod(1 - betas, 0)
        self.register_buffer("betas", betas.float(), persistent=False)
        self.register_buffer("abar", abar.float(), persistent=False)

    def add_noise(self, x0: torch.Tensor, noise: torch.Tensor, t: torch.Tensor) -> torch.Tensor:
        """x_t = sqrt(abar_t) x0 + sqrt(1 - abar_t) noise; x0, noise [N, ...], t long [N]."""
        a = self.abar[t].view(-1, *([1] * (x0.dim() - 1)))
        return a.sqrt() * x0 + (1 - a).sqrt() * noise

    def _x0(self, x: torch.Tensor, eps: torch.Tensor, a: torch.Tensor) -> torch.Tensor:
        x0 = (x - (1 - a).sqrt() * eps) / a.sqrt()
        return x0.clamp(-self.clip, self.clip) if self.clip > 0 else x0

    def timesteps(self, steps: int) -> list[int]:
        """Descending time steps used by a ``steps``-step sampler."""
        steps = max(1, min(steps, self.train_steps))
        stride = self.train_steps // steps
        return [i * stride for i in range(steps)][::-1]

    @torch.no_grad()
    def sample(self, eps_fn: Callable[[torch.Tensor, torch.Tensor], torch.Tensor], shape: tuple[int, ...],
               device, steps: int = 10, sampler: str = "ddim") -> torch.Tensor:
        """Draw x0 [shape] from noise by ``sampler`` ('ddim' on ``steps`` steps, 'ddpm' on all steps).

        eps_fn(x_t [N, ...], t long [N]) -> predicted noise [N, ...].
        """
        x = torch.randn(shape, device=device)
        n = shape[0]
        if sampler == "ddpm":
            for t in range(self.train_steps - 1, -1, -1):
                tt = torch.full((n,), t, dtype=torch.long, device=device)
                a, beta = self.abar[t], self.betas[t]
                a_prev = self.abar[t - 1] if t > 0 else torch.ones((), device=device)
                x0 = self._x0(x, eps_fn(x, tt).float(), a)
                # Posterior q(x_{t-1} | x_t, x0) mean and variance (DDPM eq. 7).
                mean = (a_prev.sqrt() * beta / (1 - a)) * x0 + ((1 - beta).sqrt() * (1 - a_prev) / (1 - a)) * x
                if t > 0:
                    var = beta * (1 - a_prev) / (1 - a)
                    x = mean + var.clamp_min(1e-20).sqrt() * torch.randn_like(x)
                else:
                    x = mean
            return x
        if sampler != "ddim":
            raise ValueError(f"unknown diffusion sampler {sampler!r}; choose 'ddim' or 'ddpm'")
        ts = self.timesteps(steps)
        for i, t in enumerate(ts):
            tt = torch.full((n,), t, dtype=torch.long, device=device)
            a = self.abar[t]
            a_prev = self.abar[ts[i + 1]] if i + 1 < len(ts) else torch.ones((), device=device)
            x0 = self._x0(x, eps_fn(x, tt).float(), a)
            eps = (x - a.sqrt() * x0) / (1 - a).sqrt()  # re-derived from the clipped x0, as diffusers does
            x = a_prev.sqrt() * x0 + (1 - a_prev).sqrt() * eps
        return x
