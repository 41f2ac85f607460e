"""What the paper's baselines (RT-1, MT-ACT) share with BAKU's model interface, so that one trainer, ``Policy``,
``baku eval``, ``baku serve`` and checkpoints serve all three.

The interface every architecture offers (``baku.models.arch.make_model`` builds one from a config):

- attributes ``cfg``, ``spec``, ``history``, ``chunk``, ``cameras``, ``use_proprio``, ``use_state``,
  ``use_lang``, ``goal`` (what ``Policy`` checks observations against), a ``normalizer`` and the
  ``instr_emb`` buffer (one row per training instruction; both are saved in the checkpoint);
- ``loss(batch) -> {"loss": scalar, ...}`` on a training batch: images uint8 [B, T, V, H, W, 3],
  proprio / state [B, T, P], instruction [B] (or lang [B, 384]), actions [B, T, q, A] raw,
  action_mask bool [B, T, q];
- ``predict(batch) -> [B, q, A]`` unnormalized actions for the last history step;
- optionally ``head`` with ``needs_fit`` / ``fit`` (a pre-training stage the trainer runs and caches) and
  ``param_groups()`` (optimizer groups with their own learning rates).
"""

from __future__ import annotations

import torch
import torch.nn as nn

from baku.config import Config
from baku.models.inputs import lowdim_and_lang, setup_inputs
from baku.models.normalizer import Normalizer
from baku.models.text import TEXT_DIM


class BaselineModel(nn.Module):
    """Base of RT-1 and MT-ACT: inputs, normalization and instruction table as ``BakuModel`` has them."""

    arch = "base"

    def __init__(self, cfg: Config, spec, stats: dict):
        super().__init__()
        d = cfg.data
        self.cfg, self.spec = cfg, spec
        self.history, self.chunk = d.history, d.chunk
        self.goal = False  # goal-image prompts are refused by config.validate for the baselines
        setup_inputs(self, cfg, spec)  # use_lang, use_state, cameras, use_proprio
        self.lowdim_dim = spec.state_dim if self.use_state else spec.proprio_dim if self.use_proprio else 0
        modes = {"actions": d.action_norm, "proprio": d.lowdim_norm, "state": d.lowdim_norm}
        self.normalizer = Normalizer(stats, modes)
        self.register_buffer("instr_emb", torch.zeros(len(spec.instructions), TEXT_DIM))

    def inputs(self, batch: dict[str, torch.Tensor]):
        """(images uint8 [B, T, V, H, W, 3] or None, normalized proprio/state [B, T, P] or None,
        instruction embedding [B, 384] or None)."""
        lowdim, lang = lowdim_and_lang(self, batch)
        return (batch["images"] if self.cameras else None), lowdim, lang

    def forward(self, batch: dict[str, torch.Tensor]) -> dict[str, torch.Tensor]:
        return self.loss(batch)  # DDP and torch.compile wrap forward()

    def param_counts(self) -> dict[str, int]:
        """Parameters per top-level module (and 'total'), as ``baku info`` prints them."""
        counts = {name: sum(p.numel() for p in mod.parameters()) for name, mod in self.named_children()}
        counts.update({name: p.numel() for name, p in self.named_parameters(recurse=False)})
        counts = {k: v for k, v in counts.items() if v}
        counts["total"] = sum(p.numel() for p in self.parameters())
        return counts


def images_to_float(images: torch.Tensor) -> torch.Tensor:
    """uint8 [..., H, W, 3] -> float [(...), 3, H, W] in [0, 1], divided by 255 exactly once (the authors'
    MT-ACT divides training images twice)."""
    x = images.reshape(-1, *images.shape[-3:]).permute(0, 3, 1, 2).float().div_(255.0)
    return x
