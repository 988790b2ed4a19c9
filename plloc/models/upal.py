"""The UPAL network: ALIKED-n16 encoder, score head, DKD, SDDH and distance-field head.

Module and parameter names follow the official UPAL state dict so its checkpoint loads
strictly (see ``plloc.models.weights``). Pixel coordinates inside this module use
*integer pixel centres* (the top-left pixel centre is (0, 0)), which is what the
network's sampling ops need; ``plloc.extractor`` converts to plloc's public
convention (COLMAP, centre at +0.5) at the API boundary.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
import torch.nn.functional as F
from torch import nn

from .deform import DeformConv3x3

DF_RADIUS = 5.0  # r: the distance field is predicted in (0, r] pixels


def _c3(cin: int, cout: int, bias: bool = False) -> nn.Conv2d:
    return nn.Conv2d(cin, cout, 3, padding=1, bias=bias)


class ConvBlock(nn.Module):
    def __init__(self, cin: int, cout: int):
        super().__init__()
        self.conv1, self.bn1 = _c3(cin, cout), nn.BatchNorm2d(cout)
        self.conv2, self.bn2 = _c3(cout, cout), nn.BatchNorm2d(cout)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        x = F.selu(self.bn1(self.conv1(x)))
        return F.selu(self.bn2(self.conv2(x)))


class ResBlock(nn.Module):
    def __init__(self, cin: int, cout: int, deformable: bool):
        super().__init__()
        conv = DeformConv3x3 if deformable else _c3
        self.conv1, self.bn1 = conv(cin, cout), nn.BatchNorm2d(cout)
        self.conv2, self.bn2 = conv(cout, cout), nn.BatchNorm2d(cout)
        self.downsample = nn.Conv2d(cin, cout, 1, bias=True)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        out = F.selu(self.bn1(self.conv1(x)))
        out = self.bn2(self.conv2(out))
        return F.selu(out + self.downsample(x))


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

    def forward(self, image: torch.Tensor) -> torch.Tensor:
        x1 = self.block1(image)
        x2 = self.block2(F.avg_pool2d(x1, 2))
        x3 = self.block3(F.avg_pool2d(x2, 4))
        x4 = self.block4(F.avg_pool2d(x3, 4))
        size = x1.shape[-2:]

        def up(x: torch.Tensor) -> torch.Tensor:
            return F.interpolate(x, size=size, mode="bilinear", align_corners=True)

        return torch.cat(
            [
                F.selu(self.conv1(x1)),
                up(F.selu(self.conv2(x2))),
                up(F.selu(self.conv3(x3))),
                up(F.selu(self.conv4(x4))),
            ],
            dim=1,
        )


class KeypointBranch(nn.Module):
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

    def forward(self, feats: torch.Tensor) -> torch.Tensor:
        # The 128 -> 8 projection runs in the compute dtype (bf16 under autocast); the
        # small 3x3 layers and the sigmoid run in fp32. In bf16 the scores of strong
        # corners round to exactly 1.0: plateaus that NMS keeps whole and soft-argmax
        # pulls onto one spot (76 % of 2048 keypoints on a 1536 x 1024 image had a
        # duplicate within 2 px before this).
        x = self.score_head[0](feats)
        with torch.autocast(device_type=x.device.type, enabled=False):
            x = x.float()
            for layer in self.score_head[1:]:
                x = layer(x)
            return torch.sigmoid(x)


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
        max_offset = max(h, w) / 4.0
        p = points.to(torch.float32)
        ix = torch.arange(3, device=feats.device)
        corner = (p.floor().long() - 1).clamp(min=0)
        cx = corner[:, 0].clamp(max=max(w - 4, 0))
        cy = corner[:, 1].clamp(max=max(h - 4, 0))
        rows = (cy[:, None] + ix[None]).clamp(max=h - 1)  # N x 3
        cols = (cx[:, None] + ix[None]).clamp(max=w - 1)
        # gather the 3x3 patches on the H*W x C view (contiguous rows for channels_last)
        hwc = _hwc(feats)
        flat = (rows[:, :, None] * w + cols[:, None, :]).reshape(-1)
        patch = hwc[flat].float().view(n, 3, 3, c).permute(0, 3, 1, 2)  # N x C x 3 x 3
        offset = self.offset_conv(patch).clamp(-max_offset, max_offset)  # N x 2M x 1 x 1
        offset = offset.view(n, 2, self.num_samples).permute(0, 2, 1).float()  # N x M x (dx, dy)
        pos = (p[:, None, :] + offset).reshape(n * self.num_samples, 2)
        sampled = _bilinear_gather(hwc, h, w, pos)  # (N*M) x C
        # sf_conv (1x1) and the aggregation einsum "ncm,mcd->nd" as two GEMMs
        sampled = F.selu(sampled @ self.sf_conv.weight.view(c, c).float().T)
        desc = sampled.view(n, self.num_samples * c) @ self.agg_weights.float().reshape(-1, c)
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


@dataclass
class DenseOutput:
    """Dense network outputs, all cropped to the input size H x W.

    heatmap: B x 1 x H x W keypoint scores in [0, 1] (float32).
    features: B x 128 x H x W L2-normalised feature map (Fn), in the compute dtype
        (bf16 under autocast) and memory layout of the forward pass.
    distance_field: B x 1 x H x W distance to the nearest line in pixels, (0, 5],
        or None for point-only checkpoints (ALIKED).
    """

    heatmap: torch.Tensor
    features: torch.Tensor
    distance_field: torch.Tensor | None


class UPAL(nn.Module):
    """UPAL point-line network (788,397 parameters with the DF head, M = 16).

    ``num_samples=32`` and ``with_distance_field=False`` give ALIKED-n32's point branch.
    """

    def __init__(self, num_samples: int = 16, with_distance_field: bool = True, dim: int = 128):
        super().__init__()
        self.encoder_backbone = Encoder(dim)
        self.keypoint_and_junction_branch = KeypointBranch(dim)
        self.descriptor_branch = SDDH(dim, num_samples)
        self.distance_field_branch = DistanceFieldBranch(dim) if with_distance_field else None

    @property
    def has_distance_field(self) -> bool:
        return self.distance_field_branch is not None

    def forward_dense(self, image: torch.Tensor) -> DenseOutput:
        """Run the encoder and dense heads.

        Args:
            image: B x 3 x H x W RGB in [0, 1] (B x 1 x H x W is repeated to 3 channels).
        """
        if image.shape[1] == 1:
            image = image.expand(-1, 3, -1, -1)
        h, w = image.shape[-2:]
        ph, pw = (32 - h % 32) % 32, (32 - w % 32) % 32
        top, left = ph // 2, pw // 2
        if ph or pw:
            image = F.pad(image, (left, pw - left, top, ph - top), mode="replicate")
        feats = self.encoder_backbone(image)
        heat = self.keypoint_and_junction_branch(feats)
        crop = (slice(None), slice(None), slice(top, top + h), slice(left, left + w))
        # Fn stays in the compute dtype and memory layout: converting the 128-channel
        # full-resolution map costs more than the whole encoder on a CPU.
        fn = F.normalize(feats[crop], p=2, dim=1)
        heat = heat[crop].float()
        df = None
        if self.distance_field_branch is not None:
            y = self.distance_field_branch(fn).float()
            df = DF_RADIUS * torch.exp(-y)
        return DenseOutput(heatmap=heat, features=fn, distance_field=df)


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


def dkd(
    heatmap: torch.Tensor,
    max_keypoints: int,
    radius: int = 3,
    threshold: float = 0.0,
    temperature: float = 0.1,
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Differentiable keypoint detection on one heatmap (1 x H x W).

    Returns keypoints N x 2 (x, y, integer pixel centres), scores N, dispersity N,
    sorted by decreasing NMS score.
    """
    _, h, w = heatmap.shape
    nms = simple_nms(heatmap[None].detach(), radius)[0, 0]
    nms[:radius], nms[h - radius :] = 0, 0
    nms[:, :radius], nms[:, w - radius :] = 0, 0
    flat = nms.reshape(-1)
    k = min(max_keypoints, flat.numel())
    top = torch.topk(flat, k)
    idx = top.indices[top.values > threshold]
    if idx.numel() == 0:
        z = heatmap.new_zeros((0,))
        return heatmap.new_zeros((0, 2)), z, z
    ks = 2 * radius + 1
    r = torch.arange(-radius, radius + 1, device=heatmap.device)
    rows, cols = idx // w, idx % w
    pr = (rows[:, None, None] + r[None, :, None]).expand(-1, ks, ks)
    pc = (cols[:, None, None] + r[None, None, :]).expand(-1, ks, ks)
    patch = heatmap[0][pr, pc].reshape(-1, ks * ks)  # N x ks^2 (inside: borders are zeroed)
    grid = torch.stack(torch.meshgrid(r, r, indexing="ij"), dim=-1).reshape(-1, 2).flip(-1)
    grid = grid.to(patch.dtype)  # (dx, dy) per window cell
    wts = torch.exp((patch - patch.max(dim=1, keepdim=True).values.detach()) / temperature)
    wsum = wts.sum(dim=1, keepdim=True)
    offset = wts @ grid / wsum
    disp = (wts * (((grid[None] - offset[:, None]) / radius) ** 2).sum(-1)).sum(1) / wsum[:, 0]
    kpts = torch.stack([cols, rows], dim=1).to(patch.dtype) + offset
    kpn = kpts / kpts.new_tensor([max(w - 1, 1), max(h - 1, 1)]) * 2 - 1
    scores = F.grid_sample(heatmap[None], kpn.view(1, 1, -1, 2), mode="bilinear", align_corners=True)
    return kpts, scores.view(-1), disp
