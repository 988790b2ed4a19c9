"""The UPAL network: ALIKED-n16 encoder, score head, DKD, SDDH and distance-field head.

Module and parameter names follow the official UPAL state dict so its checkpoint loads
strictly (see ``plloc.models.weights``). Pixel coordinates inside this module use
*integer pixel centres* (the top-left pixel centre is (0, 0)), which is what the
network's sampling ops need; ``plloc.extractor`` converts to plloc's public
convention (COLMAP, centre at +0.5) at the API boundary.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch
import torch.nn.functional as F
from torch import nn

from .deform import DeformConv3x3
from .fast import DF_RADIUS, FastDistanceFieldBranch, LazyFeatures, lazy_dense

# SDDH's GEMMs in bf16 when the feature map is bf16 (CPU inference)
SDDH_BF16_GEMM = True
# CPU inference (fp32 or bf16): upsampling, concatenation and normalisation of Fn in one numba pass
FUSED_NORMALIZE = True


def _c3(cin: int, cout: int, bias: bool = False) -> nn.Conv2d:
    return nn.Conv2d(cin, cout, 3, padding=1, bias=bias)


def _selu(x: torch.Tensor) -> torch.Tensor:
    """SELU, in place when no gradient is recorded: at full resolution every new buffer
    costs page faults on a CPU, more than the activation itself."""
    return torch.selu_(x) if not torch.is_grad_enabled() else F.selu(x)


_POINTWISE: dict = {}


def _pointwise_conv_ok(dtype: torch.dtype) -> bool:
    """Whether oneDNN's fused convolution + ReLU (``torch.ops.mkldnn._convolution_pointwise``,
    an internal op) runs here and equals conv2d + relu; checked once per dtype."""
    if dtype not in _POINTWISE:
        ok = False
        try:
            g = torch.Generator().manual_seed(0)
            x = torch.randn(1, 4, 6, 7, generator=g).to(dtype).contiguous(memory_format=torch.channels_last)
            w = torch.randn(3, 4, 3, 3, generator=g).to(dtype)
            b = torch.randn(3, generator=g).to(dtype)
            fused = torch.ops.mkldnn._convolution_pointwise(
                x, w, b, [1, 1], [1, 1], [1, 1], 1, "relu", [], ""
            )
            ref = F.relu(F.conv2d(x.float(), w.float(), b.float(), padding=1))
            tol = (0.03 if dtype == torch.bfloat16 else 1e-4) * float(ref.abs().max())
            ok = bool((fused.float() - ref).abs().max() <= tol)
        except (AttributeError, RuntimeError, NotImplementedError):
            ok = False
        _POINTWISE[dtype] = ok
    return _POINTWISE[dtype]


def _conv_relu(x: torch.Tensor, weight: torch.Tensor, bias: torch.Tensor, padding: int) -> torch.Tensor:
    """relu(conv2d(x)) (stride 1) as one oneDNN call, in x's dtype."""
    w = weight.to(x.dtype)
    b = bias.to(x.dtype)
    p = [padding, padding]
    return torch.ops.mkldnn._convolution_pointwise(x, w, b, p, [1, 1], [1, 1], 1, "relu", [], "")


def fold_bn(conv: nn.Conv2d, bn: nn.BatchNorm2d) -> nn.Conv2d:
    """A convolution equal to bn(conv(x)) in eval mode (BN statistics folded in)."""
    scale = bn.weight / torch.sqrt(bn.running_var + bn.eps)
    fused = nn.Conv2d(
        conv.in_channels, conv.out_channels, conv.kernel_size, conv.stride, conv.padding, bias=True
    )
    fused.weight.data = conv.weight.data * scale.view(-1, 1, 1, 1)
    bias = conv.bias.data if conv.bias is not None else torch.zeros_like(bn.running_mean)
    fused.bias.data = (bias - bn.running_mean) * scale + bn.bias
    return fused.to(conv.weight.device)


