"""Every initialization rule of the BAKU network, in one place (what nanoGPT's ``_init_weights`` is for GPT).

The authors' code spreads its rules over four places: torchvision's ResNet constructor, nanoGPT's
``GPT._init_weights``, Diffusion Policy's ``TransformerForDiffusion._init_weights``, and
``utils.weight_init`` (orthogonal Linear weights, zero biases), which it applies with ``.apply`` to the
``Actor`` (action token, trunk and head) and to the language and proprio projectors, but never to the
image encoder or to the state encoder, so those keep PyTorch's per-layer defaults. What survives, per
parameter group (``init_weights`` applies it after the modules are built; modules themselves carry
PyTorch's defaults, so a component built alone is initialized as torch initializes it):

=====================================================  ================================================
group                                                  rule (reference module that sets it)
=====================================================  ================================================
encoder convolutions: stem, blocks, downsample         kaiming normal, fan_out, relu (torchvision ResNet)
encoder GroupNorm                                      weight 1, bias 0 (GroupNorm default)
encoder FiLM generators, spatial-softmax 1x1 conv,     PyTorch default: U(+-1/sqrt(fan_in)) weight and
encoder projection Linear(512, 512)                    bias (lang_proj1-4, _spatial_conv, projection)
language projector, proprio projector                  orthogonal weight, zero bias (weight_init)
state projector (data.obs=state)                       PyTorch default (``self.encoder = MLP(...)``)
token merge (model.tokens=concat; not in the           orthogonal weight, zero bias, like the
reference)                                             projectors it sits behind
trunk Linear layers (GPT and MLP trunk)                orthogonal weight, zero bias (weight_init
                                                       overwrites nanoGPT's N(0, 0.02) and scaled c_proj)
GPT position table ``wpe``                             N(0, 0.02) (nanoGPT; weight_init skips Embedding)
LayerNorm (trunk, diffusion denoiser)                  weight 1, bias 0
action token                                           N(0, 1) (``torch.randn``)
head Linear layers (incl. attention out_proj and the   orthogonal weight, zero bias (weight_init on the
VQ-VAE encoder/decoder)                                Actor reaches the head)
diffusion denoiser: position tables                    N(0, 0.02) (TransformerForDiffusion)
diffusion denoiser: attention in_proj                  N(0, 0.02) weight, zero bias (same)
=====================================================  ================================================

``tests/test_init.py`` measures each group's spread after construction against these rules.
"""

from __future__ import annotations

import torch
import torch.nn as nn


#: Standard deviation of the learned position tables (nanoGPT / GPT-2 and Diffusion Policy).
POS_STD = 0.02


def orthogonal_linears(module: nn.Module | None) -> None:
    """The reference's ``utils.weight_init`` on Linear layers: orthogonal weight, zero bias."""
    if module is None:
        return
    for m in module.modules():
        if isinstance(m, nn.Linear):
            nn.init.orthogonal_(m.weight)
            if m.bias is not None:
                nn.init.zeros_(m.bias)


def torch_default(module: nn.Module | None) -> None:
    """PyTorch's own initialization of every Linear / Conv2d in ``module`` (what the reference leaves alone)."""
    if module is None:
        return
    for m in module.modules():
        if isinstance(m, (nn.Linear, nn.Conv2d)):
            m.reset_parameters()


def layer_norms(module: nn.Module) -> None:
    for m in module.modules():
        if isinstance(m, (nn.LayerNorm, nn.GroupNorm)) and m.weight is not None:
            nn.init.ones_(m.weight)
            nn.init.zeros_(m.bias)


def init_encoder(enc: nn.Module) -> None:
    """FiLMResNet: torchvision's ResNet rule on the ResNet convolutions, PyTorch defaults on the layers the
    reference adds around them (FiLM generators, spatial-softmax conv, projection)."""
    torch_default(enc.film)
    torch_default(enc.pool)
    torch_default(enc.proj)
    for name, m in enc.named_modules():
        if isinstance(m, nn.Conv2d) and name.startswith(("stem", "blocks")):
            nn.init.kaiming_normal_(m.weight, mode="fan_out", nonlinearity="relu")
    layer_norms(enc)


def init_diffusion_denoiser(net: nn.Module) -> None:
    """The diffusion head's denoiser: TransformerForDiffusion's rules for what weight_init does not reach."""
    nn.init.normal_(net.pos, std=POS_STD)
    nn.init.normal_(net.mem_pos, std=POS_STD)
    for m in net.modules():
        if isinstance(m, nn.MultiheadAttention):
            nn.init.normal_(m.in_proj_weight, std=POS_STD)
            nn.init.zeros_(m.in_proj_bias)


def init_weights(model: nn.Module) -> None:
    """Apply every rule of the table above to a ``BakuModel`` (called at the end of its constructor)."""
    for enc in model.encoders:
        init_encoder(enc)
    orthogonal_linears(model.lang_proj)
    orthogonal_linears(model.proprio_proj)
    torch_default(model.state_proj)
    orthogonal_linears(model.merge)
    orthogonal_linears(model.trunk)
    layer_norms(model.trunk)
    wpe = getattr(model.trunk, "wpe", None)
    if wpe is not None:
        nn.init.normal_(wpe.weight, std=POS_STD)
    if model.action_token is not None:
        with torch.no_grad():
            model.action_token.normal_()
    orthogonal_linears(model.head)
    layer_norms(model.head)
    model.head.init_own_weights()  # a head's own rules (the diffusion denoiser: init_diffusion_denoiser)
