"""The fused CPU kernels (baku.kernels, baku.models.fused_layers) compute what the PyTorch layers do.

Each fused layer group is checked against an fp32 PyTorch computation of the same math, forward and
gradients of every input, for every combination of its options and on shapes that are not multiples
of the vector width, in both of the kernels' precisions. bf16 tolerances are bf16-sized: both sides see
the same bf16 inputs, the fused side rounds its outputs to bf16 once. fp32 (the kernels' path on CPUs
without native bf16) must agree with PyTorch's fp32 layers to fp32 rounding.
"""

from __future__ import annotations

import itertools
import os
import subprocess
import sys

import pytest
import torch
import torch.nn as nn
import torch.nn.functional as F

from baku import kernels
from baku.models.fused_layers import fused_applies, norm_act, norm_pool_relu, spatial_expectation
from baku.models.resnet_film import FiLMResNet

pytestmark = pytest.mark.skipif(kernels._compiler() is None, reason="no C compiler: the kernels cannot be built here")

REL = 1.5e-2  # relative L2 error allowed; bf16 rounding gives ~2e-3, a wrong formula gives > 1e-1
TOL = {torch.bfloat16: REL, torch.float32: 2e-5}  # fp32: summation order only (~1e-6 measured)
DTYPES = [torch.bfloat16, torch.float32]


def _cl(t: torch.Tensor) -> torch.Tensor:
    return t.contiguous(memory_format=torch.channels_last)


def _rel(a: torch.Tensor, b: torch.Tensor) -> float:
    return ((a.float() - b.float()).norm() / b.float().norm().clamp_min(1e-12)).item()


def _gn(c: int, seed: int) -> nn.GroupNorm:
    gn = nn.GroupNorm(8, c)
    g = torch.Generator().manual_seed(seed)
    with torch.no_grad():  # random affine, negative scales included (max-pool must not assume w > 0)
        gn.weight.copy_(torch.randn(c, generator=g))
        gn.bias.copy_(torch.randn(c, generator=g))
    return gn


@pytest.fixture(autouse=True)
def _enabled():
    kernels.set_enabled(True)
    assert kernels.available(), kernels.unavailable_reason()
    yield
    kernels.set_enabled(True)


@pytest.mark.parametrize("dtype", DTYPES)
@pytest.mark.parametrize("shape", [(3, 64, 12, 10), (2, 16, 5, 7), (2, 128, 4, 4)])
@pytest.mark.parametrize("residual,film,relu", list(itertools.product([False, True], repeat=3)))
def test_norm_act_matches_fp32(shape, residual, film, relu, dtype):
    torch.manual_seed(0)
    n, c = shape[:2]
    x = _cl(torch.randn(shape) * 2 + 0.7).to(dtype).requires_grad_()
    r = _cl(torch.randn(shape)).to(dtype).requires_grad_() if residual else None
    fb, fg = torch.randn(n, c, requires_grad=True), torch.randn(n, c, requires_grad=True)
    gn = _gn(c, 1)
    assert fused_applies(x, gn)
    y = norm_act(x, gn, r, relu, (fb, fg) if film else None)
    assert y.dtype == dtype and y.is_contiguous(memory_format=torch.channels_last)
    leaves = [x, gn.weight, gn.bias] + ([r] if residual else []) + ([fb, fg] if film else [])
    dy = torch.randn(y.shape)
    grads = torch.autograd.grad(y.float(), leaves, dy)

    ref = [t.detach().float().requires_grad_() for t in leaves]
    z = F.group_norm(ref[0], 8, ref[1], ref[2])
    i = 3
    if residual:
        z, i = z + ref[3], 4
    if relu:
        z = F.relu(z)
    if film:
        z = z * (1 + ref[i + 1][:, :, None, None]) + ref[i][:, :, None, None]
    ref_grads = torch.autograd.grad(z, ref, dy)
    assert _rel(y, z) < TOL[dtype]
    names = ["x", "weight", "bias"] + (["residual"] if residual else []) + (["beta", "gamma"] if film else [])
    for name, a, b in zip(names, grads, ref_grads):
        assert _rel(a, b) < TOL[dtype], name