class ConvBlock(nn.Module):
    def __init__(self, cin: int, cout: int):
        super().__init__()
        self.conv1, self.bn1 = _c3(cin, cout), nn.BatchNorm2d(cout)
        self.conv2, self.bn2 = _c3(cout, cout), nn.BatchNorm2d(cout)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        x = _selu(self.bn1(self.conv1(x)))
        return _selu(self.bn2(self.conv2(x)))

    def fold(self) -> None:
        self.conv1, self.bn1 = fold_bn(self.conv1, self.bn1), nn.Identity()
        self.conv2, self.bn2 = fold_bn(self.conv2, self.bn2), nn.Identity()


class ResBlock(nn.Module):
    def __init__(self, cin: int, cout: int, deformable: bool):
        super().__init__()
        conv = DeformConv3x3 if deformable else _c3
        self.conv1, self.bn1 = conv(cin, cout), nn.BatchNorm2d(cout)
        self.conv2, self.bn2 = conv(cout, cout), nn.BatchNorm2d(cout)
        self.downsample = nn.Conv2d(cin, cout, 1, bias=True)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        out = _selu(self.bn1(self.conv1(x)))
        out = self.bn2(self.conv2(out))
        return _selu(out + self.downsample(x))

    def fold(self) -> None:
        for conv, bn in (("conv1", "bn1"), ("conv2", "bn2")):
            c, b = getattr(self, conv), getattr(self, bn)
            if isinstance(c, DeformConv3x3):
                c.fold_bn(b)
            else:
                setattr(self, conv, fold_bn(c, b))
            setattr(self, bn, nn.Identity())


class Encoder(nn.Module):
    """ALIKED-n16 backbone: four blocks and a 4 x 32-channel aggregation (128 ch)."""

    def __init__(self, dim: int = 128):
        super().__init__()
        self.block1 = ConvBlock(3, 16)
        self.block2 = ResBlock(16, 32, deformable=False)
        self.block3 = ResBlock(32, 64, deformable=True)
        self.block4 = ResBlock(64, 128, deformable=True)
        q = dim // 4
        self.conv1 = nn.Conv2d(16, q, 1, bias=False)
        self.conv2 = nn.Conv2d(32, q, 1, bias=False)
        self.conv3 = nn.Conv2d(64, q, 1, bias=False)
        self.conv4 = nn.Conv2d(128, q, 1, bias=False)

    def parts(self, image: torch.Tensor) -> list[torch.Tensor]:
        """The four 32-channel maps (full, 1/2, 1/8, 1/32 resolution) before upsampling."""
        x1 = self.block1(image)
        x2 = self.block2(F.avg_pool2d(x1, 2))
        x3 = self.block3(F.avg_pool2d(x2, 4))
        x4 = self.block4(F.avg_pool2d(x3, 4))
        return [
            _selu(c(x)) for c, x in ((self.conv1, x1), (self.conv2, x2), (self.conv3, x3), (self.conv4, x4))
        ]

    def normalized(self, image: torch.Tensor, bf16: bool) -> tuple[torch.Tensor, torch.Tensor]:
        """CPU inference: (Fn, ||F||) at once, the upsampling, concatenation and
        normalisation fused in one pass (``_sample_core.upsample_cat_normalize``) instead of
        five full-resolution buffers. Fn: B x 128 x H x W channels_last, bf16 when ``bf16``
        (autocast) else float32; norm: B x 1 x H x W float32."""
        from ._sample_core import upsample_cat_normalize

        parts = self.parts(image)
        b, _, h, w = parts[0].shape
        ctot = sum(p.shape[1] for p in parts)
        dtype = torch.bfloat16 if bf16 else torch.float32
        out = torch.empty((b, ctot, h, w), dtype=dtype, memory_format=torch.channels_last)
        norm = torch.empty((b, 1, h, w), dtype=torch.float32)

        def hwc(t):  # B x C x H x W -> B x H x W x C numpy (bf16 as its uint16 bits)
            t = t.permute(0, 2, 3, 1)
            return (
                t.contiguous().view(torch.int16).numpy().view(np.uint16) if bf16 else t.contiguous().numpy()
            )

        full = hwc(parts[0].to(dtype))
        lows = [p.float().permute(0, 2, 3, 1).contiguous().numpy() for p in parts[1:]]  # small maps
        ob = hwc(out)  # a view: out is channels_last, so its B x H x W x C permutation is contiguous
        for k in range(b):
            upsample_cat_normalize(full[k], [v[k] for v in lows], ob[k], norm[k, 0].numpy())
        return out, norm

    def forward(self, image: torch.Tensor) -> torch.Tensor:
        return concat_parts(self.parts(image))


