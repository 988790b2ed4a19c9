"""Depth-corrected map points (hloc's 7-Scenes "dense depth" variant, done per point).

A triangulated point is moved to the median of the back-projections of its observations
through depth maps registered to the colour images; the samples used must agree with the
triangulated depth to within ``max_relative_error``. Points whose every depth sample
disagrees are removed (with registered depth they are wrong matches); points without a
valid depth sample are kept as triangulated.

Raw 7-Scenes ``.depth.png`` frames come from the Kinect depth camera and are *not*
registered to the colour camera; use rendered/registered depth (e.g. the depth maps hloc
renders from the 7-Scenes reconstructions) or plloc's synthetic scenes, whose depth is
exact. Pixel convention: COLMAP's (centre of the top-left pixel at (0.5, 0.5)); depth is
interpolated bilinearly between pixel centres except across depth edges.
"""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path

import cv2
import numpy as np
from tqdm import tqdm

from .colmap import pose_matrix


def read_depth_png(path: str | Path, scale: float = 1000.0, invalid: int = 65535) -> np.ndarray | None:
    """A 16-bit depth PNG in millimetres (7-Scenes) as H x W metres, 0 where invalid."""
    try:  # bytes + imdecode: cv2.imread crashes on some file names (plloc.image)
        data = np.fromfile(path, np.uint8)
    except OSError:
        return None
    d = cv2.imdecode(data, cv2.IMREAD_UNCHANGED) if data.size else None
    if d is None:
        return None
    if d.dtype != np.uint16 or d.ndim != 2:
        raise ValueError(f"{path}: expected a 16-bit single-channel depth PNG, got {d.dtype} {d.shape}.")
    out = d.astype(np.float32) / scale
    out[(d == 0) | (d == invalid)] = 0
    return out


def sample_depth(depth: np.ndarray, xy: np.ndarray, max_spread: float = 0.02) -> np.ndarray:
    """Depth at COLMAP pixel coordinates: bilinear between the 4 nearest pixel centres when
    all are valid and within ``max_spread`` (relative) of each other, else the nearest
    pixel's value (no blending across depth edges); 0 = invalid."""
    h, w = depth.shape
    u, v = xy[:, 0] - 0.5, xy[:, 1] - 0.5  # pixel-index coordinates
    c0 = np.clip(np.floor(u).astype(int), 0, w - 2)
    r0 = np.clip(np.floor(v).astype(int), 0, h - 2)
    a, b = np.clip(u - c0, 0, 1), np.clip(v - r0, 0, 1)
    q = np.stack([depth[r0, c0], depth[r0, c0 + 1], depth[r0 + 1, c0], depth[r0 + 1, c0 + 1]], 1)
    q = q.astype(np.float64)
    wts = np.stack([(1 - a) * (1 - b), a * (1 - b), (1 - a) * b, a * b], 1)
    lo, hi = q.min(1), q.max(1)
    smooth = (lo > 0) & (hi - lo <= max_spread * np.maximum(lo, 1e-9))
    nearest = q[np.arange(len(q)), np.argmax(wts, 1)]
    return np.where(smooth, (q * wts).sum(1), nearest)


def correct_points_with_depth(
    rec,
    depth_of: Callable[[str], np.ndarray | None],
    max_relative_error: float = 0.05,
    remove_inconsistent: bool = True,
) -> dict:
    """Move the points of a pycolmap Reconstruction onto measured depth, in place.

    Args:
        rec: pycolmap.Reconstruction (poses ``cam_from_world``).
        depth_of: image name -> H x W depth in metres along the camera z axis (0 =
            invalid), same size as the image; None when an image has no depth.
        max_relative_error: a depth sample d is used when |d - z| <= this * z, z being
            the triangulated point's depth in that camera.
        remove_inconsistent: delete points whose valid samples all disagree.
    Returns counts: ``corrected``, ``removed``, ``kept`` (no valid sample).
    """
    samples: dict[int, list[np.ndarray]] = {}  # the agreeing back-projections of each point
    measured: set[int] = set()  # points with at least one valid depth sample
    for im in tqdm(list(rec.images.values()), desc="depth", unit="img"):
        depth = depth_of(im.name)
        if depth is None:
            continue
        cam = rec.cameras[im.camera_id]
        if depth.shape != (cam.height, cam.width):
            raise ValueError(
                f"Depth of {im.name} is {depth.shape[1]}x{depth.shape[0]}, the camera "
                f"{cam.width}x{cam.height}: give depth registered to the colour image."
            )
        obs = [(p.xy, p.point3D_id) for p in im.points2D if p.has_point3D()]
        if not obs:
            continue
        xy = np.array([o[0] for o in obs], np.float64)
        ids = [o[1] for o in obs]
        d = sample_depth(depth, xy)
        T = pose_matrix(im)
        R, t = T[:, :3], T[:, 3]
        rays = np.c_[np.asarray(cam.cam_from_img(xy)), np.ones(len(xy))]
        xyz = np.array([rec.points3D[i].xyz for i in ids])
        z = xyz @ R[2] + t[2]
        world = ((rays * d[:, None]) - t) @ R  # R^T (d * ray - t)
        for k, pid in enumerate(ids):
            if d[k] <= 0 or z[k] <= 0:
                continue
            measured.add(pid)
            if abs(d[k] - z[k]) <= max_relative_error * z[k]:
                samples.setdefault(pid, []).append(world[k])
    for pid, pts in samples.items():
        rec.points3D[pid].xyz = np.median(np.array(pts), axis=0)
    inconsistent = measured - samples.keys()
    if remove_inconsistent:
        for pid in inconsistent:
            rec.delete_point3D(pid)
    corrected, removed = len(samples), len(inconsistent) if remove_inconsistent else 0
    rec.update_point_3d_errors()
    return {"corrected": corrected, "removed": removed, "kept": rec.num_points3D() - corrected}
