"""The encoder's speed-ups change no numbers, tested on the path ``forward`` takes (each is counted):
fast GroupNorm backward, pool-then-ReLU stem, one batched call for all views, the allocator setting."""

import pytest
import torch
import torch.nn as nn
import torch.nn.functional as F

from baku.models.group_norm import GroupNorm, fast_backward_applies
from baku.models.resnet_film import FiLMResNet
from baku.train.memory import retain_freed_memory


def _cl(x):
    return x.contiguous(memory_format=torch.channels_last)


def _grads(norm_fn, x, w, b, g):
    x = x.detach().requires_grad_(True)
    w = w.detach().requires_grad_(True)
    b = b.detach().requires_grad_(True)
    y = norm_fn(x, w, b)
    return (y, *torch.autograd.grad(y, (x, w, b), g))


def test_fast_groupnorm_matches_torch_in_bf16():
    torch.manual_seed(0)
    n, c, h, w = 4, 16, 32, 32
    # A mean far from 0 against the spread: the hard case for the ds - db * mean cancellation.
    x = _cl((torch.randn(n, c, h, w) * 1.5 + 3.0).bfloat16())
    g = _cl(torch.randn(n, c, h, w).bfloat16())
    wt, bs = torch.rand(c) + 0.5, torch.randn(c)
    mod = GroupNorm(8, c)
    assert fast_backward_applies(x)
    fast = _grads(lambda x_, w_, b_: torch.func.functional_call(mod, {"weight": w_, "bias": b_}, (x_,)),
                  x, wt, bs, g)
    # The exact gradient, in fp32 from the same bf16 inputs.
    ref = _grads(lambda x_, w_, b_: F.group_norm(x_.float(), 8, w_, b_), x, wt, bs, g.float())
    assert fast[1].is_contiguous(memory_format=torch.channels_last)
    # bf16-sized errors (torch's own bf16 kernel is ~2e-3 off); a wrong gradient is off by O(1).
    for got, want, tol in zip(fast, ref, (1e-2, 1e-2, 2e-2, 1e-2)):
        rel = (got.float() - want.float()).norm() / want.float().norm()
        assert rel < tol, (rel, tol)


def test_fast_path_only_where_it_measured_faster():
    x = _cl(torch.randn(2, 16, 32, 32).bfloat16())
    assert fast_backward_applies(x)
    assert not fast_backward_applies(x.float())  # fp32: torch's kernel
    assert not fast_backward_applies(x.contiguous())  # NCHW
    assert not fast_backward_applies(_cl(torch.randn(2, 16, 8, 8).bfloat16()))  # small map
    with torch.no_grad():
        assert not fast_backward_applies(x)


def test_groupnorm_state_dict_is_nn_groupnorms():
    assert GroupNorm(8, 64).state_dict().keys() == nn.GroupNorm(8, 64).state_dict().keys()


def _gn(norm, x):
    return F.group_norm(x, norm.num_groups, norm.weight, norm.bias, norm.eps)


def _reference_encoder(enc: FiLMResNet, x: torch.Tensor, cond: torch.Tensor) -> torch.Tensor:
    """FiLMResNet's computation written out in the reference's order from plain torch ops on the same
    weights: stem conv -> GN -> ReLU -> max-pool; blocks GN, residual, ReLU, then FiLM (1 + gamma) h + beta;
    spatial softmax over a [-1, 1] grid; Linear. x [N, 3, H, W] in [0, 1], cond [N, C] -> [N, out]."""
    h = F.max_pool2d(F.relu(_gn(enc.stem[1], enc.stem[0](x))), 3, 2, 1)
    for i, blk in enumerate(enc.blocks):
        out = _gn(blk.norm2, blk.conv2(F.relu(_gn(blk.norm1, blk.conv1(h)))))
        res = h if blk.downsample is None else _gn(blk.downsample[1], blk.downsample[0](h))
        h = F.relu(out + res)
        beta, gamma = enc.film[i](cond).chunk(2, dim=-1)
        h = h * (1 + gamma[:, :, None, None]) + beta[:, :, None, None]
    k = enc.pool.conv(h)
    n, c, hh, ww = k.shape
    attn = torch.softmax(k.float().flatten(2), dim=-1)
    gy, gx = torch.meshgrid(torch.linspace(-1, 1, hh), torch.linspace(-1, 1, ww), indexing="ij")
    kp = torch.stack([(attn * gx.reshape(-1)).sum(-1), (attn * gy.reshape(-1)).sum(-1)], dim=-1)  # [N, K, 2]
    return enc.proj(kp.reshape(n, -1).to(k.dtype))


def _run(fn, enc, x, cond, autocast=False):
    enc.zero_grad()
    with torch.autocast("cpu", dtype=torch.bfloat16, enabled=autocast):
        y = fn(x, cond)
    y.float().square().sum().backward()
    return {"output": y.detach().float(), **{k: p.grad.clone() for k, p in enc.named_parameters()}}


def _rel(a, b):
    return float((a.float() - b.float()).norm() / b.float().norm().clamp_min(1e-12))


def _spy(monkeypatch, module, name, calls):
    real = getattr(module, name)

    def spy(*args, **kw):
        calls.append(name)
        return real(*args, **kw)

    monkeypatch.setattr(module, name, spy)


