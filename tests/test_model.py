"""The BAKU network: the reference's parameter counts, token layout, shapes through every option."""

from __future__ import annotations

import pytest
import torch

from baku.config import apply_overrides, preset
from baku.models.baku import BakuModel, ModelSpec, param_counts


def _stats(A, P=0):
    s = {"actions": {k: [0.0] * A for k in ("min", "mean")} | {k: [1.0] * A for k in ("max", "std")}}
    if P:
        s["proprio"] = {k: [0.0] * P for k in ("min", "mean")} | {k: [1.0] * P for k in ("max", "std")}
    return s


def test_parameter_counts_match_reference():
    """Reference (block_size 65): Meta-World 8,506,984; LIBERO 8,782,470; vision 1,372,736; GPT 6,532,096."""
    mw = BakuModel(apply_overrides(preset("metaworld"), ["model.block_size=65"]),
                   ModelSpec(cameras=["corner"], action_dim=4), _stats(4))
    c = param_counts(mw)
    assert c["vision"] == 1_372_736 and c["trunk"] == 6_532_096 and c["language"] == 459_776
    assert c["head"] == 141_864 and c["total"] == 8_506_984
    lib = BakuModel(apply_overrides(preset("libero"), ["model.block_size=65"]),
                    ModelSpec(cameras=["agentview", "eye_in_hand"], action_dim=7, proprio_dim=9), _stats(7, 9))
    c = param_counts(lib)
    assert c["proprio"] == 267_776 and c["head"] == 149_574 and c["total"] == 8_782_470
    # Derived block size: Meta-World needs 3 tokens [lang, pixels, ACT], not 65.
    derived = BakuModel(preset("metaworld"), ModelSpec(cameras=["corner"], action_dim=4), _stats(4))
    assert derived.trunk.block_size == 3 and param_counts(derived)["total"] == 8_506_984 - 62 * 256
    # The MLP trunk has no use for an action token, so it registers none (an unused parameter stops DDP).
    mlp = BakuModel(apply_overrides(preset("metaworld"), ["model.trunk=mlp"]),
                    ModelSpec(cameras=["corner"], action_dim=4), _stats(4))
    assert mlp.action_token is None and "action_token" not in dict(mlp.named_parameters())
    assert param_counts(mlp)["action_token"] == 0


def test_encoder_width_narrows_every_stage():
    """model.encoder_width=w: stem and layer1 w channels, layer2 2w, the keypoint conv reads 2w; the
    paper's 64 is the default and rebuilds the reference's encoder exactly."""
    from baku.config import ConfigError
    from baku.models.resnet_film import FiLMResNet

    assert preset("metaworld").model.encoder_width == 64
    enc = FiLMResNet(64, 64, width=16)
    assert enc.stem[0].out_channels == 16 and enc.blocks[1].conv2.out_channels == 16
    assert enc.blocks[2].conv1.out_channels == 32 and enc.pool.conv.in_channels == 32
    assert [f.out_features for f in enc.film] == [32, 32, 64, 64]  # (beta, gamma) per block
    assert enc.feature_map(torch.rand(2, 3, 32, 32), torch.randn(2, 64)).shape == (2, 32, 4, 4)
    spec = ModelSpec(cameras=["corner"], action_dim=4)
    wide = param_counts(BakuModel(apply_overrides(preset("metaworld"), ["model.block_size=65"]), spec, _stats(4)))
    narrow = param_counts(BakuModel(apply_overrides(preset("metaworld"), ["model.block_size=65",
                                                                          "model.encoder_width=16"]), spec, _stats(4)))
    assert wide["vision"] == 1_372_736 and narrow["vision"] < wide["vision"] / 3  # FiLM and projection: from 512
    assert narrow["trunk"] == wide["trunk"] and narrow["head"] == wide["head"]

    def block_convs(e):
        return sum(m.weight.numel() for m in e.blocks.modules() if isinstance(m, torch.nn.Conv2d))
    assert block_convs(FiLMResNet(64, 64)) == 16 * block_convs(enc)  # a quarter the width: 1/16 the weights
    for bad in ("12", "0"):
        with pytest.raises(ConfigError, match=f"model.encoder_width={bad} must be a positive multiple of 8"):
            apply_overrides(preset("tiny"), [f"model.encoder_width={bad}"])


@pytest.mark.parametrize("opts", [[], ["data.history=3"], ["model.film=false"], ["model.separate_encoders=true"],
                                  ["model.language=false"], ["data.use_proprio=false"]])