def concat_parts(parts: list[torch.Tensor]) -> torch.Tensor:
    """F: the four parts upsampled to the first one's size (bilinear, align_corners=True)
    and concatenated (B x 128 x H x W, not normalised)."""
    size = parts[0].shape[-2:]
    ups = [F.interpolate(x, size=size, mode="bilinear", align_corners=True) for x in parts[1:]]
    return torch.cat([parts[0], *ups], dim=1)


def pad_to_stride(image: torch.Tensor, stride: int = 32):
    """(image replicate-padded to a multiple of ``stride`` on each side, centred; the slice of
    the padded map that is the image; its top and left offsets in pixels)."""
    h, w = image.shape[-2:]
    ph, pw = (stride - h % stride) % stride, (stride - w % stride) % stride
    top, left = ph // 2, pw // 2
    if ph or pw:
        image = F.pad(image, (left, pw - left, top, ph - top), mode="replicate")
    return image, (slice(None), slice(None), slice(top, top + h), slice(left, left + w)), top, left


class KeypointBranch(nn.Module):
    bf16_scores = False  # training diagnostic only (``emulate_bf16_defects``); not saved

    def __init__(self, dim: int = 128):
        super().__init__()
        self.score_head = nn.Sequential(
            nn.Conv2d(dim, 8, 1, bias=False),
            nn.SELU(),
            _c3(8, 4),
            nn.SELU(),
            _c3(4, 4),
            nn.SELU(),
            _c3(4, 1),
        )

    def forward(self, feats: torch.Tensor, scale: torch.Tensor | None = None) -> torch.Tensor:
        """Scores of a feature map; ``scale``: B x 1 x H x W per-pixel factors of ``feats``
        (given Fn and ||F||, the 128 -> 8 projection of F is ||F|| times that of Fn: it has
        no bias)."""
        # The 128 -> 8 projection runs in the compute dtype (bf16 under autocast); the
        # small 3x3 layers and the sigmoid run in fp32. In bf16 the scores of strong
        # corners round to exactly 1.0: plateaus that NMS keeps whole and soft-argmax
        # pulls onto one spot (76 % of 2048 keypoints on a 1536 x 1024 image had a
        # duplicate within 2 px before this).
        x = self.score_head[0](feats)
        # ``bf16_scores`` brings the defect back on purpose (``emulate_bf16_defects``)
        dt = torch.bfloat16 if self.bf16_scores else torch.float32
        with torch.autocast(device_type=x.device.type, dtype=torch.bfloat16, enabled=self.bf16_scores):
            x = x.to(dt) if scale is None else x.to(dt) * scale
            for layer in self.score_head[1:]:
                x = layer(x)
            return torch.sigmoid(x.to(dt)).float()


def bilinear_sample(feats: torch.Tensor, points: torch.Tensor) -> torch.Tensor:
    """Bilinear sampling of a C x H x W map at N x 2 (x, y) integer-centre pixels.

    Same values as ``grid_sample(align_corners=True, padding_mode="zeros")``, computed
    as a 4-corner gather on the H x W x C view: fast for channels_last maps and safe for
    bf16 (CPU ``grid_sample`` crashes on large bf16 channels_last inputs). Returns N x C
    float32.
    """
    c, h, w = feats.shape
    return _bilinear_gather(_hwc(feats), h, w, points)


def _hwc(feats: torch.Tensor) -> torch.Tensor:
    """C x H x W -> (H*W) x C: a view for channels_last maps, one copy otherwise."""
    c, h, w = feats.shape
    return feats.permute(1, 2, 0).reshape(h * w, c)


