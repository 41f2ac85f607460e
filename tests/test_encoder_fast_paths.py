"""The encoder's speed-ups change no numbers: fast GroupNorm backward, pool-then-ReLU stem, one
batched call for all views, and the allocator setting."""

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


class _ReferenceOrderStem(nn.Module):
    """conv -> GN -> ReLU -> max-pool, the reference's order."""

    def __init__(self, stem):
        super().__init__()
        self.conv, self.gn = stem[0], stem[1]

    def forward(self, x):
        return F.max_pool2d(F.relu(self.gn(self.conv(x))), 3, 2, 1)


def test_pool_then_relu_stem_equals_reference_order_with_gradients():
    torch.manual_seed(0)
    enc = FiLMResNet()
    x = torch.rand(3, 3, 64, 64)
    ref_stem = _ReferenceOrderStem(enc.stem)
    y1 = enc.stem(x)
    g1 = torch.autograd.grad(y1.square().sum(), enc.stem[0].weight)[0]
    y2 = ref_stem(x)
    g2 = torch.autograd.grad(y2.square().sum(), enc.stem[0].weight)[0]
    assert torch.equal(y1, y2)
    torch.testing.assert_close(g1, g2, rtol=1e-5, atol=1e-6)


def test_views_in_one_batch_equal_views_one_by_one():
    from baku.config import preset
    from baku.models.baku import BakuModel, ModelSpec

    torch.manual_seed(0)
    stats = {"actions": {k: [0.0] * 3 for k in ("min", "mean")} | {k: [1.0] * 3 for k in ("max", "std")}}
    m = BakuModel(preset("tiny"), ModelSpec(cameras=["a", "b"], action_dim=3, image_size=32,
                                            instructions=["x"]), stats).eval()
    images = torch.randint(0, 255, (2, 3, 2, 32, 32, 3), dtype=torch.uint8)  # [B, T, V, H, W, 3]
    cond = torch.randn(2, m.encoders[0].film[0].in_features)
    with torch.no_grad():
        got = m.encode_images(images, cond)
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