def test_shapes_through_options(opts):
    cfg = apply_overrides(preset("tiny"), opts)
    spec = ModelSpec(cameras=["a", "b"], action_dim=3, proprio_dim=2, image_size=32, instructions=["x", "y"])
    m = BakuModel(cfg, spec, _stats(3, 2))
    B, T, q = 2, cfg.data.history, cfg.data.chunk
    batch = {"images": torch.randint(0, 255, (B, T, 2, 32, 32, 3), dtype=torch.uint8),
             "proprio": torch.randn(B, T, 2), "instruction": torch.tensor([0, 1]),
             "actions": torch.rand(B, T, q, 3) * 2 - 1, "action_mask": torch.ones(B, T, q, dtype=torch.bool)}
    assert m.features(*m._inputs(batch)).shape == (B, T, cfg.model.hidden_dim)
    out = m.loss(batch)
    out["loss"].backward()
    assert torch.isfinite(out["loss"])
    assert m.predict(batch).shape == (B, q, 3)
    n_tok = int(cfg.model.language) + T * (2 + int(cfg.data.use_proprio) + 1)
    assert m.trunk.block_size == n_tok


def test_masked_targets_do_not_change_the_loss():
    cfg = preset("tiny")
    m = BakuModel(cfg, ModelSpec(cameras=["a"], action_dim=2, image_size=32, instructions=["x"]), _stats(2)).eval()
    q = cfg.data.chunk
    mask = torch.ones(1, 1, q, dtype=torch.bool)
    mask[..., -2:] = False
    batch = {"images": torch.zeros(1, 1, 1, 32, 32, 3, dtype=torch.uint8), "instruction": torch.tensor([0]),
             "actions": torch.zeros(1, 1, q, 2), "action_mask": mask}
    a = m.loss(batch)["loss"]
    batch["actions"][..., -2:, :] = 0.9
    assert torch.allclose(a, m.loss(batch)["loss"])
    batch["actions"][..., 0, :] = 0.9
    assert not torch.allclose(a, m.loss(batch)["loss"])


def test_causal_trunk_ignores_future_tokens():
    from baku.models.trunk import GPTTrunk

    g = GPTTrunk(8, 16, 2, 2, 0.0, 6).eval()
    x = torch.randn(1, 6, 8)
    y = x.clone()
    y[:, 4:] += 1
    assert torch.allclose(g(x)[:, :4], g(y)[:, :4], atol=1e-6)
    assert not torch.allclose(g(x)[:, 4:], g(y)[:, 4:])


_HEADS = ["mlp", "gmm", "bet", "vqbet", "diffusion"]
_OPTIONS = [[], ["model.film=false"], ["model.language=false"], ["model.tokens=concat"], ["model.prompt=goal"],
            ["model.prompt=intermediate_goal"], ["model.separate_encoders=true"],
            ["data.history=2", "model.history_loss=last"], ["data.use_proprio=false"], ["data.obs=state"]]
_MATRIX = ([[f"model.trunk={t}", f"model.head={h}"] for t in ("gpt", "mlp") for h in _HEADS]
           + [[f"model.trunk={t}", *o] for t in ("gpt", "mlp") for o in _OPTIONS[1:]])


@pytest.mark.parametrize("opts", _MATRIX, ids=lambda o: ",".join(x.split(".", 1)[1] for x in o))
def test_every_registered_parameter_gets_a_gradient(opts):
    """DDP (without find_unused_parameters) fails on any trainable parameter that takes no part in the loss,
    as the action token of the MLP trunk once did: one backward must reach every one of them."""
    cfg = apply_overrides(preset("tiny"), opts)
    spec = ModelSpec(cameras=["a", "b"], action_dim=3, proprio_dim=2, state_dim=5, image_size=32,
                     instructions=["x", "y"])
    stats = _stats(3, 2) | {"state": {k: [0.0] * 5 for k in ("min", "mean")} | {k: [1.0] * 5 for k in ("max", "std")}}
    if cfg.data.obs == "state":
        spec.cameras = []
    torch.manual_seed(0)
    m = BakuModel(cfg, spec, stats)
    B, T, q = 3, cfg.data.history, cfg.data.chunk
    mask = torch.ones(B, T, q, dtype=torch.bool)
    mask[0, :, -1] = False
    batch = {"images": torch.randint(0, 255, (B, T, 2, 32, 32, 3), dtype=torch.uint8),
             "goal_images": torch.randint(0, 255, (B, 2, 32, 32, 3), dtype=torch.uint8),
             "proprio": torch.randn(B, T, 2), "state": torch.randn(B, T, 5), "instruction": torch.tensor([0, 1, 0]),
             "actions": torch.rand(B, T, q, 3) * 2 - 1, "action_mask": mask}
    m.loss(batch)["loss"].backward()
    missing = [k for k, p in m.named_parameters() if p.requires_grad and p.grad is None]
    assert not missing, missing
    assert any(p.grad is not None and p.grad.abs().sum() > 0 for p in m.parameters())
