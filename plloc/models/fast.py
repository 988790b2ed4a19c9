"""The fast model's distance-field head and its CPU inference path.

The paper's distance-field head runs two 3x3 convolutions of 64 channels on the
full-resolution, 128-channel normalised feature map Fn (70.8 GMAC at 800 x 800): on a CPU
without bf16 hardware it is 60 % of an extraction. The fast head never sees Fn:

* each of the encoder's four 32-channel parts is projected to ``width`` channels by a 1x1
  convolution *at the part's own resolution*, and the projections are upsampled (bilinear,
  align_corners=True, like the encoder's) and summed: the same as one 1x1 convolution of the
  concatenated, unnormalised 128-channel map, since both steps are linear;
* BatchNorm + ReLU, a 3x3 convolution of ``width`` channels, BatchNorm + ReLU, a 3x3
  convolution, ReLU and a 1x1 output: D = r * exp(-relu(y)), as the paper's head.

On the CPU inference path (``lazy_dense``) the score head's 128 -> 8 projection is moved to
the parts the same way (exact: it has no bias), so neither the score head nor the DF head
reads a full-resolution 128-channel map, and SDDH's few thousand samples of Fn are computed
from the parts when they are needed (``LazyFeatures``), bit for bit the values of the
materialised map up to float32 rounding. Only the full-resolution part x1 (32 channels) and
the 24-channel sum of the projections are built at full resolution.

Pixel coordinates here are integer pixel centres, as in ``plloc.models.upal``.
"""

from __future__ import annotations

import numpy as np
import torch
import torch.nn.functional as F
from torch import nn

DF_RADIUS = 5.0  # r: both heads predict the distance field in (0, r] pixels

WIDTH = 16


def _up(x: torch.Tensor, size) -> torch.Tensor:
    return F.interpolate(x, size=size, mode="bilinear", align_corners=True)


def _bn_affine(bn: nn.BatchNorm2d) -> tuple[torch.Tensor, torch.Tensor]:
    scale = bn.weight / torch.sqrt(bn.running_var + bn.eps)
    return scale, bn.bias - bn.running_mean * scale


class FastDistanceFieldBranch(nn.Module):
    """A distance-field head on the encoder's parts (see the module docstring).

    ``forward(parts, crop)``: ``parts`` the four B x 32 x h_k x w_k maps of
    ``Encoder.parts`` (full, 1/2, 1/8, 1/32 resolution of the padded image), ``crop`` the
    slice of the padded map that is the image. Returns y (B x 1 x H x W); the distance is
    ``DF_RADIUS * exp(-y)``.
    """

    def __init__(self, part_channels: int = 32, width: int = WIDTH):
        super().__init__()
        self.proj = nn.ModuleList(nn.Conv2d(part_channels, width, 1, bias=False) for _ in range(4))
        self.bn0 = nn.BatchNorm2d(width)
        self.conv1 = nn.Conv2d(width, width, 3, padding=1, bias=False)
        self.bn1 = nn.BatchNorm2d(width)
        self.conv2 = nn.Conv2d(width, width, 3, padding=1, bias=True)
        self.out = nn.Conv2d(width, 1, 1, bias=True)

    def project(self, parts: list[torch.Tensor]) -> torch.Tensor:
        size = parts[0].shape[-2:]
        z = self.proj[0](parts[0])
        for p, x in zip(self.proj[1:], parts[1:], strict=True):
            z = z + _up(p(x), size)
        return z

    def project_concat(self, feats: torch.Tensor) -> torch.Tensor:
        """The projections from the concatenated map F (B x 128 x H x W, not normalised): the
        same values as ``project`` on its parts (a 1x1 convolution commutes with upsampling)."""
        w = torch.cat([p.weight for p in self.proj], dim=1)  # width x 128 x 1 x 1
        return F.conv2d(feats, w)

    def head(self, z: torch.Tensor) -> torch.Tensor:
        """y from the summed projections (cropped to the image), BN0 not yet applied."""
        z = F.relu(self.bn0(z))
        z = F.relu(self.bn1(self.conv1(z)))
        z = F.relu(self.conv2(z))
        return F.relu(self.out(z))

    def forward(self, parts: list[torch.Tensor], crop=None) -> torch.Tensor:
        z = self.project(parts)
        return self.head(z if crop is None else z[crop])

    # ---- inference ----------------------------------------------------------------------
    def folded(self) -> dict:
        """Inference weights with both BatchNorms folded in (exact: BN0 follows a linear map
        and precedes the ReLU, BN1 follows conv1): per-part projections (with BN0's scale),
        BN0's shift, conv1 with BN1 folded, conv2, the output layer."""
        a0, s0 = _bn_affine(self.bn0)
        a1, s1 = _bn_affine(self.bn1)
        return {
            "proj": [p.weight.detach()[:, :, 0, 0] * a0[:, None] for p in self.proj],
            "shift0": s0.detach(),
            "w1": (self.conv1.weight * a1.view(-1, 1, 1, 1)).detach(),
            "b1": s1.detach(),
            "w2": self.conv2.weight.detach(),
            "b2": self.conv2.bias.detach(),
            "w3": self.out.weight.detach(),
            "b3": self.out.bias.detach(),
        }


