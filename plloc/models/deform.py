"""Deformable 3x3 convolution (DCNv1, no modulation) built on ``grid_sample``.

The offset layout follows torchvision's ``deform_conv2d``: for tap ``k`` of the 3x3
kernel (row-major), channel ``2k`` is the vertical offset ``dy`` and ``2k + 1`` the
horizontal offset ``dx``. Samples outside the input read as zero, and bilinear
interpolation uses integer pixel centres (``align_corners=True``), which reproduces
torchvision's behaviour without depending on it.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import nn


def deform_conv3x3(
    x: torch.Tensor, offset: torch.Tensor, weight: torch.Tensor, bf16_positions: bool = False
) -> torch.Tensor:
    """3x3 deformable convolution, stride 1, padding 1, no bias.

    Args:
        x: input, B x C x H x W.
        offset: B x 18 x H x W, (dy, dx) per tap, taps in row-major order.
        weight: Cout x C x 3 x 3.
        bf16_positions: round the sampling positions and grid coordinates to bf16, as plloc
            before 2026-12-20 did under autocast (a training diagnostic only; see
            ``plloc.models.upal.emulate_bf16_defects``).

    Returns:
        B x Cout x H x W.
    """
    b, c, h, w = x.shape
    # The sampling positions are fp32 whatever the values' dtype: in bf16 (autocast) a position
    # near pixel 100 rounds to a multiple of 0.5 px and a grid coordinate to 1/256 of the map.
    # Sampling a bf16 map reads it in fp32 (a small map here: 1/8 and 1/32 resolution).
    f32 = torch.float32
    off = offset.to(f32).view(b, 9, 2, h, w)
    ys = torch.arange(h, device=x.device, dtype=f32).view(1, 1, h, 1)
    xs = torch.arange(w, device=x.device, dtype=f32).view(1, 1, 1, w)
    k = torch.arange(9, device=x.device)
    ky = (k // 3 - 1).to(f32).view(1, 9, 1, 1)
    kx = (k % 3 - 1).to(f32).view(1, 9, 1, 1)
    py = ys + ky + off[:, :, 0]  # B x 9 x H x W
    px = xs + kx + off[:, :, 1]
    rnd = (lambda t: t.to(torch.bfloat16).to(f32)) if bf16_positions else (lambda t: t)  # noqa: E731
    py, px = rnd(py), rnd(px)
    # normalise to [-1, 1] with align_corners=True semantics
    # (bf16 rounded the product, then the difference: both roundings are reproduced)
    gx = rnd(rnd(px * (2.0 / max(w - 1, 1))) - 1.0)
    gy = rnd(rnd(py * (2.0 / max(h - 1, 1))) - 1.0)
    grid = torch.stack([gx, gy], dim=-1).reshape(b, 9 * h, w, 2)
    with torch.autocast(x.device.type, enabled=False):
        sampled = F.grid_sample(x.to(f32), grid, mode="bilinear", padding_mode="zeros", align_corners=True)
    sampled = sampled.to(x.dtype)  # the convolution below runs in the values' dtype, as before
    # B x C x (9H) x W -> B x (C*9) x H x W, matching weight.view(Cout, C*9)
    sampled = sampled.view(b, c * 9, h, w)
    return F.conv2d(sampled, weight.reshape(weight.shape[0], c * 9, 1, 1).to(sampled.dtype))


class DeformConv3x3(nn.Module):
    """Offset predictor + deformable 3x3 convolution (module names match UPAL/ALIKED)."""

    bf16_positions = False  # training diagnostic only (``emulate_bf16_defects``); not saved

    def __init__(self, in_channels: int, out_channels: int):
        super().__init__()
        self.offset_conv = nn.Conv2d(in_channels, 18, 3, padding=1, bias=True)
        self.regular_conv = nn.Conv2d(in_channels, out_channels, 3, padding=1, bias=False)
        self.folded_bias: torch.Tensor | None = None  # set by fold_bn (inference only)
        nn.init.zeros_(self.offset_conv.weight)
        nn.init.zeros_(self.offset_conv.bias)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        h, w = x.shape[-2:]
        max_offset = max(h, w) / 4.0
        offset = self.offset_conv(x).clamp(-max_offset, max_offset)
        out = deform_conv3x3(x, offset, self.regular_conv.weight, self.bf16_positions)
        if self.folded_bias is not None:
            out = out + self.folded_bias.view(1, -1, 1, 1).to(out.dtype)
        return out

    def fold_bn(self, bn: nn.BatchNorm2d) -> None:
        """Fold a following BatchNorm (eval statistics) into the weights and a bias."""
        scale = bn.weight.data / torch.sqrt(bn.running_var + bn.eps)
        self.regular_conv.weight.data = self.regular_conv.weight.data * scale.view(-1, 1, 1, 1)
        self.folded_bias = (bn.bias.data - bn.running_mean * scale).clone()
