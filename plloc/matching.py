"""Point and line matchers.

* ``match_points``: mutual nearest neighbours on descriptor cosine similarity, with an
  optional ratio test and similarity threshold.
* ``match_lines``: lines are compared by their endpoint descriptors,
  score_ij = 0.5 * max(s00 + s11, s01 + s10) (both orientations), then an optimal-
  transport (Sinkhorn, log domain, dustbin) assignment, a mutual check and a threshold
  on the assignment probability. Optional beyond-the-paper filter: ``epipolar_filter``
  drops line matches that the point matches' two-view geometry contradicts.

All indices are int32 into the feature arrays of each image; nothing here depends on
pixel conventions except the geometric filter, which takes COLMAP-convention pixels
(like everything plloc returns).
"""

from __future__ import annotations

from dataclasses import asdict, dataclass

import numpy as np
import torch

from .config import check_choice, check_range, check_types, config_from_dict, option
from .geometry import (
    along,
    homog_lines,
    interval_overlap,
    line_distance,
    overlaps,
    seg_lengths,
    warp_points,
)


def _t(x, device=None) -> torch.Tensor:
    t = torch.as_tensor(np.asarray(x) if not isinstance(x, torch.Tensor) else x)
    return t.to(device=device, dtype=torch.float32)


def _check_desc(d0: torch.Tensor, d1: torch.Tensor, what: str) -> None:
    if d0.shape[-1] != d1.shape[-1]:
        raise ValueError(
            f"{what} descriptors have different sizes ({d0.shape[-1]} vs {d1.shape[-1]}): "
            "both images must be extracted with the same model."
        )


