"""The ACT / DETR-VAE core of MT-ACT (Zhao et al. 2023; the authors vendor it as ``agent/networks/utils/act``).

- ``TransformerEncoder`` / ``DecoderLayer``: DETR's post-norm layers, where positions are added to the
  queries and keys of every attention (not to the values), ReLU feed-forward.
- ``CVAEEncoder``: [CLS, proprio, a_1 .. a_q] (+ a fixed sinusoid table) -> mu, logvar of the style latent z;
  chunk steps past the episode end are masked out of its attention.
- ``DETRVAE``: z (sampled in training, 0 at inference) and the other extra tokens ([z, proprio, task]) in front
  of the observation tokens, a transformer encoder over them, and q learned queries decoded against it
  into a chunk of q actions.
"""

from __future__ import annotations

import math

import torch
import torch.nn as nn
import torch.nn.functional as F


def sinusoid_table(n: int, width: int) -> torch.Tensor:
    """[n, width]: the transformer's fixed sin/cos position table (ACT's get_sinusoid_encoding_table)."""
    pos = torch.arange(n, dtype=torch.float64)[:, None]
    i = torch.arange(width, dtype=torch.float64)[None]
    angle = pos / torch.pow(10000.0, 2 * (i // 2) / width)
    return torch.where(i % 2 == 0, torch.sin(angle), torch.cos(angle)).float()


def sine_positions_2d(h: int, w: int, width: int, device=None) -> torch.Tensor:
    """[h * w, width]: DETR's PositionEmbeddingSine (normalize=True, scale 2 pi, temperature 10000);
    the first width/2 channels encode the row, the last width/2 the column."""
    half = width // 2
    y = torch.arange(1, h + 1, dtype=torch.float32, device=device) / (h + 1e-6) * 2 * math.pi
    x = torch.arange(1, w + 1, dtype=torch.float32, device=device) / (w + 1e-6) * 2 * math.pi
    dim_t = 10000.0 ** (2 * (torch.arange(half, device=device) // 2) / half)

    def enc(v):  # [n] -> [n, half]: sin on even channels, cos on odd ones
        a = v[:, None] / dim_t
        return torch.stack([a[:, 0::2].sin(), a[:, 1::2].cos()], dim=2).flatten(1)

    py, px = enc(y), enc(x)
    return torch.cat([py[:, None].expand(h, w, half), px[None].expand(h, w, half)], dim=2).reshape(h * w, width)


def kl_divergence(mu: torch.Tensor, logvar: torch.Tensor) -> torch.Tensor:
    """KL(N(mu, exp(logvar)) || N(0, 1)) summed over the latent: [B, Z] -> [B] (0 when posterior = prior)."""
    return -0.5 * (1 + logvar - mu.pow(2) - logvar.exp()).sum(-1)


class EncoderLayer(nn.Module):
    def __init__(self, width: int, heads: int, ffn: int, dropout: float):
        super().__init__()
        self.self_attn = nn.MultiheadAttention(width, heads, dropout=dropout, batch_first=True)
        self.linear1, self.linear2 = nn.Linear(width, ffn), nn.Linear(ffn, width)
        self.norm1, self.norm2 = nn.LayerNorm(width), nn.LayerNorm(width)
        self.drop, self.drop1, self.drop2 = nn.Dropout(dropout), nn.Dropout(dropout), nn.Dropout(dropout)

    def forward(self, x, pos, pad=None):
        """x [B, N, D], pos [B or 1, N, D], pad bool [B, N] (True = ignore) -> [B, N, D]."""
        q = x + pos
        x = self.norm1(x + self.drop1(self.self_attn(q, q, x, key_padding_mask=pad, need_weights=False)[0]))
        return self.norm2(x + self.drop2(self.linear2(self.drop(F.relu(self.linear1(x))))))


class TransformerEncoder(nn.Module):
    def __init__(self, width: int, heads: int, ffn: int, dropout: float, layers: int):
        super().__init__()
        self.layers = nn.ModuleList([EncoderLayer(width, heads, ffn, dropout) for _ in range(layers)])

    def forward(self, x, pos, pad=None):
        for layer in self.layers:
            x = layer(x, pos, pad)
        return x


class DecoderLayer(nn.Module):
    def __init__(self, width: int, heads: int, ffn: int, dropout: float):
        super().__init__()
        self.self_attn = nn.MultiheadAttention(width, heads, dropout=dropout, batch_first=True)
        self.cross_attn = nn.MultiheadAttention(width, heads, dropout=dropout, batch_first=True)
        self.linear1, self.linear2 = nn.Linear(width, ffn), nn.Linear(ffn, width)
        self.norm1, self.norm2, self.norm3 = nn.LayerNorm(width), nn.LayerNorm(width), nn.LayerNorm(width)
        self.drop, self.drop1 = nn.Dropout(dropout), nn.Dropout(dropout)
        self.drop2, self.drop3 = nn.Dropout(dropout), nn.Dropout(dropout)

    def forward(self, tgt, memory, pos, query_pos):
        q = tgt + query_pos
        tgt = self.norm1(tgt + self.drop1(self.self_attn(q, q, tgt, need_weights=False)[0]))
        a = self.cross_attn(tgt + query_pos, memory + pos, memory, need_weights=False)[0]
        tgt = self.norm2(tgt + self.drop2(a))
        return self.norm3(tgt + self.drop3(self.linear2(self.drop(F.relu(self.linear1(tgt))))))


class DETRVAE(nn.Module):
    """The CVAE transformer. ``lowdim`` = proprio / state width P (0 = none), ``n_extra`` = extra tokens in
    front of the observation tokens ([z] + [lowdim] + [task])."""

    def __init__(self, width: int, heads: int, enc_layers: int, dec_layers: int, ffn: int, dropout: float,
                 latent: int, chunk: int, action_dim: int, lowdim: int, n_extra: int):
        super().__init__()
        self.latent, self.lowdim = latent, lowdim
        # CVAE encoder (its own 4-layer stack, as ACT's build_encoder)
        self.cvae = TransformerEncoder(width, heads, ffn, dropout, enc_layers)
        self.cls_embed = nn.Parameter(torch.zeros(1, 1, width))
        self.encoder_action_proj = nn.Linear(action_dim, width)
        self.encoder_joint_proj = nn.Linear(lowdim, width) if lowdim else None
        self.latent_proj = nn.Linear(width, 2 * latent)
        self.register_buffer("pos_table", sinusoid_table(1 + int(lowdim > 0) + chunk, width)[None], persistent=False)
        # observation transformer
        self.encoder = TransformerEncoder(width, heads, ffn, dropout, enc_layers)
        self.decoder = nn.ModuleList([DecoderLayer(width, heads, ffn, dropout) for _ in range(dec_layers)])
        self.decoder_norm = nn.LayerNorm(width)
        self.latent_out_proj = nn.Linear(latent, width)
        self.extra_pos = nn.Parameter(torch.zeros(1, n_extra, width))  # ACT's additional_pos_embed
        self.query_embed = nn.Parameter(torch.zeros(1, chunk, width))
        self.action_head = nn.Linear(width, action_dim)
        for p in (self.cls_embed, self.extra_pos, self.query_embed):  # nn.Embedding's N(0, 1), as ACT
            nn.init.normal_(p)

    def posterior(self, lowdim_tok: torch.Tensor | None, actions: torch.Tensor, pad: torch.Tensor):
        """lowdim_tok [B, D] | None, actions [B, q, A] normalized, pad bool [B, q] -> mu, logvar [B, Z]."""
        B = actions.shape[0]
        parts = [self.cls_embed.expand(B, -1, -1).to(actions.dtype)]
        if lowdim_tok is not None:
            parts.append(lowdim_tok.unsqueeze(1))
        n_front = len(parts)
        parts.append(self.encoder_action_proj(actions))
        x = torch.cat([p.to(parts[-1].dtype) for p in parts], dim=1)
        mask = torch.cat([torch.zeros(B, n_front, dtype=torch.bool, device=pad.device), pad], dim=1)
        h = self.cvae(x, self.pos_table.to(x.dtype), mask)[:, 0]
        mu, logvar = self.latent_proj(h).float().chunk(2, dim=-1)
        return mu, logvar

    def forward(self, obs_tokens: torch.Tensor, obs_pos: torch.Tensor, extra: list[torch.Tensor],
                z: torch.Tensor) -> torch.Tensor:
        """obs_tokens [B, N, D] (may be N = 0), obs_pos [1, N, D], extra: [B, D] tokens after z, z [B, Z]
        -> action chunk [B, q, A] (normalized)."""
        B = z.shape[0]
        front = torch.stack([self.latent_out_proj(z.to(self.latent_out_proj.weight.dtype))] + extra, dim=1)
        src = torch.cat([front.to(obs_tokens.dtype), obs_tokens], dim=1)
        pos = torch.cat([self.extra_pos.expand(B, -1, -1), obs_pos.expand(B, -1, -1)], dim=1).to(src.dtype)
        memory = self.encoder(src, pos)
        qpos = self.query_embed.expand(B, -1, -1).to(src.dtype)
        tgt = torch.zeros_like(qpos)
        for layer in self.decoder:
            tgt = layer(tgt, memory, pos, qpos)
        return self.action_head(self.decoder_norm(tgt))
