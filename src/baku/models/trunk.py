"""Observation trunks: a causal GPT (nanoGPT/minGPT style) over the token sequence, and an MLP.

Pre-LayerNorm blocks, tanh-GELU MLP (4x), learned absolute positions, dropout on
embeddings/attention/residuals, attention through ``scaled_dot_product_attention``.
8 layers x 4 heads x 256 wide with a 65-entry position table is the reference's
6,532,096 parameters; here the table is sized from the config (``block_size=0``).
Initialization is not done here: ``BakuModel`` applies the reference's rules (``baku.models.init``:
orthogonal Linear layers, positions N(0, 0.02) instead of ``nn.Embedding``'s N(0, 1)).
"""

from __future__ import annotations

import torch
import torch.nn as nn
import torch.nn.functional as F


class SelfAttention(nn.Module):
    def __init__(self, width: int, heads: int, dropout: float):
        super().__init__()
        self.c_attn = nn.Linear(width, 3 * width)
        self.c_proj = nn.Linear(width, width)
        self.heads, self.p = heads, dropout
        self.resid_drop = nn.Dropout(dropout)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        b, n, c = x.shape
        q, k, v = self.c_attn(x).view(b, n, 3, self.heads, c // self.heads).permute(2, 0, 3, 1, 4)
        y = F.scaled_dot_product_attention(q, k, v, is_causal=True, dropout_p=self.p if self.training else 0.0)
        return self.resid_drop(self.c_proj(y.transpose(1, 2).reshape(b, n, c)))


class Block(nn.Module):
    def __init__(self, width: int, heads: int, dropout: float):
        super().__init__()
        self.ln_1 = nn.LayerNorm(width)
        self.attn = SelfAttention(width, heads, dropout)
        self.ln_2 = nn.LayerNorm(width)
        self.mlp = nn.Sequential(nn.Linear(width, 4 * width), nn.GELU(approximate="tanh"),
                                 nn.Linear(4 * width, width), nn.Dropout(dropout))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        x = x + self.attn(self.ln_1(x))
        return x + self.mlp(self.ln_2(x))


class GPTTrunk(nn.Module):
    """[B, N, in_dim] tokens -> [B, N, width] causal features."""

    def __init__(self, in_dim: int, width: int, layers: int, heads: int, dropout: float, block_size: int):
        super().__init__()
        self.block_size = block_size
        self.wte = nn.Linear(in_dim, width)
        self.wpe = nn.Embedding(block_size, width)
        self.drop = nn.Dropout(dropout)
        self.blocks = nn.ModuleList([Block(width, heads, dropout) for _ in range(layers)])
        self.ln_f = nn.LayerNorm(width)
        self.lm_head = nn.Linear(width, width, bias=False)

    def forward(self, tokens: torch.Tensor) -> torch.Tensor:
        n = tokens.shape[1]
        if n > self.block_size:
            raise ValueError(f"sequence of {n} tokens exceeds the trunk's block size {self.block_size}")
        pos = self.wpe(torch.arange(n, device=tokens.device))
        x = self.drop(self.wte(tokens) + pos)
        for block in self.blocks:
            x = block(x)
        return self.lm_head(self.ln_f(x))



class MLPTrunk(nn.Module):
    """The paper's MLP-trunk ablation: a step's feature is an MLP of every token up to that step, concatenated.

    prompt [B, P, in_dim] (or None), steps [B, T, K, in_dim] (sensory tokens, no action token)
    -> [B, T, width]. Steps after t are zeroed for the feature of step t, so it stays causal
    like the GPT trunk and the multi-step loss means the same thing.
    """

    def __init__(self, in_dim: int, width: int, n_prompt: int, tokens_per_step: int, history: int,
                 dropout: float = 0.0):
        super().__init__()
        self.net = nn.Sequential(nn.Linear((n_prompt + history * tokens_per_step) * in_dim, width), nn.ReLU(),
                                 nn.Dropout(dropout), nn.Linear(width, width), nn.ReLU())

    def forward(self, prompt: torch.Tensor | None, steps: torch.Tensor) -> torch.Tensor:
        B, T = steps.shape[:2]
        causal = torch.tril(torch.ones(T, T, dtype=steps.dtype, device=steps.device))  # [query, step]
        x = (steps.unsqueeze(1) * causal[None, :, :, None, None]).reshape(B, T, -1)
        if prompt is not None:
            x = torch.cat([prompt.reshape(B, 1, -1).expand(B, T, -1), x], dim=-1)
        return self.net(x)
