"""Helpers shared by the heads that reason about whole chunks (BeT, VQ-BeT, diffusion).

Masked chunk steps (past the episode end, or a padded history step) carry no information.
Heads that embed or cluster the whole q*A vector must not see their values, otherwise
changing a masked target would change the true bin / code / noised input. ``fill_masked``
rewrites them canonically: every masked step repeats the last real step before it (what
the sampler already writes), and a chunk with no real step becomes zeros.
"""

from __future__ import annotations

import numpy as np
import torch


def fill_masked(target: torch.Tensor, mask: torch.Tensor, action_dim: int) -> torch.Tensor:
    """target [..., q*A], mask bool [..., q] -> target [..., q*A] with masked steps canonical.

    Step j takes the value of step j' = the last real step <= j; steps before the first
    real step take the first real step; chunks with no real step are zeros.
    """
    q = mask.shape[-1]
    x = target.reshape(*target.shape[:-1], q, action_dim)
    m = mask.bool()
    idx = torch.arange(q, device=mask.device).expand_as(m)
    last = torch.where(m, idx, torch.full_like(idx, -1)).cummax(dim=-1).values  # last real step <= j
    first = torch.where(m, idx, torch.full_like(idx, q)).min(dim=-1, keepdim=True).values
    src = torch.where(last >= 0, last, first.expand_as(last)).clamp(0, q - 1)
    out = x.gather(-2, src.unsqueeze(-1).expand_as(x))
    out = torch.where(m.any(-1, keepdim=True).unsqueeze(-1), out, torch.zeros_like(out))
    return out.reshape(target.shape)


def fill_masked_np(chunks: np.ndarray, masks: np.ndarray, action_dim: int) -> np.ndarray:
    """numpy version of ``fill_masked`` for the pre-fit stages: [N, q*A], [N, q] -> float32 [N, q*A]."""
    out = fill_masked(torch.from_numpy(np.ascontiguousarray(chunks, dtype=np.float32)),
                      torch.from_numpy(np.ascontiguousarray(masks, dtype=bool)), action_dim)
    return out.numpy()


def row_valid(mask: torch.Tensor) -> torch.Tensor:
    """mask [..., q] -> float [...]: 1 where the chunk has at least one real step."""
    return mask.any(-1).float()
