"""What the paper's baselines (RT-1, MT-ACT) share: inputs, normalization and the instruction table as
``BakuModel`` has them, behind the model contract of ``baku.models.contract``."""

from __future__ import annotations

import torch

from baku.config import Config
from baku.models.contract import PolicyModel
from baku.models.inputs import lowdim_and_lang, setup_inputs
from baku.models.normalizer import Normalizer
from baku.models.text import TEXT_DIM


class BaselineModel(PolicyModel):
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


def images_to_float(images: torch.Tensor) -> torch.Tensor:
    """uint8 [..., H, W, 3] -> float [(...), 3, H, W] in [0, 1], divided by 255 exactly once (the authors'
    MT-ACT divides training images twice)."""
    x = images.reshape(-1, *images.shape[-3:]).permute(0, 3, 1, 2).float().div_(255.0)
    return x