def mutual_nn(sim: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Indices (i, j) that are each other's best match in a similarity matrix."""
    if sim.shape[0] == 0 or sim.shape[1] == 0:
        z = torch.zeros(0, dtype=torch.long, device=sim.device)
        return z, z
    n01 = sim.argmax(1)
    n10 = sim.argmax(0)
    i = torch.arange(sim.shape[0], device=sim.device)
    keep = n10[n01] == i
    return i[keep], n01[keep]


def match_points(
    desc0,
    desc1,
    ratio: float | None = None,
    min_similarity: float | None = None,
    device: str | torch.device | None = None,
    candidates: np.ndarray | torch.Tensor | None = None,
) -> tuple[np.ndarray, np.ndarray]:
    """Mutual nearest-neighbour matching of L2-normalised descriptors (N0 x D, N1 x D).

    Args:
        ratio: optional Lowe ratio on distances (keep if d1 / d2 < ratio).
        min_similarity: optional minimum cosine similarity.
        candidates: optional N0 x N1 bool mask of the pairs allowed to match (e.g.
            ``geometry.sampson_mask`` with known poses); the nearest neighbours (and the ratio
            test's second neighbour) are searched among them only.

    Returns:
        matches K x 2 int32 (index in image 0, index in image 1), scores K float32
        (cosine similarity).
    """
    d0, d1 = _t(desc0, device), _t(desc1, device)
    _check_desc(d0, d1, "Point")
    sim = d0 @ d1.T
    if candidates is not None:
        cand = torch.as_tensor(candidates, dtype=torch.bool, device=sim.device)
        if cand.shape != sim.shape:
            raise ValueError(f"candidates must be {tuple(sim.shape)} (N0 x N1), got {tuple(cand.shape)}.")
        sim = sim.masked_fill(~cand, -4.0)  # below any cosine similarity
    i, j = mutual_nn(sim)
    score = sim[i, j]
    keep = score > -2.0 if candidates is not None else torch.ones_like(score, dtype=torch.bool)
    if min_similarity is not None:
        keep &= score >= min_similarity
    if ratio is not None and sim.shape[1] >= 2:
        top2 = sim[i].topk(2, dim=1).values
        dist = torch.sqrt((2 - 2 * top2).clamp(min=0))
        keep &= dist[:, 0] < ratio * dist[:, 1]
    m = torch.stack([i[keep], j[keep]], 1).cpu().numpy().astype(np.int32)
    return m, score[keep].cpu().numpy().astype(np.float32)


def match_points_batch(desc0, desc1, device: str | torch.device | None = None) -> list[np.ndarray]:
    """Mutual NN for a batch of image pairs at once: B x N x D and B x M x D descriptors
    (same N and M for all pairs, e.g. fixed top-k keypoints). Returns B arrays K_b x 2 int32."""
    d0, d1 = _t(desc0, device), _t(desc1, device)
    if d0.ndim != 3 or d1.ndim != 3 or len(d0) != len(d1):
        raise ValueError(
            f"Batched descriptors must be B x N x D and B x M x D, got {tuple(d0.shape)}, {tuple(d1.shape)}."
        )
    _check_desc(d0, d1, "Point")
    sim = torch.bmm(d0, d1.transpose(1, 2))
    n01, n10 = sim.argmax(2), sim.argmax(1)
    i = torch.arange(sim.shape[1], device=sim.device).expand(len(sim), -1)
    keep = torch.gather(n10, 1, n01) == i
    return [
        torch.stack([i[b][keep[b]], n01[b][keep[b]]], 1).cpu().numpy().astype(np.int32)
        for b in range(len(sim))
    ]


def line_similarity(ldesc0: torch.Tensor, ldesc1: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Endpoint-descriptor line similarity: L0 x L1 scores and whether the best is flipped.

    score_ij = 0.5 * max(<a0,b0> + <a1,b1>, <a0,b1> + <a1,b0>).
    """
    a0, a1 = ldesc0[:, 0], ldesc0[:, 1]
    b0, b1 = ldesc1[:, 0], ldesc1[:, 1]
    straight = a0 @ b0.T + a1 @ b1.T
    flipped = a0 @ b1.T + a1 @ b0.T
    return 0.5 * torch.maximum(straight, flipped), flipped > straight


def sinkhorn_log(scores: torch.Tensor, bin_score: float, iterations: int) -> torch.Tensor:
    """Log-domain optimal transport with a dustbin row and column.

    Args:
        scores: M x N logits (similarity / temperature).
        bin_score: logit of matching to the dustbin.
        iterations: fixed number of Sinkhorn iterations.

    Returns:
        (M+1) x (N+1) log assignment, normalised so that each real row/column sums to ~1.

    Every update is an exact log-sum-exp: log sum_j exp(Z_ij + v_j) is evaluated as
    rowmax_i + vmax + log sum_j exp(Z_ij - rowmax_i) exp(v_j - vmax), with the kernels
    exp(Z - rowmax) and exp(Z - colmax) computed once, so each iteration is two
    matrix-vector products instead of two full log-sum-exp passes over M x N.
    """
    m, n = scores.shape
    z = torch.full((m + 1, n + 1), float(bin_score), dtype=torch.float32, device=scores.device)
    z[:m, :n] = scores.float()
    norm = -torch.log(torch.tensor(float(m + n), device=scores.device))
    log_mu = torch.cat(
        [norm.expand(m), (torch.log(torch.tensor(float(n), device=scores.device)) + norm)[None]]
    )
    log_nu = torch.cat(
        [norm.expand(n), (torch.log(torch.tensor(float(m), device=scores.device)) + norm)[None]]
    )
    rmax = z.max(dim=1, keepdim=True).values
    cmax = z.max(dim=0, keepdim=True).values
    kr = torch.exp(z - rmax)  # rows: max 1 per row
    kc = torch.exp(z - cmax)  # columns: max 1 per column
    tiny = torch.finfo(torch.float32).tiny
    u = torch.zeros(m + 1, device=scores.device)
    v = torch.zeros(n + 1, device=scores.device)
    for _ in range(iterations):
        vm = v.max()
        u = log_mu - (rmax[:, 0] + vm + torch.log((kr @ torch.exp(v - vm)).clamp(min=tiny)))
        um = u.max()
        v = log_nu - (cmax[0] + um + torch.log((torch.exp(u - um) @ kc).clamp(min=tiny)))
    return z + u[:, None] + v[None, :] - norm


@dataclass(frozen=True)
class LineMatchConfig:
    """Line matcher options (defaults chosen by ``pipelines/evaluate_matching.py --sweep``
    on boat 1->2 and graf 1->2 with ALIKED-n16 endpoint descriptors, see README).

    temperature: similarity scale of the OT logits.
    bin_similarity: similarity at which matching the dustbin is as likely as a match.
    iterations: Sinkhorn iterations.
    threshold: minimum assignment probability of a kept match.
    method: "sinkhorn" or "nn" (mutual nearest neighbour on the line similarity).
    """

    method: str = option("sinkhorn", "line matcher", choices=("sinkhorn", "nn"), flag="--line-method")
    temperature: float = option(0.02, "similarity scale of the OT logits", cli=False)
    bin_similarity: float = option(0.5, "similarity at which the dustbin is as likely as a match", cli=False)
    iterations: int = option(50, "Sinkhorn iterations", cli=False)
    threshold: float = option(0.2, "minimum assignment probability of a line match", cli=False)

    def __post_init__(self):
        check_types(self)
        check_choice(self.method, ("sinkhorn", "nn"), "line matcher method")
        check_range(self.temperature, "line temperature", 1e-6)
        check_range(self.iterations, "Sinkhorn iterations", 1)
        check_range(self.threshold, "line match threshold", 0.0, 1.0)

    @classmethod
    def from_dict(cls, options: dict) -> LineMatchConfig:
        return config_from_dict(cls, options, "line matcher")

    def to_dict(self) -> dict:
        return asdict(self)


def match_lines(
    line_desc0,
    line_desc1,
    candidates: np.ndarray | None = None,
    device: str | torch.device | None = None,
    **options,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Match lines by their endpoint descriptors (L0 x 2 x D, L1 x 2 x D).

    candidates: optional L0 x L1 bool mask of allowed pairs (``guided_line_mask``); the
    others get similarity -1 before the assignment.

    Returns:
        matches M x 2 int32, scores M float32 (assignment probability for "sinkhorn",
        similarity for "nn"), flips M bool (True: endpoint 0 of the line in image 0
        corresponds to endpoint 1 of the line in image 1).
    """
    conf = LineMatchConfig.from_dict(options)
    d0, d1 = _t(line_desc0, device), _t(line_desc1, device)
    for d, k in ((d0, 0), (d1, 1)):
        if d.ndim != 3 or d.shape[1] != 2:
            raise ValueError(f"line_desc{k} must be L x 2 x D endpoint descriptors, got {tuple(d.shape)}.")
    _check_desc(d0, d1, "Line")
    empty = (np.zeros((0, 2), np.int32), np.zeros(0, np.float32), np.zeros(0, bool))
    if len(d0) == 0 or len(d1) == 0:
        return empty
    sim, flip = line_similarity(d0, d1)
    if candidates is not None:
        cand = torch.as_tensor(np.asarray(candidates, bool), device=sim.device)
        if cand.shape != sim.shape:
            raise ValueError(f"candidates must be {tuple(sim.shape)} (L0 x L1), got {tuple(cand.shape)}.")
        sim = torch.where(cand, sim, torch.full_like(sim, -1.0))
    if conf.method == "nn":
        i, j = mutual_nn(sim)
        score = sim[i, j]
        keep = score > -1
        i, j, score = i[keep], j[keep], score[keep]
    else:
        logp = sinkhorn_log(sim / conf.temperature, conf.bin_similarity / conf.temperature, conf.iterations)
        p = logp[:-1, :-1].exp()
        i, j = mutual_nn(p)
        score = p[i, j]
        keep = score >= conf.threshold
        i, j, score = i[keep], j[keep], score[keep]
    order = torch.argsort(score, descending=True)
    i, j, score = i[order], j[order], score[order]
    m = torch.stack([i, j], 1).cpu().numpy().astype(np.int32)
    return m, score.cpu().numpy().astype(np.float32), flip[i, j].cpu().numpy()


# ---- geometry-guided line matching (beyond the paper) ------------------------------


def homography_line_mask(segs0: np.ndarray, segs1: np.ndarray, H: np.ndarray, max_dist: float) -> np.ndarray:
    """L0 x L1: segment 0 mapped by H lies within max_dist px of segment 1's line and overlaps it."""
    w = warp_points(H, segs0)  # L0 x 2 x 2
    return (line_distance(w, segs1) <= max_dist) & overlaps(w, segs1)


def epipolar_line_mask(segs0: np.ndarray, segs1: np.ndarray, F: np.ndarray, min_overlap: float) -> np.ndarray:
    """L0 x L1: the epipolar lines of segment 0's endpoints cut segment 1's line in an
    interval that overlaps segment 1 by at least min_overlap of the union (both ways)."""

    def one_way(a, b, Fm):
        ep = np.concatenate([a, np.ones((*a.shape[:2], 1))], axis=2) @ Fm.T  # La x 2 x 3 (lines in b)
        lb = homog_lines(b)  # Lb x 3
        q = np.cross(ep[:, None], lb[None, :, None])  # La x Lb x 2 x 3
        with np.errstate(divide="ignore", invalid="ignore"):
            q = q[..., :2] / q[..., 2:3]
        t = along(q, b)
        blen = seg_lengths(b)[None]
        ov, span = interval_overlap(t, blen)
        iou = np.where(np.isfinite(t).all(-1), ov / np.maximum(span + blen - ov, 1e-9), 0.0)
        return iou

    return (one_way(segs0, segs1, F) >= min_overlap) & (one_way(segs1, segs0, F.T).T >= min_overlap)


def two_view_geometry(
    kpts0: np.ndarray, kpts1: np.ndarray, point_matches: np.ndarray, threshold: float = 3.0
) -> tuple[str, np.ndarray] | None:
    """Homography or fundamental matrix from point matches (PoseLib RANSAC).

    Returns ("homography", H) when H explains >= 80% of F's inliers, else
    ("fundamental", F); None with fewer than 15 matches. COLMAP-convention pixels in,
    matrices acting on those pixels out.
    """
    import poselib

    if len(point_matches) < 15:
        return None
    p0 = np.asarray(kpts0, np.float64)[point_matches[:, 0]]
    p1 = np.asarray(kpts1, np.float64)[point_matches[:, 1]]
    H, hinfo = poselib.estimate_homography(
        p0, p1, {"max_epipolar_error": threshold, "max_reproj_error": threshold}
    )
    F, finfo = poselib.estimate_fundamental(p0, p1, {"max_epipolar_error": threshold / 2})
    if hinfo["num_inliers"] >= 0.8 * finfo["num_inliers"]:
        return "homography", np.asarray(H)
    return "fundamental", np.asarray(F)


def guided_line_mask(
    lines0: np.ndarray,
    lines1: np.ndarray,
    geometry: tuple[str, np.ndarray] | None,
    max_dist: float = 5.0,
    min_overlap: float = 0.1,
) -> np.ndarray | None:
    """L0 x L1 candidate mask for line matching from a two-view geometry (None: no prior)."""
    if geometry is None:
        return None
    kind, M = geometry
    s0, s1 = np.asarray(lines0, np.float64), np.asarray(lines1, np.float64)
    if kind == "homography":
        return homography_line_mask(s0, s1, M, max_dist)
    return epipolar_line_mask(s0, s1, M, min_overlap)
