"""MT-ACT as the paper's baseline (the authors' ``agent/mtact.py`` over a vendored ACT), in baku's framework.

Encoder tokens::

    [z] [proprio | state] [task] + image tokens (every view's ResNet-18 layer4 map, views side by side)

z is the CVAE style latent: in training, the posterior of a CVAE encoder over [CLS, proprio, action chunk]
(sampled with the reparametrization trick), at inference 0. A 4-layer transformer encoder (width 512, 8 heads,
feed-forward 3200) reads the tokens; one decoder layer turns q learned queries into the action chunk.
Loss: L1 on the normalized chunk (chunk steps past the episode end masked out) + 10 KL(posterior || N(0, 1)).
The backbone trains at ``model.mtact_backbone_lr`` (1e-4), everything else at ``train.lr`` (1e-5 in the
``mtact-<suite>`` presets), as the authors. At inference baku's temporal ensembling (``policy.ensemble``) runs
over the predicted chunks.

Differences from the authors' code, on purpose (README, docs/baselines.md): images are divided by 255 once
(theirs twice in training, once at evaluation); the task conditions the state-only (DMC) model too; padded
chunk steps are masked from the loss and the CVAE encoder; the backbone is ResNet-18 trained from scratch
with GroupNorm (no ImageNet weights can be fetched here; theirs is ImageNet-pretrained with frozen
BatchNorm); without proprioception no zero proprio token is fed; checkpoints are safetensors.
"""

from __future__ import annotations

import torch
import torch.nn as nn

from baku.config import Config
from baku.models.baseline import BaselineModel, images_to_float
from baku.models.detr_vae import DETRVAE, kl_divergence, sine_positions_2d
from baku.models.fused_layers import norm_pool_relu
from baku.models.heads.base import global_mean, masked_mean
from baku.models.init import orthogonal_linears
from baku.models.mlp import mlp
from baku.models.resnet_film import BasicBlock, _gn
from baku.models.text import TEXT_DIM

IMAGENET_MEAN = (0.485, 0.456, 0.406)
MIN_IMAGE = 32  # px: the backbone's total stride
IMAGENET_STD = (0.229, 0.224, 0.225)


class ResNet18(nn.Module):
    """ResNet-18 without pooling and classifier, GroupNorm(8) for BatchNorm: [N, 3, H, W] -> [N, 512, H/32, W/32]."""

    num_channels = 512

    def __init__(self):
        super().__init__()
        self.stem = nn.Sequential(nn.Conv2d(3, 64, 7, 2, 3, bias=False), _gn(64))
        spec = [(64, 64, 1), (64, 64, 1), (64, 128, 2), (128, 128, 1), (128, 256, 2), (256, 256, 1),
                (256, 512, 2), (512, 512, 1)]
        self.blocks = nn.ModuleList([BasicBlock(i, o, s) for i, o, s in spec])
        for m in self.modules():  # torchvision's ResNet rule
            if isinstance(m, nn.Conv2d):
                nn.init.kaiming_normal_(m.weight, mode="fan_out", nonlinearity="relu")

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        x = norm_pool_relu(self.stem[0](x), self.stem[1])  # conv -> GN -> max-pool -> ReLU (= GN, ReLU, pool)
        for block in self.blocks:
            x = block(x)
        return x