@pytest.mark.parametrize("dtype", DTYPES)
@pytest.mark.parametrize("shape", [(3, 64, 16, 16), (2, 8, 9, 7), (1, 16, 2, 3)])
def test_norm_pool_relu_matches_fp32(shape, dtype):
    torch.manual_seed(0)
    x = _cl(torch.randn(shape) * 3 - 1).to(dtype).requires_grad_()
    assert fused_applies(x, _gn(shape[1], 2))
    gn = _gn(shape[1], 2)
    y = norm_pool_relu(x, gn)
    ref = [t.detach().float().requires_grad_() for t in (x, gn.weight, gn.bias)]
    z = F.relu(F.max_pool2d(F.group_norm(ref[0], 8, ref[1], ref[2]), 3, 2, 1))
    assert y.shape == z.shape and y.dtype == dtype
    assert _rel(y, z) < TOL[dtype]
    dy = torch.randn(y.shape)
    for name, a, b in zip(["x", "weight", "bias"], torch.autograd.grad(y.float(), [x, gn.weight, gn.bias], dy),
                          torch.autograd.grad(z, ref, dy)):
        assert _rel(a, b) < TOL[dtype], name


@pytest.mark.parametrize("dtype", DTYPES)
@pytest.mark.parametrize("shape", [(3, 256, 6, 6), (2, 10, 5, 7)])
def test_spatial_expectation_matches_fp32(shape, dtype):
    torch.manual_seed(0)
    x = _cl(torch.randn(shape) * 4).to(dtype).requires_grad_()
    assert fused_applies(x, nn.GroupNorm(1, shape[1]))  # the kernel path is the one under test
    y = spatial_expectation(x)
    kernels.set_enabled(False)
    xr = x.detach().float().requires_grad_()
    z = spatial_expectation(xr)
    assert y.shape == z.shape == (shape[0], shape[1], 2) and y.dtype == torch.float32
    torch.testing.assert_close(y, z, atol=2e-6, rtol=1e-5)  # both fp32 from the same logits
    dy = torch.randn(y.shape)
    assert _rel(torch.autograd.grad(y, [x], dy)[0], torch.autograd.grad(z, [xr], dy)[0]) < TOL[dtype]


def test_sharp_softmax_and_large_logits_stay_finite():
    """The kernel's exp is only valid after the max is subtracted: extreme logits must not overflow."""
    x = torch.full((1, 2, 4, 4), -300.0)
    x[0, 0, 1, 2] = 300.0  # one-hot: expectation exactly at that pixel
    x[0, 1] = 5.0  # uniform: expectation at the centre
    y = spatial_expectation(_cl(x).bfloat16())
    lin = torch.linspace(-1, 1, 4)
    torch.testing.assert_close(y[0, 0], torch.stack([lin[2], lin[1]]))
    torch.testing.assert_close(y[0, 1], torch.zeros(2), atol=1e-6, rtol=0)


def test_encoder_fused_as_accurate_as_pytorch_layers():
    """The whole FiLM ResNet under bf16 autocast, against fp32. Through eight GroupNorms of backward
    pass, bf16 gradients of a random-init encoder are 3-10% off fp32 with either code; the fused one
    must be no further off than PyTorch's own bf16 layers (measured: it is slightly closer)."""
    torch.manual_seed(0)
    enc = FiLMResNet(cond_dim=32, out_dim=64).to(memory_format=torch.channels_last)
    img = _cl(torch.rand(4, 3, 48, 48))
    cond = torch.randn(4, 32)
    out = {}
    for mode in ("fused", "pytorch", "fp32"):
        kernels.set_enabled(mode == "fused")
        enc.zero_grad()
        with torch.autocast("cpu", dtype=torch.bfloat16, enabled=mode != "fp32"):
            y = enc(img, cond)
        y.float().pow(2).sum().backward()
        out[mode] = {"output": y.detach().float(), **{k: p.grad.clone() for k, p in enc.named_parameters()}}
    for k, ref in out["fp32"].items():
        fused, pytorch = _rel(out["fused"][k], ref), _rel(out["pytorch"][k], ref)
        assert fused <= 1.25 * pytorch + 5e-3, (k, fused, pytorch)


