"""The encoder's memory-bound layer groups, fused on CPU: GN -> (+ residual) -> ReLU -> FiLM, the
stem's GN -> max-pool -> ReLU, and the spatial softmax's expectation.

:func:`norm_act`, :func:`norm_pool_relu` and :func:`spatial_expectation` compute what their
docstrings say with whichever code applies: the compiled kernels of ``baku.kernels`` for bf16 or
fp32 channels-last tensors on CPU (training under bf16 autocast or in fp32, and inference), plain
PyTorch layers everywhere else (NCHW, CUDA, no compiler, ``train.fused_kernels=false``).
Parameters stay in the ``GroupNorm`` modules, so state dicts and checkpoints do not depend on which
ran. Both codes compute in fp32; in bf16 both round where a bf16 tensor is stored, the fused one once
per layer group instead of once per layer, so the two agree to bf16 rounding; in fp32 they agree to
fp32 rounding (both tested against PyTorch's fp32 layers in ``tests/test_fused_layers.py``).

Why: on our 2-core Xeon the encoder's convolutions run near the bf16 peak while GroupNorm, ReLU,
max-pool, FiLM and residual adds each make one or more passes over maps of up to 64 MiB; the fused
kernels read each map about once per direction. Measured numbers are in ``docs/performance.md``.
"""

from __future__ import annotations

import torch
import torch.nn as nn
import torch.nn.functional as F

from baku import kernels

MAX_CHANNELS = 1024  # the kernels' per-channel scratch arrays
_SUFFIX = {torch.bfloat16: "_bf16", torch.float32: "_f32"}  # the kernels' element types


def _ptr(t: torch.Tensor | None) -> int | None:
    return None if t is None else t.data_ptr()


def _launch(name: str, dtype: torch.dtype, n: int, tensors: list[torch.Tensor | None], *sizes) -> None:
    """Run kernel ``name`` for activations of ``dtype``, ``(*tensor pointers, n0, n1, *sizes)``, over
    images [0, n), split across threads. A kernel that returns nonzero ran out of memory for its scratch."""
    name += _SUFFIX[dtype]
    fn = getattr(kernels.load(), name)
    ptrs = [_ptr(t) for t in tensors]

    def call(n0: int, n1: int) -> None:
        if fn(*ptrs, n0, n1, *sizes):
            raise MemoryError(f"{name}: out of memory for a scratch image")

    kernels.parallel(call, n, torch.get_num_threads())


def _cl(t: torch.Tensor, dtype: torch.dtype) -> torch.Tensor:
    return t.to(dtype).contiguous(memory_format=torch.channels_last)


def _kernel_input(x: torch.Tensor) -> bool:
    """True where the compiled kernels can read x: CPU, bf16 or fp32, non-empty 4-d channels-last."""
    return (x.device.type == "cpu" and x.dtype in _SUFFIX and x.dim() == 4 and x.numel() > 0
            and x.shape[1] <= MAX_CHANNELS and x.is_contiguous(memory_format=torch.channels_last)
            and kernels.available())


def fused_applies(x: torch.Tensor, norm: nn.GroupNorm) -> bool:
    """True where the compiled kernels take this tensor: CPU, bf16 or fp32, 4-d channels-last, affine GN."""
    return norm.affine and x.dim() == 4 and x.shape[1] % norm.num_groups == 0 and _kernel_input(x)


class _NormAct(torch.autograd.Function):
    @staticmethod
    def forward(ctx, x, weight, bias, residual, film_scale, film_shift, groups: int, eps: float, relu: bool):
        n, c, h, w = x.shape
        w32, b32 = weight.detach().float().contiguous(), bias.detach().float().contiguous()
        y = torch.empty_like(x, memory_format=torch.channels_last)
        mean, rstd = torch.empty(n, groups), torch.empty(n, groups)
        _launch("baku_gn_act_fwd", x.dtype, n, [x, residual, w32, b32, film_scale, film_shift, y, mean, rstd],
                h * w, c, groups, eps, int(relu))
        ctx.save_for_backward(x, residual, w32, b32, film_scale, mean, rstd)
        ctx.groups, ctx.relu = groups, relu
        ctx.has_residual, ctx.has_film = residual is not None, film_scale is not None
        ctx.param_dtype = weight.dtype
        return y

    @staticmethod
    def backward(ctx, dy):
        x, residual, w32, b32, film_scale, mean, rstd = ctx.saved_tensors
        n, c, h, w = x.shape
        dy = _cl(dy, x.dtype)
        dx = torch.empty_like(x, memory_format=torch.channels_last)
        dr = torch.empty_like(x, memory_format=torch.channels_last) if ctx.has_residual else None
        dw_p, db_p = torch.empty(n, c), torch.empty(n, c)
        dfs, dfb = (torch.empty(n, c), torch.empty(n, c)) if ctx.has_film else (None, None)
        _launch("baku_gn_act_bwd", x.dtype, n,
                [dy, x, residual, w32, b32, film_scale, mean, rstd, dx, dr, dw_p, db_p, dfs, dfb],
                h * w, c, ctx.groups, int(ctx.relu))
        dw, db = dw_p.sum(0).to(ctx.param_dtype), db_p.sum(0).to(ctx.param_dtype)
        return dx, dw, db, dr, dfs, dfb, None, None, None


