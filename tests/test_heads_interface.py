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
