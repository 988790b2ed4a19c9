"""Small 2D geometry helpers shared by matching, evaluation and training.

Points are N x 2 (x, y); segments L x 2 x 2 (two endpoints). Functions are convention-
agnostic: they work in whatever pixel frame the inputs use (plloc: COLMAP, centre of
the top-left pixel at (0.5, 0.5)).
"""

from __future__ import annotations

import numpy as np


def warp_points(H: np.ndarray, pts: np.ndarray) -> np.ndarray:
    """Apply a 3x3 homography to points (... x 2)."""
    pts = np.asarray(pts, np.float64)
    shape = pts.shape
    p = np.concatenate([pts.reshape(-1, 2), np.ones((pts.size // 2, 1))], axis=1) @ np.asarray(H).T
    return (p[:, :2] / p[:, 2:3]).reshape(shape)


def _sampson_terms(F: np.ndarray, x0: np.ndarray, x1: np.ndarray):
    """Homogeneous points and their epipolar lines under F (x1^T F x0 = 0)."""
    h0 = np.c_[np.asarray(x0, np.float64), np.ones(len(x0))]
    h1 = np.c_[np.asarray(x1, np.float64), np.ones(len(x1))]
    return h0, h1, h0 @ F.T, h1 @ F  # lines in image 1, lines in image 0


def sampson_error(F: np.ndarray, x0: np.ndarray, x1: np.ndarray) -> np.ndarray:
    """Sampson distance (px) of correspondences x0 <-> x1 (N x 2 each)."""
    h0, h1, Fx0, Ftx1 = _sampson_terms(F, x0, x1)
    num = np.einsum("ij,ij->i", h1, Fx0) ** 2
    den = (Fx0[:, :2] ** 2).sum(1) + (Ftx1[:, :2] ** 2).sum(1)
    return np.sqrt(num / np.maximum(den, 1e-12))


def sampson_mask(kpts0: np.ndarray, kpts1: np.ndarray, F: np.ndarray, max_error: float) -> np.ndarray:
    """N0 x N1: keypoint pairs whose Sampson distance under F (x1^T F x0 = 0) is at most
    max_error px (``sampson_error`` over all pairs without forming them)."""
    h0, h1, Fx0, Ftx1 = _sampson_terms(F, kpts0, kpts1)
    num = (Fx0 @ h1.T) ** 2  # N0 x N1
    den = (Fx0[:, :2] ** 2).sum(1)[:, None] + (Ftx1[:, :2] ** 2).sum(1)[None]
    return num <= max_error**2 * np.maximum(den, 1e-12)


def shift_homography(H: np.ndarray, offset: float) -> np.ndarray:
    """H in a frame whose pixel coordinates are shifted by +offset (e.g. 0.5: integer
    centres -> COLMAP): returns T H T^-1 with T = translate(offset)."""
    T = np.array([[1, 0, offset], [0, 1, offset], [0, 0, 1]], np.float64)
    Ti = np.array([[1, 0, -offset], [0, 1, -offset], [0, 0, 1]], np.float64)
    return T @ np.asarray(H, np.float64) @ Ti


def homog_lines(segs: np.ndarray) -> np.ndarray:
    """L x 3 homogeneous lines (a, b, c) with a^2 + b^2 = 1 through L x 2 x 2 segments."""
    segs = np.asarray(segs, np.float64)
    p = np.concatenate([segs, np.ones((*segs.shape[:2], 1))], axis=2)
    ln = np.cross(p[:, 0], p[:, 1])
    return ln / np.maximum(np.linalg.norm(ln[:, :2], axis=1, keepdims=True), 1e-12)


def _unit_dirs(segs: np.ndarray) -> np.ndarray:
    d = segs[:, 1] - segs[:, 0]
    return d / np.maximum(np.linalg.norm(d, axis=1, keepdims=True), 1e-12)


def along(points: np.ndarray, segs: np.ndarray) -> np.ndarray:
    """Coordinate of points (A x L x 2 x 2) along each of the L segments (from endpoint 0)."""
    d = _unit_dirs(segs)
    return ((points - segs[None, :, None, 0]) * d[None, :, None]).sum(-1)


def interval_overlap(t: np.ndarray, length: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Overlap of [min t, max t] (... x 2) with [0, length]; also the span of t."""
    lo, hi = np.minimum(t[..., 0], t[..., 1]), np.maximum(t[..., 0], t[..., 1])
    return np.clip(np.minimum(hi, length) - np.maximum(lo, 0.0), 0.0, None), hi - lo


def seg_lengths(segs: np.ndarray) -> np.ndarray:
    return np.linalg.norm(segs[:, 1] - segs[:, 0], axis=1)


def line_distance(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """A x B mean distance of the endpoints of each segment of a to the line of each of b."""
    lb = homog_lines(b)
    d = np.abs((a.reshape(-1, 2) @ lb[:, :2].T).reshape(len(a), 2, len(b)) + lb[None, None, :, 2])
    return 0.5 * (d[:, 0] + d[:, 1])


def overlaps(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """A x B: projection of segment a onto segment b's line overlaps b (length > 0)."""
    d = _unit_dirs(b)
    t = (a.reshape(-1, 2) @ d.T).reshape(len(a), 2, len(b)) - (b[:, 0] * d).sum(1)
    lo, hi = np.minimum(t[:, 0], t[:, 1]), np.maximum(t[:, 0], t[:, 1])
    return (hi > 0) & (lo < seg_lengths(b)[None])


def orthogonal_distance(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """A x B symmetric orthogonal line distance (px): the mean of a's endpoints' distance
    to b's line and b's endpoints' distance to a's line; inf where the segments do not
    overlap along either line."""
    a, b = np.asarray(a, np.float64), np.asarray(b, np.float64)
    d = 0.5 * (line_distance(a, b) + line_distance(b, a).T)
    return np.where(overlaps(a, b) & overlaps(b, a).T, d, np.inf)