class _NormPoolReLU(torch.autograd.Function):
    @staticmethod
    def forward(ctx, x, weight, bias, groups: int, eps: float):
        n, c, h, w = x.shape
        oh, ow = (h - 1) // 2 + 1, (w - 1) // 2 + 1
        w32, b32 = weight.detach().float().contiguous(), bias.detach().float().contiguous()
        y = torch.empty(n, c, oh, ow, dtype=x.dtype, memory_format=torch.channels_last)
        idx = torch.empty(n, c, oh, ow, dtype=torch.uint8, memory_format=torch.channels_last)
        mean, rstd = torch.empty(n, groups), torch.empty(n, groups)
        _launch("baku_gn_pool_relu_fwd", x.dtype, n, [x, w32, b32, y, idx, mean, rstd], h, w, c, groups, eps)
        ctx.save_for_backward(x, idx, w32, b32, mean, rstd)
        ctx.groups, ctx.param_dtype = groups, weight.dtype
        return y

    @staticmethod
    def backward(ctx, dy):
        x, idx, w32, b32, mean, rstd = ctx.saved_tensors
        n, c, h, w = x.shape
        dy = _cl(dy, x.dtype)
        dx = torch.empty_like(x, memory_format=torch.channels_last)
        dw_p, db_p = torch.empty(n, c), torch.empty(n, c)
        _launch("baku_gn_pool_relu_bwd", x.dtype, n, [dy, x, idx, w32, b32, mean, rstd, dx, dw_p, db_p], h, w, c,
                ctx.groups)
        return dx, dw_p.sum(0).to(ctx.param_dtype), db_p.sum(0).to(ctx.param_dtype), None, None


class _SpatialExpectation(torch.autograd.Function):
    @staticmethod
    def forward(ctx, x, gx, gy):
        n, k, h, w = x.shape
        out = torch.empty(n, k, 2)
        mx, inv = torch.empty(n, k), torch.empty(n, k)
        _launch("baku_spatial_softmax_fwd", x.dtype, n, [x, gx, gy, out, mx, inv], h * w, k)
        ctx.save_for_backward(x, gx, gy, out, mx, inv)
        return out

    @staticmethod
    def backward(ctx, dout):
        x, gx, gy, out, mx, inv = ctx.saved_tensors
        n, k, h, w = x.shape
        dout = dout.float().contiguous()
        dx = torch.empty_like(x, memory_format=torch.channels_last)
        _launch("baku_spatial_softmax_bwd", x.dtype, n, [dout, x, gx, gy, out, mx, inv, dx], h * w, k)
        return dx, None, None


def spatial_expectation(x: torch.Tensor) -> torch.Tensor:
    """Expected (x, y) in [-1, 1] under a softmax over each map's pixels: [N, K, H, W] -> fp32 [N, K, 2].

    The softmax is fp32 in both codes (bf16 over 121-256 positions loses the peak's sharpness)."""
    n, k, h, w = x.shape
    gy, gx = torch.meshgrid(torch.linspace(-1, 1, h, device=x.device), torch.linspace(-1, 1, w, device=x.device),
                            indexing="ij")
    if _kernel_input(x):
        return _SpatialExpectation.apply(x, gx.reshape(-1).contiguous(), gy.reshape(-1).contiguous())
    attn = torch.softmax(x.float().reshape(n, k, h * w), dim=-1)
    return torch.stack([(attn * gx.reshape(1, 1, -1)).sum(-1), (attn * gy.reshape(1, 1, -1)).sum(-1)], dim=-1)


def norm_act(x: torch.Tensor, norm: nn.GroupNorm, residual: torch.Tensor | None = None, relu: bool = True,
             film: tuple[torch.Tensor, torch.Tensor] | None = None) -> torch.Tensor:
    """``y = (1 + gamma) * act(norm(x) + residual) + beta``; x, residual [N, C, H, W]; film = (beta, gamma),
    each [N, C]; act = ReLU if ``relu``; returns [N, C, H, W]."""
    if fused_applies(x, norm) and (residual is None or residual.shape == x.shape):
        res = None if residual is None else _cl(residual, x.dtype)
        scale = shift = None
        if film is not None:
            scale = (1 + film[1].float()).contiguous()
            shift = film[0].float().contiguous()
        return _NormAct.apply(x, norm.weight, norm.bias, res, scale, shift, norm.num_groups, norm.eps, relu)
    y = norm(x)
    if residual is not None:
        y = y + residual
    if relu:
        y = F.relu(y)
    if film is not None:
        beta, gamma = film
        y = torch.addcmul(beta[:, :, None, None], y, 1 + gamma[:, :, None, None])
    return y


def norm_pool_relu(x: torch.Tensor, norm: nn.GroupNorm) -> torch.Tensor:
    """The ResNet stem after its conv: ReLU(MaxPool(3, stride 2, pad 1)(norm(x))); [N, C, H, W] ->
    [N, C, ceil(H/2), ceil(W/2)]."""
    if fused_applies(x, norm):
        return _NormPoolReLU.apply(x, norm.weight, norm.bias, norm.num_groups, norm.eps)
    # max commutes with the monotone ReLU, so pooling first is exact and ReLU touches a 4x smaller map
    return F.relu(F.max_pool2d(norm(x), 3, 2, 1))