def _bilinear_gather(hwc: torch.Tensor, h: int, w: int, points: torch.Tensor) -> torch.Tensor:
    fast = hwc.device.type == "cpu" and hwc.dtype in (torch.float32, torch.bfloat16)
    if fast and not torch.is_grad_enabled():
        from ._sample_core import bilinear_rows  # same values, one read per element

        table = hwc.contiguous()
        bf16 = table.dtype == torch.bfloat16
        arr = table.view(torch.int16).numpy().view(np.uint16) if bf16 else table.numpy()
        return torch.from_numpy(bilinear_rows(arr, h, w, points.detach().float().numpy(), bf16))
    c = hwc.shape[1]
    x, y = points[:, 0].float(), points[:, 1].float()
    x0, y0 = x.floor(), y.floor()
    out = torch.zeros((points.shape[0], c), dtype=torch.float32, device=hwc.device)
    for dx in (0, 1):
        for dy in (0, 1):
            xi, yi = x0 + dx, y0 + dy
            wgt = (1 - (x - xi).abs()) * (1 - (y - yi).abs())
            inside = (xi >= 0) & (xi <= w - 1) & (yi >= 0) & (yi <= h - 1)
            idx = (yi.clamp(0, h - 1) * w + xi.clamp(0, w - 1)).long()
            out += hwc[idx].float() * (wgt * inside)[:, None]
    return out


class SDDH(nn.Module):
    """Sparse deformable descriptor head (K = 3, M sample positions)."""

    def __init__(self, dim: int = 128, num_samples: int = 16):
        super().__init__()
        self.num_samples = num_samples
        m2 = 2 * num_samples
        self.offset_conv = nn.Sequential(
            nn.Conv2d(dim, m2, 3, bias=True), nn.SELU(), nn.Conv2d(m2, m2, 1, bias=True)
        )
        self.sf_conv = nn.Conv2d(dim, dim, 1, bias=False)
        self.agg_weights = nn.Parameter(torch.randn(num_samples, dim, dim) * (1.0 / dim**0.5))

    def forward(self, feats: torch.Tensor, points: torch.Tensor) -> torch.Tensor:
        """Describe points of one image.

        Args:
            feats: C x H x W L2-normalised feature map (any float dtype; the sampled
                values are processed in float32).
            points: N x 2 (x, y) in integer-centre pixels of that map.

        Returns:
            N x C L2-normalised descriptors.
        """
        c, h, w = feats.shape
        n = points.shape[0]
        if n == 0:
            return torch.zeros((0, c), device=feats.device)
        lazy = not isinstance(feats, torch.Tensor)  # a fast model's LazyFeatures
        max_offset = max(h, w) / 4.0
        p = points.to(torch.float32)
        ix = torch.arange(3, device=feats.device)
        corner = (p.floor().long() - 1).clamp(min=0)
        cx = corner[:, 0].clamp(max=max(w - 4, 0))
        cy = corner[:, 1].clamp(max=max(h - 4, 0))
        rows = (cy[:, None] + ix[None]).clamp(max=h - 1)  # N x 3
        cols = (cx[:, None] + ix[None]).clamp(max=w - 1)
        # gather the 3x3 patches on the H*W x C view (contiguous rows for channels_last)
        hwc = None if lazy else _hwc(feats)
        flat = (rows[:, :, None] * w + cols[:, None, :]).reshape(-1)
        patch = feats.rows(flat) if lazy else hwc[flat].float()
        patch = patch.view(n, 3, 3, c).permute(0, 3, 1, 2)  # N x C x 3 x 3
        offset = self.offset_conv(patch).clamp(-max_offset, max_offset)  # N x 2M x 1 x 1
        offset = offset.view(n, 2, self.num_samples).permute(0, 2, 1).float()  # N x M x (dx, dy)
        pos = (p[:, None, :] + offset).reshape(n * self.num_samples, 2)
        sampled = feats.bilinear(pos) if lazy else _bilinear_gather(hwc, h, w, pos)  # (N*M) x C
        # sf_conv (1x1) and the aggregation einsum "ncm,mcd->nd" as two GEMMs; in bf16
        # when the map is bf16 (5x faster on AMX CPUs; descriptors within ~1e-3 cosine)
        wt = self.sf_conv.weight.view(c, c).T
        agg = self.agg_weights.reshape(-1, c)
        if (
            SDDH_BF16_GEMM
            and feats.dtype == torch.bfloat16
            and sampled.device.type == "cpu"
            and not torch.is_grad_enabled()
        ):
            from ._sample_core import to_bf16_bits

            sampled = torch.from_numpy(to_bf16_bits(sampled.numpy()).view(np.int16)).view(torch.bfloat16)
            wt, agg = wt.to(torch.bfloat16), agg.to(torch.bfloat16)
        else:
            wt, agg = wt.float(), agg.float()
        sampled = _selu(sampled @ wt)
        desc = sampled.view(n, self.num_samples * c) @ agg
        return F.normalize(desc.float(), p=2, dim=1)