@pytest.mark.parametrize("width", [64, 16])
def test_encoder_fp32_fused_matches_pytorch_layers(width):
    """The whole FiLM ResNet in fp32 (the default on CPUs without native bf16): fused kernels against
    PyTorch's fp32 layers, output and every parameter gradient, to fp32 rounding. Width 16 (the tiny
    preset's: 16 and 32 channels) runs the kernels' generic channel loops, 64 their unrolled 64/128 ones."""
    torch.manual_seed(0)
    enc = FiLMResNet(cond_dim=32, out_dim=64, width=width).to(memory_format=torch.channels_last)
    img = _cl(torch.rand(4, 3, 48, 48))
    cond = torch.randn(4, 32)
    out = {}
    for fused in (True, False):
        kernels.set_enabled(fused)
        enc.zero_grad()
        y = enc(img, cond)
        y.pow(2).sum().backward()
        out[fused] = {"output": y.detach(), **{k: p.grad.clone() for k, p in enc.named_parameters()}}
    for k, ref in out[False].items():
        if ref.norm() < 1e-6:  # zero but for rounding (the keypoint conv's bias: a softmax ignores shifts)
            assert out[True][k].norm() < 1e-6, k
        else:
            assert _rel(out[True][k], ref) < 1e-4, k


def test_thread_split_is_exact(monkeypatch):
    """Images are split between threads (OpenMP, or Python threads where the library was built without
    it); each image is computed alone, so neither the split nor the threading changes a bit."""
    x = _cl(torch.randn(5, 32, 9, 9)).bfloat16().requires_grad_()
    gn = _gn(32, 3)
    res = []
    for openmp in (True, False):
        monkeypatch.setattr(kernels, "_openmp", openmp and kernels._openmp)
        for threads in (1, 2, 3):
            torch.set_num_threads(threads)
            y = norm_act(x, gn)
            res.append((y, *torch.autograd.grad(y.float().sum(), [x, gn.weight])))
    torch.set_num_threads(1)
    for other in res[1:]:
        for a, b in zip(res[0], other):
            assert torch.equal(a, b)


def test_fallback_paths():
    x = _cl(torch.randn(2, 16, 4, 4)).bfloat16()
    gn = _gn(16, 0)
    assert fused_applies(x.float(), gn)  # fp32 has its own kernels
    assert not fused_applies(x.double(), gn) and not fused_applies(x.half(), gn)  # other dtypes: PyTorch layers
    assert not fused_applies(x.contiguous(), gn)  # NCHW
    kernels.set_enabled(False)
    assert not fused_applies(x, gn)
    kernels.set_enabled(True)
    assert fused_applies(x, gn)


def test_no_compiler_means_pytorch_layers_and_one_warning(tmp_path):
    """A machine without a C compiler (or BAKU_KERNELS=0) trains on the PyTorch layers, never crashes."""
    code = ("import warnings, torch\n"
            "from baku import kernels\n"
            "from baku.models.fused_layers import norm_act\n"
            "with warnings.catch_warnings(record=True) as w:\n"
            "    warnings.simplefilter('always')\n"
            "    assert kernels.load() is None and kernels.load() is None\n"
            "print(len(w), kernels.unavailable_reason())\n"
            "x = torch.randn(2, 16, 4, 4).bfloat16().contiguous(memory_format=torch.channels_last)\n"
            "print(norm_act(x, torch.nn.GroupNorm(8, 16)).shape)\n")
    env = {**os.environ, "CC": "/nonexistent/cc", "PATH": str(tmp_path), "BAKU_KERNEL_CACHE": str(tmp_path / "k")}
    out = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True, check=True).stdout
    assert out.splitlines()[0] == "1 no C compiler found (set CC, or install gcc)"
    assert "torch.Size([2, 16, 4, 4])" in out
    env = {**os.environ, "BAKU_KERNELS": "0", "BAKU_KERNEL_CACHE": str(tmp_path / "k")}
    out = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True, check=True).stdout
    assert out.splitlines()[0] == "0 disabled by BAKU_KERNELS=0"
    assert not (tmp_path / "k").exists()


def test_build_is_cached_and_a_failed_build_leaves_nothing(tmp_path, monkeypatch):
    monkeypatch.setenv("BAKU_KERNEL_CACHE", str(tmp_path / "cache"))
    cc = kernels._compiler()
    first = kernels._build(cc)
    mtime = first.stat().st_mtime_ns
    assert kernels._build(cc) == first and first.stat().st_mtime_ns == mtime  # no second compile
    bad = tmp_path / "badcc"
    bad.write_text("#!/bin/sh\necho 'simulated compiler error' >&2\nexit 1\n")
    bad.chmod(0o755)
    monkeypatch.setenv("BAKU_KERNEL_CACHE", str(tmp_path / "other"))
    with pytest.raises(RuntimeError, match="simulated compiler error"):
        kernels._build(str(bad))
    assert list((tmp_path / "other").iterdir()) == []
