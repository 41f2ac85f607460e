"""GroupNorm with a faster CPU backward for channels-last bf16 activations.

Where ``baku.kernels`` is available (the default on CPU), the encoder's GroupNorms run as fused
kernels instead (``baku.models.fused_layers``); this module is the path without them.

Same module, parameters and forward as ``nn.GroupNorm``. Only the backward differs, and only
where it measured faster: CPU, bf16, channels-last, large feature maps (the ResNet stem and
layer1). There torch's ``native_group_norm_backward`` walks channels-last memory slowly; the
same gradient from a few dense whole-tensor ops measured, forward + backward on our 2-core Xeon
(glibc set to retain memory, see ``baku.train.memory``): [128, 64, 64, 64] 117 -> 81 ms,
[128, 64, 32, 32] 31 -> 16 ms, but [128, 128, 16, 16] 4.7 -> 12.6 ms, hence ``MIN_HW``.
Everywhere else it is ``F.group_norm`` unchanged.

The gradient is the standard one: with x_hat = (x - mu) * rstd per (sample, group),
    dx = rstd * w * dy + b_g * x + c_g,
where b_g, c_g are per (sample, group) constants from ds = sum_hw dy * x and db = sum_hw dy per
(sample, channel), exactly as torch's CPU kernel computes them. ds comes from a batched matmul
(AMX-fast, fp32 accumulation, bf16 output), so dw carries ~0.5% relative error when a group's
mean is large against its spread: bf16-sized noise, used only under bf16 autocast.
"""

from __future__ import annotations

import torch
import torch.nn as nn
import torch.nn.functional as F

#: Smallest H*W for which the fast backward is used (measured crossover lies between 256 and 1024).
MIN_HW = 1024


class _GroupNormCL(torch.autograd.Function):
    @staticmethod
    def forward(ctx, x: torch.Tensor, weight: torch.Tensor, bias: torch.Tensor, groups: int, eps: float):
        n, c, h, w = x.shape
        y, mean, rstd = torch.ops.aten.native_group_norm(x, weight, bias, n, c, h * w, groups, eps)
        ctx.save_for_backward(x, weight, mean, rstd)  # mean, rstd: fp32 [N, G]
        ctx.groups = groups
        return y

    @staticmethod
    def backward(ctx, dy: torch.Tensor):
        x, weight, mean, rstd = ctx.saved_tensors
        n, c, h, w = x.shape
        g, hw = ctx.groups, h * w
        cg = c // g
        # channels-last storage is [N, H, W, C]: these are views, no copies.
        xv = x.permute(0, 2, 3, 1).reshape(n, hw, c)
        dyv = dy.permute(0, 2, 3, 1).reshape(n, hw, c)
        ds = torch.bmm(dyv.transpose(1, 2), xv).diagonal(dim1=1, dim2=2).float()  # [N, C]
        db = dyv.sum(1).float()  # [N, C]; a bf16 sum accumulates in fp32 (dtype= would copy dy first)
        mean_c = mean.repeat_interleave(cg, 1)
        rstd_c = rstd.repeat_interleave(cg, 1)
        dweight = ((ds - db * mean_c) * rstd_c).sum(0)
        dbias = db.sum(0)
        wg = weight.float().view(1, g, cg)
        dsg = (ds.view(n, g, cg) * wg).sum(-1)  # [N, G]
        dbg = (db.view(n, g, cg) * wg).sum(-1)
        s = 1.0 / (cg * hw)
        bcoef = (dbg * mean - dsg) * rstd.pow(3) * s
        ccoef = -bcoef * mean - dbg * rstd * s
        a = (rstd.view(n, g, 1) * wg).reshape(n, 1, c).to(x.dtype)
        bc = bcoef.repeat_interleave(cg, 1).view(n, 1, c).to(x.dtype)
        cc = ccoef.repeat_interleave(cg, 1).view(n, 1, c).to(x.dtype)
        dx = torch.addcmul(torch.addcmul(cc, dyv, a), xv, bc)  # [N, HW, C] = channels-last [N, C, H, W]
        return dx.view(n, h, w, c).permute(0, 3, 1, 2), dweight.to(weight.dtype), dbias.to(weight.dtype), None, None


def fast_backward_applies(x: torch.Tensor) -> bool:
    """True where the custom backward measured faster than torch's (see the module docstring)."""
    return (x.device.type == "cpu" and x.dtype == torch.bfloat16 and x.dim() == 4 and torch.is_grad_enabled()
            and x.shape[2] * x.shape[3] >= MIN_HW and x.shape[1] > 1
            and x.is_contiguous(memory_format=torch.channels_last) and not x.is_contiguous())


class GroupNorm(nn.GroupNorm):
    """``nn.GroupNorm`` (same state dict) with the faster channels-last bf16 backward on CPU."""

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        if self.affine and fast_backward_applies(x):
            return _GroupNormCL.apply(x, self.weight, self.bias, self.num_groups, self.eps)
        return F.group_norm(x, self.num_groups, self.weight, self.bias, self.eps)
