"""BeT offsets: trained for the TRUE bin, applied to the PREDICTED bin (the reference mixes these up)."""

from __future__ import annotations

import torch

from baku.config import ModelConfig
from baku.models.heads import HEADS

A, Q, D, K = 2, 2, 8, 4


def head(inference: str = "argmax"):
    torch.manual_seed(0)
    cfg = ModelConfig(head_hidden=16)
    cfg.bet_bins, cfg.bet_inference = K, inference
    h = HEADS["bet"](D, A, Q, cfg)
    h.centers.copy_(torch.tensor([[-0.9] * 4, [-0.3] * 4, [0.3] * 4, [0.9] * 4]))
    h.fitted.fill_(1)
    with torch.no_grad():  # the classifier is sure of bin 0
        h.bin_head.weight.zero_()
        h.bin_head.bias.copy_(torch.tensor([10.0, 0.0, 0.0, 0.0]))
    return h


def test_offset_gradient_only_reaches_the_true_bin():
    h = head()
    feat = torch.randn(6, 1, D)
    target = torch.full((6, 1, Q * A), 0.85)  # nearest center: bin 3, while the classifier predicts bin 0
    assert (h.true_bin(target, torch.ones(6, 1, Q, dtype=torch.bool)) == 3).all()
    h.loss(feat, target, torch.ones(6, 1, Q, dtype=torch.bool))["loss"].backward()
    grad = h.offset_head.weight.grad.reshape(K, Q * A, -1).abs().sum((1, 2))
    assert grad[3] > 0 and (grad[:3] == 0).all(), f"offset grads per bin {grad.tolist()}"


def test_inference_adds_the_predicted_bins_offset_to_its_center():
    h = head("argmax")
    feat = torch.randn(3, 1, D)
    logits, offsets = h.forward_parts(feat)
    assert (logits.argmax(-1) == 0).all()
    torch.testing.assert_close(h.predict(feat), h.centers[0] + offsets[:, :, 0])