class DistanceFieldBranch(nn.Sequential):
    def __init__(self, dim: int = 128):
        super().__init__(
            nn.Conv2d(dim, 64, 3, padding=1, bias=True),
            nn.ReLU(),
            nn.BatchNorm2d(64),
            nn.Conv2d(64, 64, 3, padding=1, bias=True),
            nn.ReLU(),
            nn.BatchNorm2d(64),
            nn.Conv2d(64, 1, 1, bias=True),
            nn.ReLU(),
        )

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        if torch.is_grad_enabled():
            return super().forward(x)
        if (
            getattr(self, "_fused", None) is not None
            and x.device.type == "cpu"
            and _pointwise_conv_ok(x.dtype)
        ):
            return self._forward_fused(x)
        # inference: the same layers with in-place activations and affine BN (fewer
        # full-resolution buffers); a BN folded into the 1x1 conv (``fold``) is an Identity
        for layer in self:
            if isinstance(layer, nn.ReLU):
                x = torch.relu_(x)
            elif isinstance(layer, nn.BatchNorm2d):
                scale = layer.weight / torch.sqrt(layer.running_var + layer.eps)
                shift = layer.bias - layer.running_mean * scale
                x = x.mul_(scale.view(1, -1, 1, 1).to(x.dtype)).add_(shift.view(1, -1, 1, 1).to(x.dtype))
            else:
                x = layer(x)
        return x

    def fold(self) -> None:
        """Fold the BN that feeds the 1x1 output conv into it (exact: no padding there).
        The first BN feeds a zero-padded 3x3 conv, so folding it would change the border."""
        bn, conv = self[5], self[6]
        scale = bn.weight / torch.sqrt(bn.running_var + bn.eps)
        shift = bn.bias - bn.running_mean * scale
        w = conv.weight.data.view(conv.out_channels, -1)
        conv.bias.data = conv.bias.data + w @ shift
        conv.weight.data = (w * scale[None]).view_as(conv.weight)
        self[5] = nn.Identity()
        # CPU fast path: BN1 folded into conv2 too (its zero padding restored on the border
        # rows and columns, recomputed exactly) and every ReLU fused into its convolution
        bn1, conv2 = self[2], self[3]
        a1 = bn1.weight / torch.sqrt(bn1.running_var + bn1.eps)
        s1 = bn1.bias - bn1.running_mean * a1
        w2f = conv2.weight.data * a1.view(1, -1, 1, 1)
        b2f = conv2.bias.data + (conv2.weight.data * s1.view(1, -1, 1, 1)).sum((1, 2, 3))
        self._fused = {"w2f": w2f.detach(), "b2f": b2f.detach(), "a1": a1.detach(), "s1": s1.detach()}

    def _forward_fused(self, x: torch.Tensor) -> torch.Tensor:
        f = self._fused
        dt = x.dtype
        conv1, conv2, conv3 = self[0], self[3], self[6]
        y = _conv_relu(x, conv1.weight, conv1.bias, 1)
        z = _conv_relu(y, f["w2f"], f["b2f"], 1)
        # border rows/columns: conv2 saw zeros there after BN1, not BN1(0): recompute them
        a1, s1 = f["a1"].view(1, -1, 1, 1).to(dt), f["s1"].view(1, -1, 1, 1).to(dt)
        w2, b2 = conv2.weight.to(dt), conv2.bias.to(dt)
        for sl, take in (
            ((slice(None), slice(None), slice(0, 2), slice(None)), (slice(None), slice(None), slice(0, 1))),
            (
                (slice(None), slice(None), slice(-2, None), slice(None)),
                (slice(None), slice(None), slice(-1, None)),
            ),
            ((slice(None), slice(None), slice(None), slice(0, 2)), (Ellipsis, slice(0, 1))),
            ((slice(None), slice(None), slice(None), slice(-2, None)), (Ellipsis, slice(-1, None))),
        ):
            exact = torch.relu_(F.conv2d(y[sl] * a1 + s1, w2, b2, padding=1))
            z[sl][take] = exact[take]
        return _conv_relu(z, conv3.weight, conv3.bias, 0)


