"""Focal loss (Lin et al. 2017) over class logits, as BeT and VQ-BeT use for their bins/codes.

Down-weights easy examples by (1 - p_true)^gamma so that the rare modes of a multimodal
action distribution keep pulling on the classifier once the frequent ones are learnt.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F

from baku.models.heads.base import masked_mean


def focal_loss(logits: torch.Tensor, target: torch.Tensor, gamma: float = 2.0,
               weight: torch.Tensor | None = None) -> torch.Tensor:
    """Mean focal loss.

    logits [..., K] (any float dtype, computed in fp32); target long [...] in [0, K);
    weight [...] (e.g. 1 for rows with at least one real chunk step, 0 for padding) or None.
    gamma = 0 gives the cross-entropy.
    """
    logp = F.log_softmax(logits.float(), dim=-1)
    logp_t = logp.gather(-1, target.long().unsqueeze(-1)).squeeze(-1)
    loss = -((1.0 - logp_t.exp()).clamp_min(0.0) ** gamma) * logp_t
    # The mean over the weighted rows of the global batch (DDP ranks included): heads.base.masked_mean.
    return masked_mean(loss, torch.ones_like(loss) if weight is None else weight)
