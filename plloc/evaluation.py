"""Evaluation protocols on homography pairs (HPatches-style) used by ``pipelines/``.

Inputs are plloc features (COLMAP pixels) and a ground-truth homography *in COLMAP
pixels* (convert the Oxford/HPatches integer-centre files with
``geometry.shift_homography(H, 0.5)``, see ``load_oxford_homography``).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from .geometry import orthogonal_distance, shift_homography, warp_points


def load_oxford_homography(path: str | Path, scale0: float = 1.0, scale1: float = 1.0) -> np.ndarray:
    """Read an Oxford ``H1toKp`` file (integer centres) as a COLMAP-pixel homography.

    scale0 / scale1: factors the two images were resized by (coordinates multiplied).
    """
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"Homography file not found: {path}.")
    try:
        H = np.loadtxt(path, ndmin=2)
    except ValueError as e:
        raise ValueError(f"{path} is not a text file of numbers ({e}); give a 3 x 3 homography.") from None
    if H.shape != (3, 3) or not np.isfinite(H).all() or not np.linalg.cond(H) < 1e12:
        raise ValueError(
            f"{path} must hold an invertible 3 x 3 homography of finite numbers (three rows of three), "
            f"got shape {H.shape}."
        )
    H = shift_homography(H, 0.5)
    return np.diag([scale1, scale1, 1.0]) @ H @ np.diag([1 / scale0, 1 / scale0, 1.0])


def point_errors(k0: np.ndarray, k1: np.ndarray, matches: np.ndarray, H: np.ndarray) -> np.ndarray:
    """Reprojection error (px, image 1) of each point match under H."""
    if len(matches) == 0:
        return np.zeros(0)
    return np.linalg.norm(warp_points(H, k0[matches[:, 0]]) - k1[matches[:, 1]], axis=1)


def corner_error(H_est: np.ndarray | None, H_gt: np.ndarray, size0: tuple[int, int]) -> float:
    """Mean distance of image 0's four corners mapped by the estimate vs the GT (px)."""
    if H_est is None:
        return np.inf
    w, h = size0
    c = np.array([[0, 0], [w, 0], [w, h], [0, h]], np.float64)
    return float(np.linalg.norm(warp_points(H_est, c) - warp_points(H_gt, c), axis=1).mean())


def pose_auc(errors, thresholds) -> list[float]:
    """Area under the recall-vs-error curve up to each threshold (normalised to 1)."""
    errors = np.sort(np.asarray(errors, np.float64))
    recall = (np.arange(len(errors)) + 1) / max(len(errors), 1)
    errors = np.r_[0.0, errors]
    recall = np.r_[0.0, recall]
    out = []
    for t in thresholds:
        i = np.searchsorted(errors, t)
        r = np.r_[recall[:i], recall[i - 1]]
        e = np.r_[errors[:i], t]
        out.append(float(np.trapezoid(r, x=e) / t))
    return out


def estimate_homography(k0, k1, matches, threshold: float = 3.0) -> np.ndarray | None:
    """PoseLib LO-RANSAC homography from point matches (None with < 4 matches)."""
    import poselib

    if len(matches) < 4:
        return None
    H, _ = poselib.estimate_homography(
        np.asarray(k0, np.float64)[matches[:, 0]],
        np.asarray(k1, np.float64)[matches[:, 1]],
        {"max_reproj_error": threshold},
    )
    return np.asarray(H)


def line_match_errors(l0: np.ndarray, l1: np.ndarray, matches: np.ndarray, H: np.ndarray) -> np.ndarray:
    """Per line match: orthogonal distance (px) of segment 0 mapped by H to segment 1
    (inf when they do not overlap)."""
    if len(matches) == 0:
        return np.zeros(0)
    w = warp_points(H, l0[matches[:, 0]])
    b = np.asarray(l1[matches[:, 1]], np.float64)
    return np.array([orthogonal_distance(w[i : i + 1], b[i : i + 1])[0, 0] for i in range(len(w))])


def _inside(segs: np.ndarray, size: tuple[int, int]) -> np.ndarray:
    w, h = size
    return ((segs[..., 0] >= 0) & (segs[..., 0] <= w) & (segs[..., 1] >= 0) & (segs[..., 1] <= h)).all(-1)


def line_repeatability(
    l0: np.ndarray,
    l1: np.ndarray,
    H: np.ndarray,
    size0: tuple[int, int],
    size1: tuple[int, int],
    thresholds=(1.0, 3.0, 5.0),
) -> dict[str, float]:
    """DeepLSD-style line repeatability and localization error (orthogonal distance).

    Lines of each image are mapped into the other with the GT homography and kept when
    both endpoints fall inside; the two sets are matched one-to-one by mutual nearest
    neighbour on the orthogonal distance. Repeatability at t = matches with distance
    <= t / min(n0, n1) (n: lines visible in both images); localization error = mean
    distance of the matches within the largest threshold.
    """
    l0, l1 = np.asarray(l0, np.float64), np.asarray(l1, np.float64)
    Hi = np.linalg.inv(H)
    a = l0[_inside(warp_points(H, l0), size1)]
    b = l1[_inside(warp_points(Hi, l1), size0)]
    out = {f"rep@{t:g}": 0.0 for t in thresholds} | {"loc_error": np.inf, "n0": len(a), "n1": len(b)}
    if len(a) == 0 or len(b) == 0:
        return out
    d = orthogonal_distance(warp_points(H, a), b)
    i = np.arange(len(a))
    j = d.argmin(1)
    mutual = d.argmin(0)[j] == i
    dist = d[i[mutual], j[mutual]]
    n = min(len(a), len(b))
    for t in thresholds:
        out[f"rep@{t:g}"] = float((dist <= t).sum() / n)
    ok = dist[dist <= max(thresholds)]
    out["loc_error"] = float(ok.mean()) if len(ok) else np.inf
    return out
