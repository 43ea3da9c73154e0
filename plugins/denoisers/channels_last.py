"""The U-Net's GroupNorm and attention output for volumes that stay channels-last on CUDA.

Compiled by inductor, ``nn.GroupNorm`` views a channels-last (NDHWC) volume as
[B, groups, -1], which copies it channels-first: the SiLU and dropout after it then run
channels-first, and the next convolution gets a second, strided copy (one fused kernel of 9.6
ms in a paper-preset residual block's training step on an H100, which took 31.7 ms so against
17.7 with :class:`GroupNorm`; docs/benchmarks.md). :class:`GroupNorm` computes the same
function from per-channel moments, reductions over the cells with the channels innermost, so
nothing changes layout; on any other input, and always on a CPU, it is ``nn.GroupNorm``, with
the same parameters and state-dict keys.
"""

from __future__ import annotations

import torch
from torch import nn


def is_ndhwc(x: torch.Tensor) -> bool:
    """True for a 5-D tensor laid out NDHWC (and not also NCDHW, as 1-channel ones are)."""
    return (
        x.dim() == 5
        and x.is_contiguous(memory_format=torch.channels_last_3d)
        and not x.is_contiguous()
    )


def cuda_channels_last(x: torch.Tensor) -> bool:
    """True for a CUDA tensor that :func:`is_ndhwc`."""
    return x.device.type == "cuda" and is_ndhwc(x)


def group_norm_from_moments(
    x: torch.Tensor, groups: int, weight: torch.Tensor, bias: torch.Tensor, eps: float
) -> torch.Tensor:
    """``F.group_norm`` computed from each channel's mean and variance over the cells.

    A group's variance is the mean of its channels' variances plus the variance of their
    means (all channels count the same cells), so nothing cancels as in E[x^2] - E[x]^2.
    The arithmetic is float32 or wider, as autocast runs GroupNorm.

    :param x: [B, C, D, H, W]. :param weight: [C]. :param bias: [C].
    :returns: [B, C, D, H, W] in ``x``'s layout and the dtype ``F.group_norm`` gives: float32
        for a bf16 ``x`` with float32 weights (under autocast), else ``x``'s.
    """
    b, c = x.shape[:2]
    dtype = torch.promote_types(x.dtype, weight.dtype)
    xf = x.to(torch.promote_types(dtype, torch.float32))
    var, mean = torch.var_mean(xf, dim=(2, 3, 4), correction=0)  # [B, C]
    var, mean = var.view(b, groups, -1), mean.view(b, groups, -1)
    group_mean = mean.mean(-1, keepdim=True)
    group_var = var.mean(-1, keepdim=True) + (mean - group_mean).square().mean(-1, keepdim=True)
    scale = torch.rsqrt(group_var + eps) * weight.to(xf.dtype).view(groups, -1)  # [B, G, C/G]
    shift = bias.to(xf.dtype).view(groups, -1) - group_mean * scale
    scale, shift = scale.reshape(b, c, 1, 1, 1), shift.reshape(b, c, 1, 1, 1)
    return (xf * scale + shift).to(dtype)


class GroupNorm(nn.GroupNorm):
    """``nn.GroupNorm`` that normalises a channels-last CUDA volume from per-channel moments
    (:func:`group_norm_from_moments`); any other input goes to ``nn.GroupNorm``."""

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        if not (cuda_channels_last(x) and self.affine):
            return super().forward(x)
        return group_norm_from_moments(x, self.num_groups, self.weight, self.bias, self.eps)


def heads_to_volume(y: torch.Tensor, shape: torch.Size, channels_last: bool) -> torch.Tensor:
    """Attention output per head back as a volume, channel ``head * C/heads + i``.

    :param y: [B, heads, N, C / heads], N the cells in D, H, W order.
    :param shape: the volume's [B, C, D, H, W].
    :param channels_last: lay the volume out NDHWC (a copy in token order) rather than NCDHW.
    """
    if not channels_last:
        return y.transpose(-1, -2).reshape(shape)
    b, c, d, h, w = shape
    return y.transpose(1, 2).reshape(b, d, h, w, c).permute(0, 4, 1, 2, 3)
