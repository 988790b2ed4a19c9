"""The training losses (upal-spec section A, and the terms beyond the paper).

* heatmap: weighted BCE -lambda*t*log(s+eps) - (1-t)*log(1-s+eps), lambda = 200, mean over
  pixels; t = element-wise max of the teachers' score maps;
* distance field: L1 between D_n = -log(D/r + 1e-6) of prediction and pseudo-GT on the
  pixels where the pseudo-GT D < r (GT distances are floored at ``df_min`` px);
* descriptors: L1 (summed over the 128 dims, mean over points) against the descriptor
  teacher's SDDH descriptors at the student's top-k keypoints (detached).

Beyond the paper (off unless their weights are set), on batches of warp pairs: a cross-view
InfoNCE term on the descriptors (``w_desc_nce``) and ALIKED's keypoint reprojection term
(``w_reproj``: the soft-argmax keypoints of one warp, mapped into the other, should land on that
warp's keypoints); and keypoint placement (``w_kp``, computed by the trainer: in the windows of
the teacher's NMS maxima the student's soft-argmax should give the teacher's sub-pixel keypoints).
Keypoints are N x 2 (x, y) crop pixels; H maps crop 0 to crop 1.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F

from ..models.upal import DF_RADIUS


def weighted_bce(pred: torch.Tensor, target: torch.Tensor, lam: float, eps: float = 1e-6) -> torch.Tensor:
    return (-lam * target * torch.log(pred + eps) - (1 - target) * torch.log(1 - pred + eps)).mean()


def descriptor_loss(d: torch.Tensor, target: torch.Tensor) -> torch.Tensor:
    """N x 128 student descriptors against the teacher's: L1 summed over the dims, mean over
    the points."""
    return (d - target).abs().sum(1).mean()


def df_loss(pred: torch.Tensor, gt: torch.Tensor, valid: torch.Tensor, df_min: float) -> torch.Tensor:
    mask = valid & (gt < DF_RADIUS)
    if not mask.any():
        return pred.sum() * 0
    pn = -torch.log(pred / DF_RADIUS + 1e-6)
    gn = -torch.log(gt.clamp(min=df_min) / DF_RADIUS + 1e-6)
    return (pn - gn).abs()[mask].mean()


def warp_torch(H: torch.Tensor, pts: torch.Tensor) -> torch.Tensor:
    p = torch.cat([pts, torch.ones_like(pts[:, :1])], 1) @ H.T
    return p[:, :2] / p[:, 2:3]


def inside_crop(pts: torch.Tensor, size: int, margin: float = 0) -> torch.Tensor:
    """Mask of the points (N x 2) at least ``margin`` px inside a ``size`` px square crop."""
    return ((pts >= margin) & (pts <= size - 1 - margin)).all(1)


def info_nce(a: torch.Tensor, b: torch.Tensor, temperature: float) -> torch.Tensor:
    """Symmetric InfoNCE: row i of a (N x D) should match row i of b and no other."""
    logits = a @ b.T / temperature
    target = torch.arange(len(a), device=a.device)
    return 0.5 * (F.cross_entropy(logits, target) + F.cross_entropy(logits.T, target))


def reprojection_loss(
    k0: torch.Tensor, k1: torch.Tensor, H: torch.Tensor, max_dist: float
) -> torch.Tensor | None:
    """Mean distance (px) between mutually nearest keypoints of two warps after mapping
    each set into the other with H (crop 0 -> crop 1) and H^-1, over pairs closer than
    ``max_dist``; gradients flow into both soft-argmax positions. None when no pair is
    close enough."""
    if len(k0) == 0 or len(k1) == 0:
        return None
    p01 = warp_torch(H, k0)
    p10 = warp_torch(torch.linalg.inv(H), k1)
    d = torch.cdist(p01.detach(), k1.detach())
    nn01, nn10 = d.argmin(1), d.argmin(0)
    i = torch.arange(len(k0), device=k0.device)
    mutual = (nn10[nn01] == i) & (d[i, nn01] < max_dist)
    if not mutual.any():
        return None
    i, j = i[mutual], nn01[mutual]
    e01 = (p01[i] - k1[j]).norm(dim=1)
    e10 = (p10[j] - k0[i]).norm(dim=1)
    return 0.5 * (e01.mean() + e10.mean())
