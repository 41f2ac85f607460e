"""RT-1 as the paper's baseline (the authors' ``agent/rt1.py``), in baku's framework.

Tokens (prompt once in front, then one group per history step)::

    [lang] + for t in 1..T: [8 TokenLearner tokens x V views | state(t)] [proprio(t)] [ACT]

Each view goes through BAKU's FiLM-conditioned ResNet encoder up to its feature map ([128, H/8, W/8], before
the spatial softmax), a TokenLearner (8 tokens per view) and Linear(128 -> 512). A causal GPT (width 512 as
the authors ran it, 8 layers, 4 heads) reads the sequence; at every ACT position a head (3 Linear-ReLU
layers, then Linear to A x 256 logits) classifies each action dimension into 256 uniform bins fitted on the
training actions. Cross-entropy at every history step (history 6), argmax decoding (``model.rt1_decode``:
or the expected bin value), one action per step (data.chunk=1).

Differences from the authors' code, on purpose (README, docs/baselines.md): the TokenLearner is trained,
saved and restored (theirs is in no optimizer and not restored); constant action dimensions do not divide
by zero; the encoder has no unused spatial-softmax layers; the position table is sized to the sequence.
"""

from __future__ import annotations

import numpy as np
import torch
import torch.nn as nn
import torch.nn.functional as F
from einops import rearrange

from baku.config import Config
from baku.models.action_bins import ActionBins
from baku.models.baseline import BaselineModel, images_to_float
from baku.models.heads.base import masked_mean
from baku.models.init import POS_STD, init_encoder, layer_norms, orthogonal_linears, torch_default
from baku.models.mlp import mlp
from baku.models.resnet_film import FiLMResNet
from baku.models.text import TEXT_DIM
from baku.models.token_learner import TokenLearner
from baku.models.trunk import GPTTrunk


class RT1Head(nn.Module):
    """features [B, T, D] -> logits [B, T, A, bins]; its bins are fitted by the trainer's pre-fit stage."""

    name = "rt1"

    def __init__(self, in_dim: int, hidden: int, action_dim: int, bins: int):
        super().__init__()
        self.action_dim, self.n_bins = action_dim, bins
        self.share = mlp([in_dim, hidden, hidden, hidden])  # the authors' 2 hidden layers + one Linear
        self.bin_head = nn.Linear(hidden, action_dim * bins)
        self.bins = ActionBins(action_dim, bins)

    def forward(self, feat: torch.Tensor) -> torch.Tensor:
        return rearrange(self.bin_head(self.share(feat)), "b t (a k) -> b t a k", a=self.action_dim)

    # The trainer's pre-fit interface (baku.train.prefit): fitted on the normalized training actions, cached.
    def needs_fit(self) -> bool:
        return True

    def fit(self, chunks: np.ndarray, masks: np.ndarray, log=print) -> None:
        """chunks [N, A] (chunk 1), masks [N, 1]: per-dimension min / max of the real actions."""
        self.bins.fit(np.asarray(chunks)[np.asarray(masks)[:, 0]])

    def fit_config(self) -> dict:
        return {"bins": self.n_bins, "action_dim": self.action_dim}

    def fit_state(self) -> dict[str, torch.Tensor]:
        return {"lo": self.bins.lo.detach().cpu().clone(), "hi": self.bins.hi.detach().cpu().clone()}

    def load_fit_state(self, state: dict[str, torch.Tensor]) -> None:
        self.bins.lo.copy_(state["lo"])
        self.bins.hi.copy_(state["hi"])