class LazyFeatures:
    """Fn of one image, sampled on demand from the encoder's parts (CPU, float32).

    Stands in for the C x H x W map in ``SDDH.forward``: ``rows(idx)`` gives Fn at flat pixel
    indices of the H x W crop, ``bilinear(points)`` its bilinear samples at N x 2 (x, y)
    integer-centre points (zero outside the crop), both N x C float32 tensors.
    """

    def __init__(self, parts: list[torch.Tensor], top: int, left: int, h: int, w: int):
        def hwc(t: torch.Tensor) -> np.ndarray:
            return t[0].float().permute(1, 2, 0).contiguous().numpy()

        self.full = hwc(parts[0])
        self.lows = [hwc(p) for p in parts[1:]]
        self.top, self.left, self.h, self.w = top, left, h, w
        self.channels = self.full.shape[2] + sum(v.shape[2] for v in self.lows)
        self.shape = (self.channels, h, w)
        self.device = torch.device("cpu")
        self.dtype = torch.float32

    def rows(self, idx: torch.Tensor) -> torch.Tensor:
        from ._sample_core import lazy_fn_rows

        out = lazy_fn_rows(self.full, self.lows, self.top, self.left, self.w, idx.numpy())
        return torch.from_numpy(out)

    def bilinear(self, points: torch.Tensor) -> torch.Tensor:
        from ._sample_core import lazy_fn_bilinear

        pts = points.detach().float().numpy()
        out = lazy_fn_bilinear(self.full, self.lows, self.top, self.left, self.h, self.w, pts)
        return torch.from_numpy(out)


def _channels_last_conv(x: torch.Tensor, w: torch.Tensor, b: torch.Tensor | None, padding: int):
    return F.conv2d(x, w.to(x.dtype), None if b is None else b.to(x.dtype), padding=padding)


def lazy_dense(net, image: torch.Tensor, crop, top: int, left: int, bf16: bool):
    """CPU inference of a fast model on a padded B=1 image: (heatmap, LazyFeatures, y).

    ``net`` is a ``UPAL`` with a ``fast_distance_field_branch`` (after ``fused()``, which
    stores the folded weights as ``net._fast``). heatmap: 1 x 1 x Hp x Wp (padded; the
    caller crops it), y: 1 x 1 x H x W.
    """
    from ._sample_core import upsample_add

    parts = net.encoder_backbone.parts(image)
    folded = net._fast
    q = parts[0].shape[1]
    ws = net.keypoint_and_junction_branch.score_head[0].weight.detach()[:, :, 0, 0]  # 8 x 128
    ns = ws.shape[0]
    # per part: [score head's 8 rows; the DF head's projection], applied at its own resolution
    proj = []
    for k, x in enumerate(parts):
        wk = torch.cat([ws[:, k * q : (k + 1) * q], folded["proj"][k]], dim=0)  # (8 + width) x 32
        xk = x.float().permute(0, 2, 3, 1)  # B x h x w x 32 (a view for channels_last maps)
        proj.append((xk @ wk.T).contiguous())  # B x h x w x (8 + width)
    full = proj[0][0].numpy()
    out = np.empty_like(full)
    upsample_add(full, [p[0].numpy() for p in proj[1:]], out)
    z = torch.from_numpy(out)[None].permute(0, 3, 1, 2)  # 1 x C x Hp x Wp, channels_last
    # the score head after its first layer, on the padded map (as the materialised path), in
    # fp32 under autocast too: in bf16 strong corners round to a score of exactly 1.0
    with torch.autocast(device_type="cpu", enabled=False):
        x = torch.selu(z[:, :ns])
        for layer in net.keypoint_and_junction_branch.score_head[2:]:
            x = layer(x)
        heat = torch.sigmoid(x)
    # the DF head on the crop (its 3x3 layers zero-pad at the image border, as in training)
    d = z[crop][:, ns:]
    d = torch.relu_(d + folded["shift0"].view(1, -1, 1, 1))
    dt = torch.bfloat16 if bf16 else torch.float32
    d = d.to(dt).contiguous(memory_format=torch.channels_last)
    d = torch.relu_(_channels_last_conv(d, folded["w1"], folded["b1"], 1))
    d = torch.relu_(_channels_last_conv(d, folded["w2"], folded["b2"], 1))
    y = torch.relu_(_channels_last_conv(d, folded["w3"], folded["b3"], 0)).float()
    _, _, h, w = y.shape
    return heat, LazyFeatures(parts, top, left, h, w), y
