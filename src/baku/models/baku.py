"""The BAKU policy network: sensory encoders -> token sequence -> trunk -> action head.

Tokens (one row per step, prompt once in front)::

    [lang] [goal_1 ... goal_V] + for t in 1..T: [view_1(t) ... view_V(t), proprio(t) | state(t), ACT]

(lang unless model.language=false; goal views only with model.prompt=goal|intermediate_goal.)

The trunk's outputs at the ACT positions ([B, T, hidden]) go to the action head, which
predicts a whole chunk of q actions per step as one q*A vector.
"""

from __future__ import annotations

import torch
import torch.nn as nn
from einops import rearrange

from baku.config import Config
from baku.models.contract import ModelSpec, PolicyModel
from baku.models.heads import HEADS
from baku.models.init import init_weights
from baku.models.inputs import lowdim_and_lang, setup_inputs
from baku.models.mlp import mlp
from baku.models.normalizer import Normalizer
from baku.models.resnet_film import FiLMResNet
from baku.models.text import TEXT_DIM
from baku.models.trunk import GPTTrunk, MLPTrunk


class BakuModel(PolicyModel):
    """The model contract (``baku.models.contract``) for BAKU. Options (config): trunk gpt|mlp, tokens separate|concat, prompt text|goal|intermediate_goal,
    history h with loss at every action token or the last, FiLM on/off, shared/separate encoders."""

    arch = "baku"

    def __init__(self, cfg: Config, spec: ModelSpec, stats: dict):
        super().__init__()
        m, d = cfg.model, cfg.data
        self.cfg, self.spec = cfg, spec
        self.history, self.chunk = d.history, d.chunk
        self.goal = m.prompt != "text"
        # As the reference: goal images are prompted after the instruction token, and FiLM'd by it,
        # unless model.language=false (its use_language=false), which runs on goal images alone.
        setup_inputs(self, cfg, spec)  # use_lang, use_state, cameras, use_proprio (baku.models.inputs)
        if self.goal and not self.cameras:
            raise ValueError(f"model.prompt={m.prompt} needs camera images (goal images)")
        R = m.repr_dim
        n_enc = len(self.cameras) if m.separate_encoders else min(1, len(self.cameras))
        self.encoders = nn.ModuleList([FiLMResNet(R, R, film=m.film and self.use_lang, width=m.encoder_width)
                                       for _ in range(n_enc)])
        self.lang_proj = mlp([TEXT_DIM, R, R]) if self.use_lang else None
        self.proprio_proj = mlp([spec.proprio_dim, R, R]) if self.use_proprio else None
        self.state_proj = mlp([spec.state_dim, R, R]) if self.use_state else None
        # Only the parameters this configuration uses are registered: DDP (without the slower
        # find_unused_parameters) fails on a parameter that receives no gradient.
        if m.trunk == "gpt":
            self.action_token = nn.Parameter(torch.empty(1, 1, 1, R))
        else:  # the MLP trunk reads the sensory tokens only
            self.register_parameter("action_token", None)
        sensory = len(self.cameras) + int(self.use_proprio or self.use_state)
        self.merge = nn.Linear(sensory * R, R) if m.tokens == "concat" else None
        obs_tokens = 1 if self.merge is not None else sensory
        self.tokens_per_step = obs_tokens + 1
        self.n_prompt = int(self.use_lang) + (len(self.cameras) if self.goal else 0)  # [lang] [goal views]
        if m.trunk == "gpt":
            need = self.n_prompt + self.history * self.tokens_per_step
            block = m.block_size or need
            if block < need:
                raise ValueError(f"model.block_size={block} is smaller than the {need} tokens this config needs")
            self.trunk = GPTTrunk(R, m.hidden_dim, m.n_layer, m.n_head, m.dropout, block)
        else:
            self.trunk = MLPTrunk(R, m.hidden_dim, self.n_prompt, obs_tokens, self.history, m.dropout)
        if m.head not in HEADS:
            raise ValueError(f"unknown model.head {m.head!r}; choose one of {sorted(HEADS)}")
        self.head = HEADS[m.head](m.hidden_dim, spec.action_dim, d.chunk, m)
        modes = {"actions": d.action_norm, "proprio": d.lowdim_norm, "state": d.lowdim_norm}
        self.normalizer = Normalizer(stats, modes)
        self.register_buffer("instr_emb", torch.zeros(len(spec.instructions), TEXT_DIM))
        init_weights(self)  # every initialization rule, as the reference applies them: baku.models.init

    # ------------------------------------------------------------------------------------------
    def encode_images(self, images: torch.Tensor, cond: torch.Tensor | None) -> torch.Tensor:
        """uint8 [B, T, V, H, W, 3] (+ condition [B, R]) -> [B, T, V, R]. Scaled to [0, 1] here, for
        observations and goal images alike (the reference feeds goal images 0-255 at evaluation)."""
        B, T = images.shape[:2]
        # uint8 NHWC -> float NCHW with channels-last strides: the permute is free.
        x = images.permute(0, 1, 2, 5, 3, 4).float().div_(255.0)
        # A shared encoder takes all views in one batch (GroupNorm is per image, so this is exact, and
        # one large call runs faster than V smaller ones); separate encoders take one view each.
        groups = ([(self.encoders[0], slice(None))] if len(self.encoders) == 1 else
                  [(enc, slice(v, v + 1)) for v, enc in enumerate(self.encoders)])
        feats = []
        for enc, views in groups:
            xv = x[:, :, views]
            nv = xv.shape[2]
            xv = rearrange(xv, "b t v c h w -> (b t v) c h w")
            if self.cfg.train.channels_last:
                xv = xv.contiguous(memory_format=torch.channels_last)
            cv = None if cond is None else cond.repeat_interleave(T * nv, dim=0)
            feats.append(rearrange(enc(xv, cv), "(b t v) r -> b t v r", b=B, t=T))
        return feats[0] if len(feats) == 1 else torch.cat(feats, dim=2)

    def features(self, images: torch.Tensor | None, lowdim: torch.Tensor | None, lang: torch.Tensor | None,
                 goal_images: torch.Tensor | None = None) -> torch.Tensor:
        """images uint8 [B, T, V, H, W, 3]; lowdim (normalized proprio or state) [B, T, P];
        lang [B, 384]; goal_images uint8 [B, V, H, W, 3] -> action-token features [B, T, hidden]."""
        ref = images if images is not None else lowdim
        B, T = ref.shape[:2]
        cond = self.lang_proj(lang) if self.use_lang else None  # [B, R]
        step_tokens = []
        if self.cameras:
            step_tokens.append(self.encode_images(images, cond))  # [B, T, V, R]
        if self.proprio_proj is not None:
            step_tokens.append(self.proprio_proj(lowdim).unsqueeze(2))
        if self.state_proj is not None:
            step_tokens.append(self.state_proj(lowdim).unsqueeze(2))
        obs = torch.cat(step_tokens, dim=2)  # [B, T, K, R]
        if self.merge is not None:
            obs = self.merge(obs.flatten(2)).unsqueeze(2)
        parts = [] if cond is None else [cond.unsqueeze(1).to(obs.dtype)]  # [B, 1, R]
        if self.goal:
            if goal_images is None:
                raise ValueError(f"model.prompt={self.cfg.model.prompt} needs goal images")
            parts.append(self.encode_images(goal_images.unsqueeze(1), cond)[:, 0].to(obs.dtype))  # [B, V, R]
        prompt = torch.cat(parts, dim=1) if parts else None  # [B, n_prompt, R]
        if isinstance(self.trunk, MLPTrunk):
            return self.trunk(prompt, obs)
        act = self.action_token.to(obs.dtype).expand(B, T, 1, -1)
        seq = rearrange(torch.cat([obs, act], dim=2), "b t k r -> b (t k) r")
        if prompt is not None:
            seq = torch.cat([prompt, seq], dim=1)
        out = self.trunk(seq)[:, self.n_prompt:]
        return out[:, self.tokens_per_step - 1::self.tokens_per_step]  # the ACT positions, [B, T, hidden]

    def _inputs(self, batch: dict[str, torch.Tensor]):
        lowdim, lang = lowdim_and_lang(self, batch)
        return batch.get("images") if self.cameras else None, lowdim, lang, batch.get("goal_images")

    def loss(self, batch: dict[str, torch.Tensor]) -> dict[str, torch.Tensor]:
        """batch: images/proprio/state [B, T, ...], actions [B, T, q, A] raw, action_mask [B, T, q]."""
        feat = self.features(*self._inputs(batch))
        target = rearrange(self.normalizer.normalize("actions", batch["actions"]), "b t q a -> b t (q a)")
        mask = batch["action_mask"]
        if self.cfg.model.history_loss == "last" and mask.shape[1] > 1:
            mask = mask.clone()
            mask[:, :-1] = False
        return self.head.loss(feat, target.float(), mask)

    @torch.no_grad()
    def predict(self, batch: dict[str, torch.Tensor]) -> torch.Tensor:
        """Unnormalized action chunks for the last history step: [B, q, A]."""
        feat = self.features(*self._inputs(batch))[:, -1:]
        chunk = self.head.predict(feat).float()[:, 0]
        return self.normalizer.unnormalize("actions", rearrange(chunk, "b (q a) -> b q a", q=self.chunk))

    def prefit_stage(self) -> nn.Module:
        return self.head  # every head has the stage's interface; most have nothing to fit (needs_fit() False)

    def param_counts(self) -> dict[str, int]:
        return param_counts(self)


def param_counts(model: BakuModel) -> dict[str, int]:
    """Parameters per module (trainable and frozen), as reported in README and tested."""
    n = lambda mod: sum(p.numel() for p in mod.parameters()) if mod is not None else 0  # noqa: E731
    counts = {
        "vision": n(model.encoders), "token_merge": n(model.merge), "language": n(model.lang_proj),
        "proprio": n(model.proprio_proj), "state": n(model.state_proj),
        "action_token": model.action_token.numel() if model.action_token is not None else 0,  # gpt trunk only
        "trunk": n(model.trunk), "head": n(model.head),
    }
    counts["total"] = sum(counts.values())
    return counts
