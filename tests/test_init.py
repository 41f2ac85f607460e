"""Initialization: each parameter group after construction follows the reference's rule (baku.models.init).

The rules (the authors' code, siddhanthaldar/BAKU): GPT position table N(0, 0.02) (nanoGPT); every
Linear of the trunk, head, language and proprio projectors orthogonal with zero bias (utils.weight_init);
the image encoder's ResNet convolutions torchvision's kaiming-normal(fan_out); its FiLM generators,
spatial-softmax conv and projection, and the state projector, PyTorch's defaults; action token N(0, 1).
"""

from __future__ import annotations

import math

import pytest
import torch
import torch.nn as nn

from baku.config import apply_overrides, preset
from baku.models.baku import BakuModel, ModelSpec


def _stats(A, P=0, S=0):
    s = {"actions": {k: [0.0] * A for k in ("min", "mean")} | {k: [1.0] * A for k in ("max", "std")}}
    for key, n in (("proprio", P), ("state", S)):
        if n:
            s[key] = {k: [0.0] * n for k in ("min", "mean")} | {k: [1.0] * n for k in ("max", "std")}
    return s


@pytest.fixture(scope="module")
def libero():
    torch.manual_seed(0)
    cfg = apply_overrides(preset("libero"), ["model.block_size=65"])
    return BakuModel(cfg, ModelSpec(cameras=["agentview", "eye_in_hand"], action_dim=7, proprio_dim=9),
                     _stats(7, 9))


def assert_orthogonal(w: torch.Tensor, name: str):
    w = w.detach().reshape(w.shape[0], -1)
    g = w @ w.T if w.shape[0] <= w.shape[1] else w.T @ w
    torch.testing.assert_close(g, torch.eye(len(g)), atol=2e-4, rtol=0, msg=f"{name} is not orthogonal")


def assert_torch_default(m: nn.Module, name: str):
    """PyTorch's Linear/Conv2d default: weight and bias uniform in +-1/sqrt(fan_in), std bound/sqrt(3)."""
    fan_in = m.weight[0].numel()
    bound = 1 / math.sqrt(fan_in)
    w = m.weight.detach()
    assert float(w.abs().max()) <= bound + 1e-7, name
    assert abs(float(w.std()) / (bound / math.sqrt(3)) - 1) < 0.1, (name, float(w.std()))
    b = m.bias.detach()
    assert float(b.abs().max()) <= bound + 1e-7 and float(b.abs().max()) > 0.1 * bound, name


def test_position_table_is_nanogpt_normal_002(libero):
    """The old nn.Embedding default gave std 1.03; the reference (nanoGPT _init_weights) uses N(0, 0.02)."""
    wpe = libero.trunk.wpe.weight.detach()
    assert wpe.shape == (65, 256)
    assert 0.015 <= float(wpe.std()) <= 0.025, float(wpe.std())
    assert abs(float(wpe.mean())) < 0.002


def test_trunk_head_and_projectors_are_orthogonal_with_zero_bias(libero):
    groups = {"trunk": libero.trunk, "head": libero.head, "language": libero.lang_proj,
              "proprio": libero.proprio_proj}
    n = 0
    for group, mod in groups.items():
        for name, m in mod.named_modules():
            if isinstance(m, nn.Linear):
                assert_orthogonal(m.weight, f"{group}.{name}")
                assert m.bias is None or float(m.bias.detach().abs().max()) == 0.0, f"{group}.{name}.bias"
                n += 1
    # 8 blocks x 4 Linear + wte + lm_head, 3 in the head, 2 + 2 in the projectors: the scaled nanoGPT
    # c_proj init is overwritten too, as the reference's weight_init does.
    assert n == 8 * 4 + 2 + 3 + 4
    for name, m in libero.trunk.named_modules():
        if isinstance(m, nn.LayerNorm):
            assert torch.equal(m.weight, torch.ones_like(m.weight)) and not m.bias.detach().any(), name


def test_encoder_keeps_torchvision_and_pytorch_defaults(libero):
    enc = libero.encoders[0]
    for name, m in enc.named_modules():
        if isinstance(m, nn.Conv2d) and name.startswith(("stem", "blocks")):
            fan_out = m.out_channels * m.kernel_size[0] * m.kernel_size[1]
            ratio = float(m.weight.detach().std()) / math.sqrt(2 / fan_out)
            assert abs(ratio - 1) < 0.1, (name, ratio)  # kaiming normal, fan_out (torchvision's ResNet)
    for i, film in enumerate(enc.film):  # the reference never applies weight_init to ResnetEncoder
        assert_torch_default(film, f"film.{i}")
    assert_torch_default(enc.pool.conv, "spatial softmax conv")
    assert_torch_default(enc.proj, "encoder projection")
    for name, m in enc.named_modules():
        if isinstance(m, nn.GroupNorm):
            assert torch.equal(m.weight, torch.ones_like(m.weight)) and not m.bias.detach().any(), name


def test_action_token_is_standard_normal(libero):
    tok = libero.action_token.detach()
    assert tok.shape == (1, 1, 1, 512) and 0.85 < float(tok.std()) < 1.15


def test_state_projector_keeps_pytorch_default():
    """The reference's state encoder is a bare MLP(...) that weight_init never reaches."""
    cfg = apply_overrides(preset("dmc"), [])
    spec = ModelSpec(cameras=[], action_dim=6, state_dim=24, instructions=["walk"])
    m = BakuModel(cfg, spec, _stats(6, S=24))
    assert_torch_default(m.state_proj[0], "state_proj.0")
    assert_torch_default(m.state_proj[2], "state_proj.2")


def test_diffusion_denoiser_follows_transformer_for_diffusion():
    cfg = apply_overrides(preset("tiny"), ["model.head=diffusion", "model.head_hidden=256"])
    m = BakuModel(cfg, ModelSpec(cameras=["a"], action_dim=4, image_size=32, instructions=["x"]), _stats(4))
    net = m.head.net
    for name in ("pos", "mem_pos"):
        p = getattr(net, name).detach()
        assert p.numel() >= 512 and 0.015 <= float(p.std()) <= 0.025, (name, float(p.std()))
    for name, mod in net.named_modules():
        if isinstance(mod, nn.MultiheadAttention):
            w, b = mod.in_proj_weight.detach(), mod.in_proj_bias.detach()
            assert 0.018 <= float(w.std()) <= 0.022 and not b.any(), name
            assert_orthogonal(mod.out_proj.weight, name + ".out_proj")

