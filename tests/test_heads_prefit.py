"""The pre-fit stages (BeT k-means, VQ-BeT VQ-VAE) are cached: reused on a second run, redone when the data changes."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from baku.config import ModelConfig
from baku.models.heads import HEADS
from baku.train.prefit import prefit_head

A, Q, D = 2, 3, 16
SMALL = {"bet": {"bet_bins": 8}, "vqbet": {"vqbet_vqvae_steps": 40, "vqbet_vqvae_batch": 128}}


def make(name: str, seed: int, **extra):
    torch.manual_seed(seed)
    cfg = ModelConfig(head_hidden=32)
    for k, v in {**SMALL[name], **extra}.items():
        setattr(cfg, k, v)
    head = HEADS[name](D, A, Q, cfg)
    calls = []
    fit = head._fit
    head._fit = lambda *a, **k: (calls.append(1), fit(*a, **k))  # counts real fits
    return head, calls


def data(seed: int = 0, n: int = 400):
    g = np.random.default_rng(seed)
    masks = np.ones((n, Q), bool)
    masks[: n // 10, 2:] = False
    return g.uniform(-1, 1, (n, Q * A)).astype(np.float32), masks


def fitted(head) -> dict[str, torch.Tensor]:
    return head.fit_state()


@pytest.mark.parametrize("name", ["bet", "vqbet"])
def test_second_run_reuses_the_cache(name, tmp_path):
    chunks, masks = data()
    logs: list[str] = []
    first, calls1 = make(name, seed=0)
    prefit_head(first, chunks, masks, tmp_path, "fp-a", log=logs.append)
    assert calls1 == [1] and first.prefit_source == "fit" and not first.needs_fit()
    assert len(list(tmp_path.glob(f"{name}-*.safetensors"))) == 1

    second, calls2 = make(name, seed=1)  # a new launch: other random init
    prefit_head(second, chunks, masks, tmp_path, "fp-a", log=logs.append)
    assert calls2 == [] and second.prefit_source == "cache" and not second.needs_fit()
    a, b = fitted(first), fitted(second)
    assert a.keys() == b.keys() and all(torch.equal(a[k], b[k]) for k in a)
    assert any("restored" in line for line in logs)


@pytest.mark.parametrize("name", ["bet", "vqbet"])
def test_cache_is_invalidated_by_data_or_settings(name, tmp_path):
    chunks, masks = data()
    head, calls = make(name, seed=0)
    prefit_head(head, chunks, masks, tmp_path, "fp-a", log=lambda s: None)
    for i, (c, m, fp, extra) in enumerate([
        (chunks, masks, "fp-b", {}),  # the trainer's data fingerprint changed
        (data(seed=5)[0], masks, "fp-a", {}),  # same fingerprint, other chunks (e.g. other normalization)
        (chunks, masks, "fp-a", {"vqbet_vqvae_steps": 41} if name == "vqbet" else {"bet_kmeans_iters": 7}),
    ]):
        other, calls_o = make(name, seed=0, **extra)
        prefit_head(other, c, m, tmp_path, fp, log=lambda s: None)
        assert calls_o == [1] and other.prefit_source == "fit", f"case {i} reused a stale cache"
    assert len(list(tmp_path.glob(f"{name}-*.safetensors"))) == 4


def test_corrupt_cache_refits(tmp_path):
    chunks, masks = data()
    head, _ = make("bet", seed=0)
    prefit_head(head, chunks, masks, tmp_path, "fp", log=lambda s: None)
    (path,) = tmp_path.glob("bet-*.safetensors")
    path.write_bytes(b"not a safetensors file")
    again, calls = make("bet", seed=0)
    logs: list[str] = []
    prefit_head(again, chunks, masks, tmp_path, "fp", log=logs.append)
    assert calls == [1] and any("unusable" in line for line in logs)
    assert torch.equal(again.centers, head.centers)  # k-means is deterministic


def test_vqvae_stays_frozen_and_out_of_the_optimizer(tmp_path):
    head, _ = make("vqbet", seed=0)
    prefit_head(head, *data(), tmp_path, "fp", log=lambda s: None)
    assert not any(p.requires_grad for p in head.vq.parameters())
    before = {k: v.clone() for k, v in head.vq.state_dict().items()}
    opt = torch.optim.AdamW(head.parameters(), lr=1e-2)
    feat = torch.randn(4, 1, D)
    target = torch.rand(4, 1, Q * A) * 2 - 1
    head.loss(feat, target, torch.ones(4, 1, Q, dtype=torch.bool))["loss"].backward()
    opt.step()
    assert all(torch.equal(before[k], v) for k, v in head.vq.state_dict().items())
