"""The OpenCV RootSIFT reference pipeline used by the mapping/localization benchmarks.

SIFT (cv2.SIFT_create(n)), RootSIFT descriptors, mutual NN + ratio 0.8, verification
against known poses (Sampson < 4 px), pycolmap triangulation with plloc's adaptive
observation filter (as ``plloc triangulate``'s default; ``adaptive=False``: COLMAP's fixed
4 px); absolute pose with
pycolmap.estimate_and_refine_absolute_pose. Keypoints are converted to COLMAP pixels.
"""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np
import pycolmap

from plloc.geometry import sampson_error, sampson_mask
from plloc.mapping.colmap import (
    create_database,
    fundamental_from_poses,
    write_two_view,
)
from plloc.mapping.triangulation import triangulate_adaptive
from plloc.matching import match_points


def rootsift(path: Path, n: int = 2048) -> tuple[np.ndarray, np.ndarray]:
    grey = cv2.imread(str(path), cv2.IMREAD_GRAYSCALE)
    k, d = cv2.SIFT_create(n).detectAndCompute(grey, None)
    d = np.sqrt(d / np.maximum(d.sum(1, keepdims=True), 1e-9)).astype(np.float32)
    return np.array([p.pt for p in k], np.float64) + 0.5, d  # OpenCV -> COLMAP pixels


def mnn_ratio(d0: np.ndarray, d1: np.ndarray, ratio: float = 0.8, candidates=None) -> np.ndarray:
    """Mutual NN + Lowe ratio test (plloc's point matcher), K x 2 indices; ``candidates``
    (N0 x N1 bool) restricts the search as in ``plloc.matching.match_points``."""
    return match_points(d0, d1, ratio=ratio, candidates=candidates)[0].astype(np.int64)


def triangulate_rootsift(
    rec: pycolmap.Reconstruction,
    image_dir: Path,
    pairs,
    out: Path,
    feats: dict,
    guided: bool = False,
    adaptive: bool = True,
):
    """guided: match among the candidates within 4 px Sampson distance of the known poses
    (what ``plloc triangulate --guided`` does) instead of over all keypoints; adaptive: the
    second pass of ``plloc triangulate`` (``TriangulationConfig.adaptive_limit``; SIFT runs
    at full resolution, so the floor is 2 px)."""
    by_name = {im.name: im for im in rec.images.values()}
    out.mkdir(parents=True, exist_ok=True)
    db = create_database(out / "database.db", rec)
    for name, im in by_name.items():
        db.write_keypoints(im.image_id, feats[name][0].astype(np.float32))
    for a, b in pairs:
        F = fundamental_from_poses(rec, by_name[a], by_name[b])
        cand = sampson_mask(feats[a][0], feats[b][0], F, 4.0) if guided else None
        m = mnn_ratio(feats[a][1], feats[b][1], candidates=cand)
        inl = sampson_error(F, feats[a][0][m[:, 0]], feats[b][0][m[:, 1]]) <= 4.0
        write_two_view(db, by_name[a].image_id, by_name[b].image_id, m, inl)
    db.close()
    return triangulate_adaptive(
        rec, out / "database.db", image_dir, out / "model", 4.0, 1.5, 1.0 if adaptive else None
    )[0]


def localize_rootsift(
    query: tuple[np.ndarray, np.ndarray], model: pycolmap.Reconstruction, feats: dict, camera
):
    """cam_from_world 3x4 of a query (None when it fails)."""
    p2, p3 = [], []
    for im in model.images.values():
        m = mnn_ratio(query[1], feats[im.name][1])
        for i, j in m:
            p = im.points2D[int(j)]
            if p.has_point3D():
                p2.append(query[0][i])
                p3.append(model.points3D[p.point3D_id].xyz)
    if len(p2) < 4:
        return None
    res = pycolmap.estimate_and_refine_absolute_pose(np.array(p2), np.array(p3), camera)
    return None if res is None else np.asarray(res["cam_from_world"].matrix())