class MTACTModel(BaselineModel):
    arch = "mtact"

    def __init__(self, cfg: Config, spec, stats: dict):
        super().__init__(cfg, spec, stats)
        m = cfg.model
        D = m.hidden_dim
        if self.cameras and 0 < spec.image_size < MIN_IMAGE:
            raise ValueError(f"model.image_size={spec.image_size}: MT-ACT's ResNet-18 downsamples by 32; use images of "
                             f"{MIN_IMAGE} px or more (re-import with --image-size {MIN_IMAGE}): smaller ones leave its "
                             f"last stage a 1x1 map on a 1x1 input, where CPU bf16 training hit NaN gradients")
        if self.cameras:
            self.backbone = ResNet18()
            self.input_proj = nn.Conv2d(ResNet18.num_channels, D, 1)
            self.register_buffer("img_mean", torch.tensor(IMAGENET_MEAN).view(1, 3, 1, 1), persistent=False)
            self.register_buffer("img_std", torch.tensor(IMAGENET_STD).view(1, 3, 1, 1), persistent=False)
        self.lang_proj = mlp([TEXT_DIM, D, D]) if self.use_lang else None
        self.lowdim_proj = nn.Linear(self.lowdim_dim, D) if self.lowdim_dim else None  # input_proj_robot_state
        n_extra = 1 + int(self.lowdim_proj is not None) + int(self.use_lang)
        self.detr = DETRVAE(D, m.n_head, m.n_layer, m.mtact_dec_layers, m.mtact_ffn, m.dropout, m.mtact_latent,
                            self.chunk, spec.action_dim, self.lowdim_dim, n_extra)
        # The authors' Transformer._reset_parameters: Xavier on the observation transformer's matrices.
        for p in list(self.detr.encoder.parameters()) + list(self.detr.decoder.parameters()):
            if p.dim() > 1:
                nn.init.xavier_uniform_(p)
        orthogonal_linears(self.lang_proj)  # utils.weight_init on the language projector

    def param_groups(self) -> list[dict]:
        """The authors' two learning rates: the backbone at model.mtact_backbone_lr, the rest at train.lr."""
        back = list(self.backbone.parameters()) if self.cameras else []
        ids = {id(p) for p in back}
        rest = [p for p in self.parameters() if id(p) not in ids]
        groups = [{"params": rest}]
        if back:
            groups.append({"params": back, "lr": self.cfg.model.mtact_backbone_lr})
        return groups

    def image_tokens(self, images: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """uint8 [B, V, H, W, 3] -> tokens [B, V*h*w, D] and sine positions [1, V*h*w, D]; the views are
        placed side by side along the width, each with its own (equal) positions, as ACT."""
        B, V = images.shape[:2]
        x = (images_to_float(images) - self.img_mean) / self.img_std  # /255 once, then ImageNet normalization
        if self.cfg.train.channels_last:
            x = x.contiguous(memory_format=torch.channels_last)
        f = self.input_proj(self.backbone(x))  # [(B V), D, h, w]
        _, D, h, w = f.shape
        tokens = f.view(B, V, D, h, w).permute(0, 3, 1, 4, 2).reshape(B, h * V * w, D)  # row-major over [h, V*w]
        pos = sine_positions_2d(h, w, D, device=f.device).view(h, 1, w, D).expand(h, V, w, D).reshape(1, -1, D)
        return tokens, pos

    def _encode(self, batch: dict[str, torch.Tensor]):
        images, lowdim, lang = self.inputs(batch)
        low = None if self.lowdim_proj is None else self.lowdim_proj(lowdim[:, -1])  # [B, D]
        extra = ([] if low is None else [low]) + ([self.lang_proj(lang)] if self.use_lang else [])
        B = (images if images is not None else lowdim).shape[0]
        if self.cameras:
            tokens, pos = self.image_tokens(images[:, -1])
        else:
            D = self.detr.action_head.in_features
            tokens = extra[0].new_zeros(B, 0, D)
            pos = tokens.new_zeros(1, 0, D)
        return tokens, pos, extra, lowdim, B

    def loss(self, batch: dict[str, torch.Tensor]) -> dict[str, torch.Tensor]:
        """L1 on the real chunk steps + kl_weight * KL; actions [B, 1, q, A], action_mask [B, 1, q]."""
        tokens, pos, extra, lowdim, B = self._encode(batch)
        target = self.normalizer.normalize("actions", batch["actions"][:, -1]).float()  # [B, q, A]
        mask = batch["action_mask"][:, -1]  # [B, q]
        # The CVAE encoder has its own proprio projection (encoder_joint_proj), as ACT.
        joint = None if self.detr.encoder_joint_proj is None else self.detr.encoder_joint_proj(lowdim[:, -1])
        mu, logvar = self.detr.posterior(joint, target, ~mask)
        z = mu + (0.5 * logvar).exp() * self.draw_eps(mu)  # the reparametrization trick
        pred = self.detr(tokens, pos, extra, z).float()  # [B, q, A]
        l1 = masked_mean((pred - target).abs().flatten(1), mask, self.spec.action_dim)
        kl = global_mean(kl_divergence(mu, logvar).sum(), torch.tensor(float(B), device=mu.device))
        loss = l1 + self.cfg.model.mtact_kl_weight * kl
        return {"loss": loss, "l1": l1.detach(), "kl": kl.detach()}

    def draw_eps(self, mu: torch.Tensor) -> torch.Tensor:
        """N(0, 1) noise of the latent's shape (a method, so tests can fix it)."""
        return torch.randn_like(mu)

    @torch.no_grad()
    def predict(self, batch: dict[str, torch.Tensor]) -> torch.Tensor:
        """Unnormalized action chunks (z = 0): [B, q, A]."""
        tokens, pos, extra, _, B = self._encode(batch)
        z = torch.zeros(B, self.cfg.model.mtact_latent, device=self.instr_emb.device)
        pred = self.detr(tokens, pos, extra, z).float()
        return self.normalizer.unnormalize("actions", pred)