@pytest.fixture
def no_kernels():
    """The PyTorch-layer path (the fused kernels have their own tests in test_fused_layers.py)."""
    from baku import kernels

    kernels.set_enabled(False)
    yield
    kernels.set_enabled(True)


def test_encoder_forward_takes_the_pool_then_relu_stem_and_equals_the_reference_order(monkeypatch, no_kernels):
    """FiLMResNet.forward (fp32, PyTorch layers) against the reference-order composition: same output and
    the same gradient for every parameter; the stem it runs max-pools the GroupNorm output *before* ReLU."""
    import baku.models.fused_layers as fl
    import baku.models.resnet_film as rf

    torch.manual_seed(0)
    enc = FiLMResNet(cond_dim=32, out_dim=64)
    x, cond = torch.rand(3, 3, 64, 64), torch.randn(3, 32)
    calls, pooled_min = [], []
    _spy(monkeypatch, rf, "norm_pool_relu", calls)
    _spy(monkeypatch, rf, "norm_act", calls)
    real_pool = fl.F.max_pool2d

    def pool(t, *a, **kw):  # fl.F is torch.nn.functional: record what the encoder's stem pools
        pooled_min.append(float(t.detach().min()))
        return real_pool(t, *a, **kw)

    monkeypatch.setattr(fl, "F", type("F", (), {"max_pool2d": staticmethod(pool), "relu": F.relu}))
    got = _run(enc, enc, x, cond)
    assert calls.count("norm_pool_relu") == 1 and calls.count("norm_act") == 9  # 4 blocks x 2 + 1 downsample
    assert len(pooled_min) == 1 and pooled_min[0] < 0  # pooled before the ReLU, so negatives reach the pool
    monkeypatch.undo()
    want = _run(lambda a, b: _reference_encoder(enc, a, b), enc, x, cond)
    for k, ref in want.items():
        if ref.norm() < 1e-6:  # the keypoint conv's bias: a softmax ignores shifts, its gradient is rounding
            assert got[k].norm() < 1e-5, k
        else:
            torch.testing.assert_close(got[k], ref, rtol=1e-4, atol=1e-5, msg=k)


def test_encoder_forward_takes_the_fast_groupnorm_backward_and_is_as_accurate(monkeypatch, no_kernels):
    """bf16 channels-last training without the kernels: FiLMResNet.forward runs the custom GroupNorm backward
    (counted), and its gradients are as close to fp32 as the same composition with torch's own backward."""
    import baku.models.group_norm as gnm

    torch.manual_seed(0)
    enc = FiLMResNet(cond_dim=32, out_dim=64).to(memory_format=torch.channels_last)
    x, cond = _cl(torch.rand(4, 3, 64, 64)), torch.randn(4, 32)
    fp32 = _run(lambda a, b: _reference_encoder(enc, a, b), enc, x, cond)
    slow = _run(lambda a, b: _reference_encoder(enc, a, b), enc, x, cond, autocast=True)
    calls = []
    _spy(monkeypatch, gnm._GroupNormCL, "apply", calls)
    fast = _run(enc, enc, x, cond, autocast=True)
    assert calls, "the fast GroupNorm backward was not used"
    for k, ref in fp32.items():
        if ref.norm() < 1e-6:
            continue
        assert _rel(fast[k], ref) <= 1.25 * _rel(slow[k], ref) + 1e-2, (k, _rel(fast[k], ref), _rel(slow[k], ref))


def test_views_in_one_batch_equal_views_one_by_one(monkeypatch):
    from baku.config import preset
    from baku.models.baku import BakuModel, ModelSpec

    torch.manual_seed(0)
    stats = {"actions": {k: [0.0] * 3 for k in ("min", "mean")} | {k: [1.0] * 3 for k in ("max", "std")}}
    m = BakuModel(preset("tiny"), ModelSpec(cameras=["a", "b"], action_dim=3, image_size=32,
                                            instructions=["x"]), stats).eval()
    images = torch.randint(0, 255, (2, 3, 2, 32, 32, 3), dtype=torch.uint8)  # [B, T, V, H, W, 3]
    cond = torch.randn(2, m.encoders[0].film[0].in_features)
    calls = []
    real = FiLMResNet.forward
    monkeypatch.setattr(FiLMResNet, "forward", lambda self, x, c=None: calls.append(len(x)) or real(self, x, c))
    with torch.no_grad():
        got = m.encode_images(images, cond)
        assert calls == [2 * 3 * 2]  # one encoder call for all B * T * V images
        monkeypatch.undo()
        x = images.permute(0, 1, 2, 5, 3, 4).float() / 255.0
        want = torch.stack([m.encoders[0](x[:, :, v].flatten(0, 1), cond.repeat_interleave(3, 0)).view(2, 3, -1)
                            for v in range(2)], dim=2)
    assert got.shape == want.shape == (2, 3, 2, want.shape[-1])
    torch.testing.assert_close(got, want, rtol=1e-5, atol=1e-5)


def test_retain_freed_memory_takes_effect_on_glibc():
    import platform

    if platform.libc_ver()[0] == "glibc":
        assert retain_freed_memory() is True
        assert retain_freed_memory(False) is True
        assert retain_freed_memory() is True