class RT1Model(BaselineModel):
    arch = "rt1"

    def __init__(self, cfg: Config, spec, stats: dict):
        super().__init__(cfg, spec, stats)
        m = cfg.model
        R, H = m.repr_dim, m.hidden_dim
        self.lang_proj = mlp([TEXT_DIM, R, R]) if self.use_lang else None
        if self.cameras:  # one encoder shared by the views, as the authors
            self.encoder = FiLMResNet(R, R, film=m.film and self.use_lang, pool=False, width=m.encoder_width)
            fmap = self.encoder.out_channels  # 128 at the paper's width
            self.token_learner = TokenLearner(fmap, ff_mult=2, tokens=m.rt1_tokens)
            self.image_proj = nn.Linear(fmap, R)
        self.proprio_proj = mlp([spec.proprio_dim, R, R]) if self.use_proprio else None
        self.state_proj = mlp([spec.state_dim, R, R]) if self.use_state else None
        self.action_token = nn.Parameter(torch.empty(1, 1, 1, R))
        self.tokens_per_step = len(self.cameras) * m.rt1_tokens + int(self.use_proprio or self.use_state) + 1
        self.n_prompt = int(self.use_lang)
        need = self.n_prompt + self.history * self.tokens_per_step
        block = m.block_size or need
        if block < need:
            raise ValueError(f"model.block_size={block} is smaller than the {need} tokens this config needs")
        self.trunk = GPTTrunk(R, H, m.n_layer, m.n_head, m.dropout, block)
        self.head = RT1Head(H, H, spec.action_dim, m.rt1_bins)
        self._init()

    def prefit_stage(self) -> RT1Head:
        return self.head  # its bins, fitted on the training actions

    def _init(self) -> None:
        """As the authors: torchvision's ResNet rule on the encoder, PyTorch defaults on TokenLearner, image
        projector and state encoder, orthogonal Linear layers (utils.weight_init) on the language / proprio
        projectors and the actor (trunk, head), N(0, 1) action token, N(0, 0.02) positions."""
        if self.cameras:
            init_encoder(self.encoder)
            torch_default(self.token_learner)
            torch_default(self.image_proj)
        orthogonal_linears(self.lang_proj)
        orthogonal_linears(self.proprio_proj)
        torch_default(self.state_proj)
        orthogonal_linears(self.trunk)
        layer_norms(self.trunk)
        nn.init.normal_(self.trunk.wpe.weight, std=POS_STD)
        with torch.no_grad():
            self.action_token.normal_()
        orthogonal_linears(self.head)

    def encode_images(self, images: torch.Tensor, cond: torch.Tensor | None) -> torch.Tensor:
        """uint8 [B, T, V, H, W, 3] (+ condition [B, R]) -> [B, T, V * tokens, R]."""
        B, T, V = images.shape[:3]
        x = images_to_float(images)  # [(B T V), 3, H, W]
        if self.cfg.train.channels_last:
            x = x.contiguous(memory_format=torch.channels_last)
        c = None if cond is None else cond.repeat_interleave(T * V, dim=0)
        tokens = self.image_proj(self.token_learner(self.encoder.feature_map(x, c)))  # [(B T V), k, R]
        return rearrange(tokens, "(b t v) k r -> b t (v k) r", b=B, t=T)

    def features(self, batch: dict[str, torch.Tensor]) -> torch.Tensor:
        """-> trunk features at the ACT positions, [B, T, hidden]."""
        images, lowdim, lang = self.inputs(batch)
        cond = self.lang_proj(lang) if self.use_lang else None  # [B, R]
        step = []
        if self.cameras:
            step.append(self.encode_images(images, cond))
        if self.proprio_proj is not None:
            step.append(self.proprio_proj(lowdim).unsqueeze(2))
        if self.state_proj is not None:
            step.append(self.state_proj(lowdim).unsqueeze(2))
        obs = torch.cat(step, dim=2)  # [B, T, K, R]
        B, T = obs.shape[:2]
        act = self.action_token.to(obs.dtype).expand(B, T, 1, -1)
        seq = rearrange(torch.cat([obs, act], dim=2), "b t k r -> b (t k) r")
        if cond is not None:
            seq = torch.cat([cond.unsqueeze(1).to(seq.dtype), seq], dim=1)
        out = self.trunk(seq)[:, self.n_prompt:]
        return out[:, self.tokens_per_step - 1::self.tokens_per_step]

    def loss(self, batch: dict[str, torch.Tensor]) -> dict[str, torch.Tensor]:
        """Cross-entropy of every action dimension's bin at every (real) history step."""
        logits = self.head(self.features(batch)).float()  # [B, T, A, bins]
        target = self.head.bins.encode(self.normalizer.normalize("actions", batch["actions"][:, :, 0]))  # [B, T, A]
        ce = F.cross_entropy(logits.flatten(0, 2), target.flatten(), reduction="none").view(target.shape)
        loss = masked_mean(ce, batch["action_mask"][:, :, 0:1], self.spec.action_dim)
        acc = (logits.argmax(-1) == target).float().mean()
        return {"loss": loss, "ce": loss.detach(), "bin_accuracy": acc.detach()}

    @torch.no_grad()
    def predict(self, batch: dict[str, torch.Tensor]) -> torch.Tensor:
        """Unnormalized actions for the last history step, as chunks of one: [B, 1, A]."""
        logits = self.head(self.features(batch)[:, -1:]).float()[:, 0]  # [B, A, bins]
        bins = self.head.bins
        a = bins.expected(logits) if self.cfg.model.rt1_decode == "expected" else bins.decode(logits.argmax(-1))
        return self.normalizer.unnormalize("actions", a)[:, None]