@dataclass
class DenseOutput:
    """Dense network outputs, all cropped to the input size H x W.

    heatmap: B x 1 x H x W keypoint scores in [0, 1] (float32).
    features: B x 128 x H x W L2-normalised feature map (Fn), in the compute dtype
        (bf16 under autocast) and memory layout of the forward pass; for a fast model on
        the CPU inference path, a ``fast.LazyFeatures`` (B = 1) that SDDH samples the same
        values from without building the map.
    distance_field: B x 1 x H x W distance to the nearest line in pixels, (0, 5],
        or None for point-only checkpoints (ALIKED).
    """

    heatmap: torch.Tensor
    features: torch.Tensor | LazyFeatures
    distance_field: torch.Tensor | None


class UPAL(nn.Module):
    """UPAL point-line network (788,397 parameters with the DF head, M = 16).

    ``num_samples=32`` and ``with_distance_field=False`` give ALIKED-n32's point branch;
    ``fast_distance_field=True`` (with ``with_distance_field=False``) the fast model: the same
    point branch with ``fast.FastDistanceFieldBranch`` as its distance-field head.
    """

    def __init__(
        self,
        num_samples: int = 16,
        with_distance_field: bool = True,
        dim: int = 128,
        fast_distance_field: bool = False,
    ):
        super().__init__()
        if with_distance_field and fast_distance_field:
            raise ValueError("A UPAL network has one distance-field head: the paper's or the fast one.")
        self.encoder_backbone = Encoder(dim)
        self.keypoint_and_junction_branch = KeypointBranch(dim)
        self.descriptor_branch = SDDH(dim, num_samples)
        self.distance_field_branch = DistanceFieldBranch(dim) if with_distance_field else None
        self.fast_distance_field_branch = FastDistanceFieldBranch(dim // 4) if fast_distance_field else None

    @property
    def has_distance_field(self) -> bool:
        return self.distance_field_branch is not None or self.fast_distance_field_branch is not None

    @property
    def is_fast(self) -> bool:
        return self.fast_distance_field_branch is not None

    def fused(self) -> UPAL:
        """A copy for inference with every BatchNorm that follows a convolution folded into
        it (eval statistics; same outputs up to rounding). Not for training."""
        import copy

        net = copy.deepcopy(self).eval()
        for block in (net.encoder_backbone.block1, net.encoder_backbone.block2,
                      net.encoder_backbone.block3, net.encoder_backbone.block4):  # fmt: skip
            block.fold()
        if net.distance_field_branch is not None:
            net.distance_field_branch.fold()
        if net.fast_distance_field_branch is not None:
            net._fast = net.fast_distance_field_branch.folded()
        for p in net.parameters():
            p.requires_grad_(False)
        return net

    def forward_dense(self, image: torch.Tensor) -> DenseOutput:
        """Run the encoder and dense heads.

        Args:
            image: B x 3 x H x W RGB in [0, 1] (B x 1 x H x W is repeated to 3 channels).
        """
        if image.shape[1] == 1:
            image = image.expand(-1, 3, -1, -1)
        image, crop, top, left = pad_to_stride(image)
        bf16 = torch.is_autocast_enabled("cpu") and torch.get_autocast_dtype("cpu") == torch.bfloat16
        fused = (
            FUSED_NORMALIZE
            and not torch.is_grad_enabled()
            and image.device.type == "cpu"
            and (bf16 or (image.dtype == torch.float32 and not torch.is_autocast_enabled("cpu")))
        )
        if self.is_fast:
            return self._forward_dense_fast(image, crop, top, left, bf16, fused)
        if fused:  # CPU inference (fp32 or bf16): Fn and its norm in one pass; heat from Fn x norm
            fn_full, norm = self.encoder_backbone.normalized(image, bf16)
            heat = self.keypoint_and_junction_branch(fn_full, scale=norm)
            fn = fn_full[crop]
        else:
            feats = self.encoder_backbone(image)
            heat = self.keypoint_and_junction_branch(feats)
            # Fn stays in the compute dtype and memory layout: converting the 128-channel
            # full-resolution map costs more than the whole encoder on a CPU.
            if torch.is_grad_enabled():
                fn = F.normalize(feats[crop], p=2, dim=1)
            else:  # the same values, divided in place (feats is not used again)
                fn = feats[crop]
                fn = fn.div_(torch.linalg.vector_norm(fn, dim=1, keepdim=True).clamp_min_(1e-12))
        heat = heat[crop].float()
        df = None
        if self.distance_field_branch is not None:
            y = self.distance_field_branch(fn).float()
            df = DF_RADIUS * torch.exp(-y)
        return DenseOutput(heatmap=heat, features=fn, distance_field=df)

    def _forward_dense_fast(self, image, crop, top: int, left: int, bf16: bool, fused: bool) -> DenseOutput:
        """The fast model: lazily sampled Fn on the CPU inference path (after ``fused()``),
        else the same values through the materialised map (training, GPU, batches)."""
        if fused and image.shape[0] == 1 and getattr(self, "_fast", None) is not None:
            heat, feats, y = lazy_dense(self, image, crop, top, left, bf16)
            df = DF_RADIUS * torch.exp(-y)
            return DenseOutput(heatmap=heat[crop].float(), features=feats, distance_field=df)
        parts = self.encoder_backbone.parts(image)
        full = concat_parts(parts)
        heat = self.keypoint_and_junction_branch(full)[crop].float()
        fn = F.normalize(full[crop], p=2, dim=1)
        y = self.fast_distance_field_branch(parts, crop).float()
        return DenseOutput(heatmap=heat, features=fn, distance_field=DF_RADIUS * torch.exp(-y))


def emulate_bf16_defects(net: nn.Module, on: bool = True) -> None:
    """Reproduce, on purpose, the two bf16 defects that stages 1-3 of the shipped weights were
    trained with (a training diagnostic, ``emulate_bf16_defects`` in the training config; never
    used at inference): the score head's 3x3 layers and sigmoid in bf16, which round strong
    corners to exactly 1.0, and the deformable convolutions' sampling positions in bf16 (a
    multiple of 0.5 px near pixel 100). Both apply whatever the autocast state. The flags are
    plain attributes, not in the state dict, so a checkpoint never carries them."""
    for m in net.modules():
        if isinstance(m, KeypointBranch):
            m.bf16_scores = on
        elif isinstance(m, DeformConv3x3):
            m.bf16_positions = on


def _max_pool(x: torch.Tensor, radius: int) -> torch.Tensor:
    # separable (2r+1)^2 max filter: same result as max_pool2d, ~3x cheaper on a CPU
    k = 2 * radius + 1
    x = F.max_pool2d(x, kernel_size=(1, k), stride=1, padding=(0, radius))
    return F.max_pool2d(x, kernel_size=(k, 1), stride=1, padding=(radius, 0))


def simple_nms(scores: torch.Tensor, radius: int) -> torch.Tensor:
    """SuperPoint-style non-maximum suppression on B x 1 x H x W scores."""
    zeros = torch.zeros_like(scores)
    max_mask = scores == _max_pool(scores, radius)
    for _ in range(2):
        supp_mask = _max_pool(max_mask.float(), radius) > 0
        supp_scores = torch.where(supp_mask, zeros, scores)
        new_max = supp_scores == _max_pool(supp_scores, radius)
        max_mask = max_mask | (new_max & ~supp_mask)
    return torch.where(max_mask, scores, zeros)


def nms_cells(
    heatmap: torch.Tensor, max_keypoints: int, radius: int, threshold: float = 0.0, fast_nms: bool = True
) -> tuple[torch.Tensor, torch.Tensor]:
    """DKD's detection: rows and columns of the highest NMS maxima of a 1 x H x W heatmap
    (at least ``radius`` px from the border, score above ``threshold``), best first."""
    _, h, w = heatmap.shape
    if heatmap.device.type == "cpu" and fast_nms:
        from ._nms_core import topk_nms  # the same top-k maxima, several times faster here

        h32 = heatmap[0].detach().float().contiguous().numpy()
        nms = torch.from_numpy(topk_nms(h32, radius, max_keypoints, radius))
    else:
        nms = simple_nms(heatmap[None].detach(), radius)[0, 0]
    nms[:radius], nms[h - radius :] = 0, 0
    nms[:, :radius], nms[:, w - radius :] = 0, 0
    flat = nms.reshape(-1)
    top = torch.topk(flat, min(max_keypoints, flat.numel()))
    idx = top.indices[top.values > threshold]
    return idx // w, idx % w


def window_patches(
    heatmap: torch.Tensor, rows: torch.Tensor, cols: torch.Tensor, radius: int
) -> torch.Tensor:
    """The (2r+1)^2 values of a 1 x H x W heatmap around each given cell (at least
    ``radius`` px from the border), row-major: N x (2r+1)^2."""
    ks = 2 * radius + 1
    r = torch.arange(-radius, radius + 1, device=heatmap.device)
    pr = (rows[:, None, None] + r[None, :, None]).expand(-1, ks, ks)
    pc = (cols[:, None, None] + r[None, None, :]).expand(-1, ks, ks)
    return heatmap[0][pr, pc].reshape(-1, ks * ks)


def soft_argmax_at(
    heatmap: torch.Tensor, rows: torch.Tensor, cols: torch.Tensor, radius: int, temperature: float = 0.1
) -> tuple[torch.Tensor, torch.Tensor]:
    """DKD's sub-pixel refinement: the soft-argmax of a 1 x H x W heatmap in the
    (2r+1)^2 windows centred on the given cells (at least ``radius`` px from the border).
    Returns keypoints N x 2 (x, y, integer pixel centres; differentiable in the heatmap)
    and their dispersity N."""
    patch = window_patches(heatmap, rows, cols, radius)  # N x ks^2
    r = torch.arange(-radius, radius + 1, device=heatmap.device)
    grid = torch.stack(torch.meshgrid(r, r, indexing="ij"), dim=-1).reshape(-1, 2).flip(-1)
    grid = grid.to(patch.dtype)  # (dx, dy) per window cell
    wts = torch.exp((patch - patch.max(dim=1, keepdim=True).values.detach()) / temperature)
    wsum = wts.sum(dim=1, keepdim=True)
    offset = wts @ grid / wsum
    disp = (wts * (((grid[None] - offset[:, None]) / radius) ** 2).sum(-1)).sum(1) / wsum[:, 0]
    kpts = torch.stack([cols, rows], dim=1).to(patch.dtype) + offset
    return kpts, disp


def dkd(
    heatmap: torch.Tensor,
    max_keypoints: int,
    radius: int = 3,
    threshold: float = 0.0,
    temperature: float = 0.1,
    fast_nms: bool = True,
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Differentiable keypoint detection on one heatmap (1 x H x W).

    Returns keypoints N x 2 (x, y, integer pixel centres), scores N, dispersity N,
    sorted by decreasing NMS score. ``fast_nms``: on a CPU, the numba NMS that gives the
    same top keypoints (``_nms_core.topk_nms``); False runs ``simple_nms``.
    """
    _, h, w = heatmap.shape
    rows, cols = nms_cells(heatmap, max_keypoints, radius, threshold, fast_nms)
    if rows.numel() == 0:
        z = heatmap.new_zeros((0,))
        return heatmap.new_zeros((0, 2)), z, z
    kpts, disp = soft_argmax_at(heatmap, rows, cols, radius, temperature)
    kpn = kpts / kpts.new_tensor([max(w - 1, 1), max(h - 1, 1)]) * 2 - 1
    scores = F.grid_sample(heatmap[None], kpn.view(1, 1, -1, 2), mode="bilinear", align_corners=True)
    return kpts, scores.view(-1), disp
