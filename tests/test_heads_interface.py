"""Every head behind the ActionHead interface: shapes, masking, state-dict round trip."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from safetensors.torch import load_file, save_file

from baku.config import ModelConfig
from baku.models.heads import HEADS
from baku.models.heads.chunks import fill_masked

A, Q, D = 3, 4, 24
NAMES = ["mlp", "gmm", "bet", "vqbet", "diffusion"]
SMALL = {"bet_bins": 8, "vqbet_vqvae_steps": 30, "vqbet_vqvae_batch": 64}


def make(name: str, seed: int = 0, fit: bool = True):
    torch.manual_seed(seed)
    cfg = ModelConfig(head_hidden=32, head_layers=2)
    for k, v in SMALL.items():
        setattr(cfg, k, v)
    head = HEADS[name](D, A, Q, cfg)
    if fit and head.needs_fit():
        gen = np.random.default_rng(0)
        head.fit(gen.uniform(-1, 1, (300, Q * A)).astype(np.float32), np.ones((300, Q), bool), log=lambda s: None)
        assert not head.needs_fit()
    return head


def batch(T: int, seed: int = 0):
    g = torch.Generator().manual_seed(seed)
    feat = torch.randn(5, T, D, generator=g)
    target = torch.rand(5, T, Q * A, generator=g) * 2 - 1
    mask = torch.ones(5, T, Q, dtype=torch.bool)
    mask[0, :, 2:] = False  # episode ends inside the chunk
    mask[1, 0] = False  # a padded history step (or a fully padded chunk)
    mask[3, -1, 1:] = False
    return feat, target, mask


@pytest.mark.parametrize("T", [1, 3])
@pytest.mark.parametrize("name", NAMES)
def test_shapes_and_gradients(name, T):
    head = make(name)
    feat, target, mask = batch(T)
    feat.requires_grad_(True)
    out = head.loss(feat, target, mask)
    assert out["loss"].dim() == 0 and torch.isfinite(out["loss"])
    out["loss"].backward()
    assert feat.grad is not None and torch.isfinite(feat.grad).all() and feat.grad.abs().sum() > 0
    with torch.no_grad():
        pred = head.predict(feat.detach())
    assert pred.shape == (5, T, Q * A) and torch.isfinite(pred).all()


@pytest.mark.parametrize("name", NAMES)
def test_masked_steps_do_not_change_the_loss(name):
    head = make(name)
    feat, target, mask = batch(3)
    other = target.clone()
    elem = mask.repeat_interleave(A, dim=-1)
    other[~elem] = torch.rand(int((~elem).sum())) * 2 - 1  # garbage where masked
    torch.manual_seed(3)
    a = head.loss(feat, target, mask)["loss"]
    torch.manual_seed(3)
    b = head.loss(feat, other, mask)["loss"]
    assert torch.equal(a, b), f"{name}: masked targets changed the loss ({float(a)} vs {float(b)})"
    torch.manual_seed(3)
    changed = target.clone()
    changed[elem] += 0.1  # sanity: a real element does matter
    assert not torch.equal(a, head.loss(feat, changed, mask)["loss"])


@pytest.mark.parametrize("name", NAMES)
def test_state_dict_round_trip(name, tmp_path):
    head = make(name, seed=0)
    save_file({k: v.contiguous() for k, v in head.state_dict().items()}, str(tmp_path / "h.safetensors"))
    fresh = make(name, seed=123, fit=False)  # other weights, nothing fitted
    fresh.load_state_dict(load_file(str(tmp_path / "h.safetensors")))
    assert not fresh.needs_fit()
    head.eval(), fresh.eval()
    feat = batch(1)[0]
    with torch.no_grad():
        torch.manual_seed(7)
        a = head.predict(feat)
        torch.manual_seed(7)
        b = fresh.predict(feat)
    assert torch.equal(a, b)


def test_fill_masked_repeats_the_last_real_step():
    x = torch.arange(8.0).reshape(1, 4, 2).reshape(1, 8)
    m = torch.tensor([[True, True, False, False]])
    assert fill_masked(x, m, 2).tolist() == [[0, 1, 2, 3, 2, 3, 2, 3]]
    m = torch.tensor([[False, True, False, True]])
    assert fill_masked(x, m, 2).tolist() == [[2, 3, 2, 3, 2, 3, 6, 7]]
    assert fill_masked(x, torch.zeros(1, 4, dtype=torch.bool), 2).abs().sum() == 0


def test_kmeans_is_blocked_and_finds_clusters():
    from baku.models.heads.kmeans import assign, kmeans
    g = np.random.default_rng(0)
    pts = np.concatenate([g.normal(c, 0.01, (500, 3)) for c in (-0.7, 0.0, 0.7)]).astype(np.float32)
    centers = kmeans(pts, 3, seed=0, log=lambda s: None, progress=False)
    assert np.allclose(np.sort(centers[:, 0].numpy()), [-0.7, 0.0, 0.7], atol=0.01)
    full, _ = assign(torch.from_numpy(pts), centers)
    blocked, _ = assign(torch.from_numpy(pts), centers, block=7)  # tiny blocks give the same answer
    assert torch.equal(full, blocked)


# ----------------------------------------------------------------------------------------------
# Learnable toy: every head fits a conditional mapping (the chunk depends on the condition).
TOY_STEPS = {"mlp": 150, "gmm": 200, "bet": 250, "vqbet": 200, "diffusion": 400}


@pytest.mark.parametrize("name", NAMES)
def test_each_head_learns_a_conditional_mapping(name):
    """Four conditions (features = a condition code + noise), each with its own target chunk in [-0.8, 0.8].
    After a few hundred fp32 steps the head's default inference (sampling, for the multimodal heads) must
    give the right condition's chunk (nearest of the four) for >= 90% of inputs, where a head that ignores
    its input gets ~25%, and land at under half the error of the best condition-blind answer (measured:
    mlp 0.03, gmm 0.05, bet 0.10, vqbet 0.02, diffusion 0.32 of it; 98-100% right, bet 95%)."""
    g = torch.Generator().manual_seed(0)
    codes = torch.randn(4, D, generator=g)
    chunks = torch.rand(4, Q * A, generator=g) * 1.6 - 0.8

    def draw(n: int):
        c = torch.randint(0, 4, (n,), generator=g)
        return codes[c] + 0.1 * torch.randn(n, D, generator=g), chunks[c], c

    torch.manual_seed(0)
    cfg = ModelConfig(head_hidden=32 if name == "diffusion" else 64, head_layers=2, bet_bins=8,
                      vqbet_vqvae_steps=300, vqbet_vqvae_batch=256)
    head = HEADS[name](D, A, Q, cfg)
    if head.needs_fit():
        _, x, _ = draw(1024)
        head.fit(x.numpy(), np.ones((1024, Q), bool), log=lambda s: None)
    opt = torch.optim.Adam([p for p in head.parameters() if p.requires_grad], lr=3e-3)
    mask = torch.ones(64, 1, Q, dtype=torch.bool)
    for _ in range(TOY_STEPS[name]):
        feat, target, _ = draw(64)
        loss = head.loss(feat[:, None], target[:, None], mask)["loss"]
        opt.zero_grad()
        loss.backward()
        opt.step()
    head.eval()
    feat, target, c = draw(256)
    with torch.no_grad():
        pred = head.predict(feat[:, None])[:, 0]
    right = float(((pred[:, None] - chunks[None]).abs().mean(-1).argmin(-1) == c).float().mean())
    err = (pred - target).abs().mean()
    blind = (chunks.mean(0) - target).abs().mean()  # the mean chunk: the best condition-blind answer (in L2)
    assert right >= 0.9 and err < 0.5 * blind, f"{name}: {right:.0%} right, error {float(err):.3f} vs " \
                                                 f"condition-blind {float(blind):.3f}"


def test_head_sizes_match_the_reference_at_the_libero_config():
    """Width 256, A = 7, q = 10 (the reference's analytic counts): GMM's shared trunk is three Linear layers
    (0.38M), VQ-BeT's three separate MLPs (0.92M trainable + the frozen VQ-VAE); the MLP head 149,574.
    BeT differs on purpose: one offset per bin (docs/heads.md)."""
    cfg = ModelConfig()
    n = {}
    for name in ("mlp", "gmm", "vqbet"):
        head = HEADS[name](256, 7, 10, cfg)
        n[name] = sum(p.numel() for p in head.parameters() if p.requires_grad)
    assert n == {"mlp": 149_574, "gmm": 378_561, "vqbet": 916_960}


def test_mlp_l1_loss_is_the_masked_mean_absolute_error():
    torch.manual_seed(0)
    cfg = ModelConfig(head_hidden=32, head_layers=2, mlp_loss="l1")
    head = HEADS["mlp"](D, A, Q, cfg)
    feat, target, mask = batch(3)
    with torch.no_grad():
        diff = head.predict(feat) - target
    m = mask.repeat_interleave(A, dim=-1)
    want_l1 = diff.abs()[m].mean()
    want_mse = (diff ** 2)[m].mean()
    out = head.loss(feat, target, mask)
    assert torch.allclose(out["loss"], want_l1, atol=1e-6) and torch.allclose(out["mse"], want_mse, atol=1e-6)
    assert not torch.allclose(want_l1, want_mse)
    # The default head with the same weights trains the squared error.
    mse_head = HEADS["mlp"](D, A, Q, ModelConfig(head_hidden=32, head_layers=2))
    mse_head.load_state_dict(head.state_dict())
    assert torch.allclose(mse_head.loss(feat, target, mask)["loss"], want_mse, atol=1e-6)


def test_mlp_loss_l1_is_refused_where_no_mlp_head_trains():
    from baku.config import ConfigError, apply_overrides, preset

    assert apply_overrides(preset("metaworld"), ["model.mlp_loss=l1"]).model.mlp_loss == "l1"
    with pytest.raises(ConfigError, match="model.mlp_loss=l1 applies to BAKU's MLP head.*model.head=gmm"):
        apply_overrides(preset("metaworld"), ["model.mlp_loss=l1", "model.head=gmm"])
    with pytest.raises(ConfigError, match="model.mlp_loss=l1 .*model.arch=mtact"):
        apply_overrides(preset("mtact-metaworld"), ["model.mlp_loss=l1"])
    with pytest.raises(ConfigError, match="mlp_loss"):
        apply_overrides(preset("metaworld"), ["model.mlp_loss=huber"])
