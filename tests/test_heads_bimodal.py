"""The bimodal toy problem: one observation, two equally likely actions far apart (+0.8 / -0.8).

Only the head is trained, on a fixed random feature vector. A multimodal head must put a
fair share of its samples near each mode; the MLP head regresses to their mean (about 0),
an action no demonstrator took. ``both_modes`` is the check, and it is shown to reject the
MLP's collapsed output, so a head that collapses fails here.
"""

from __future__ import annotations

import numpy as np
import pytest
import torch

from baku.config import ModelConfig
from baku.models.heads import HEADS

A, Q, D, MODE = 2, 2, 16, 0.8


def head_cfg(**extra) -> ModelConfig:
    cfg = ModelConfig(head_hidden=64, head_layers=2)
    for k, v in extra.items():
        setattr(cfg, k, v)  # head options not (yet) in ModelConfig are read with getattr
    return cfg


def toy_chunks(n: int, gen: torch.Generator) -> torch.Tensor:
    """[n, q*A] chunks: half +0.8, half -0.8 (every element), with a little noise."""
    sign = torch.where(torch.rand(n, 1, generator=gen) < 0.5, -1.0, 1.0)
    return (sign * MODE + 0.02 * torch.randn(n, Q * A, generator=gen)).clamp(-1, 1)


def train_head(name: str, steps: int, lr: float = 2e-3, **extra):
    torch.manual_seed(0)
    gen = torch.Generator().manual_seed(0)
    head = HEADS[name](D, A, Q, head_cfg(**extra))
    feat = torch.randn(1, 1, D, generator=gen)
    if head.needs_fit():
        fit = toy_chunks(2000, gen).numpy()
        head.fit(fit, np.ones((len(fit), Q), bool), log=lambda s: None)
    opt = torch.optim.Adam([p for p in head.parameters() if p.requires_grad], lr=lr)
    B = 256
    for _ in range(steps):
        target = toy_chunks(B, gen).unsqueeze(1)
        out = head.loss(feat.expand(B, 1, D), target, torch.ones(B, 1, Q, dtype=torch.bool))
        opt.zero_grad()
        out["loss"].backward()
        opt.step()
    head.eval()
    return head, feat


def samples(head, feat, n: int = 400, **kw) -> np.ndarray:
    torch.manual_seed(1)
    with torch.no_grad():
        out = head.predict(feat.expand(n, 1, D), **kw)
    return out[:, 0].numpy()  # [n, q*A]


def mode_shares(x: np.ndarray) -> tuple[float, float]:
    """Fraction of sampled chunks whose every element is within 0.3 of +0.8, and of -0.8."""
    return float((np.abs(x - MODE) < 0.3).all(1).mean()), float((np.abs(x + MODE) < 0.3).all(1).mean())


def both_modes(x: np.ndarray, share: float = 0.2) -> bool:
    pos, neg = mode_shares(x)
    return pos >= share and neg >= share


CASES = {  # name -> (training steps, head options); sizes tuned to pass with margin in a few seconds each
    "gmm": (300, {"gmm_inference": "sample"}),
    "bet": (300, {"bet_bins": 16}),
    "vqbet": (300, {"vqbet_vqvae_steps": 300, "vqbet_vqvae_batch": 256}),
    "diffusion": (400, {"diffusion_dropout": 0.0}),
}


@pytest.mark.parametrize("name", sorted(CASES))
def test_multimodal_head_produces_both_modes(name):
    steps, extra = CASES[name]
    head, feat = train_head(name, steps, **extra)
    x = samples(head, feat)
    pos, neg = mode_shares(x)
    assert both_modes(x), f"{name}: {pos:.0%} of samples near +0.8, {neg:.0%} near -0.8 (collapsed)"
    assert pos + neg > 0.8, f"{name}: only {pos + neg:.0%} of samples near a mode"


def test_mlp_head_predicts_the_mean_and_fails_the_check():
    head, feat = train_head("mlp", 300)
    x = samples(head, feat)
    assert np.abs(x).max() < 0.2, f"MLP should regress to the mean of the modes, got |x| up to {np.abs(x).max():.2f}"
    assert not both_modes(x)  # the check rejects a collapsed head


def test_gmm_inference_choices():
    head, feat = train_head("gmm", 300, gmm_inference="mode")
    mode = samples(head, feat)
    pos, neg = mode_shares(mode)
    assert pos == 1.0 or neg == 1.0, "most-likely-mode inference must return one demonstrated mode"
    mean = samples(head, feat, inference="mean")
    assert np.abs(mean).max() < 0.3, "the mixture mean averages the modes away (the reference's inference)"
