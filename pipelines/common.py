"""Helpers shared by the benchmark and evaluation scripts of ``pipelines/``.

* the data folder: ``--data-root`` (``add_data_root`` + ``parse``), else ``$PLLOC_DATA``, else
  ``plloc.runtime.data_root()``'s default;
* ``timeit``: the median of repeated calls after a warm-up;
* the OpenCV RootSIFT reference pipeline of the mapping and localization benchmarks: SIFT
  (``cv2.SIFT_create(n)``), RootSIFT descriptors, mutual NN + ratio 0.8, verification against
  known poses (Sampson < 4 px), pycolmap triangulation with plloc's adaptive observation filter
  (as ``plloc triangulate``'s default; ``adaptive=False``: COLMAP's fixed 4 px), absolute pose
  with ``pycolmap.estimate_and_refine_absolute_pose``. Keypoints are in COLMAP pixels.

Run the scripts from the repository root as modules (``python -m pipelines.NAME``), so that they
import this one without touching ``sys.path``.
"""

from __future__ import annotations

import argparse
import os
import statistics
import time
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]


def data_root() -> Path:
    """The data folder the scripts read (scenes, training images, teachers)."""
    from plloc.runtime import data_root as root

    return root()


def data_path(*parts: str) -> Path:
    return data_root().joinpath(*parts)


def add_data_root(ap: argparse.ArgumentParser) -> argparse.ArgumentParser:
    ap.add_argument(
        "--data-root",
        type=Path,
        default=None,
        help="the data folder (default: $PLLOC_DATA, else plloc.runtime.data_root()'s default)",
    )
    return ap


def parse(ap: argparse.ArgumentParser, argv=None) -> argparse.Namespace:
    """Parse with ``--data-root`` added; a given data folder becomes $PLLOC_DATA, so that this
    process (``data_root()``) and the processes it starts read the same one."""
    if not any(a.dest == "data_root" for a in ap._actions):
        add_data_root(ap)
    args = ap.parse_args(argv)
    if args.data_root is not None:
        os.environ["PLLOC_DATA"] = str(args.data_root.resolve())
    return args


def timeit(fn, repeats: int) -> float:
    """Median milliseconds of ``repeats`` calls of ``fn`` after one warm-up call (numba
    compilation, oneDNN kernels)."""
    fn()
    times = []
    for _ in range(repeats):
        t = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t)
    return statistics.median(times) * 1e3


# ---- the OpenCV RootSIFT reference pipeline ------------------------------------------------


def rootsift(path: Path, n: int = 2048) -> tuple[np.ndarray, np.ndarray]:
    """(keypoints N x 2 in COLMAP pixels, RootSIFT descriptors N x 128 float32) of an image."""
    import cv2

    grey = cv2.imread(str(path), cv2.IMREAD_GRAYSCALE)
    k, d = cv2.SIFT_create(n).detectAndCompute(grey, None)
    d = np.sqrt(d / np.maximum(d.sum(1, keepdims=True), 1e-9)).astype(np.float32)
    return np.array([p.pt for p in k], np.float64) + 0.5, d  # OpenCV -> COLMAP pixels


def mnn_ratio(d0: np.ndarray, d1: np.ndarray, ratio: float = 0.8, candidates=None) -> np.ndarray:
    """Mutual NN + Lowe ratio test (plloc's point matcher), K x 2 indices; ``candidates``
    (N0 x N1 bool) restricts the search as in ``plloc.matching.match_points``."""
    from plloc.matching import match_points

    return match_points(d0, d1, ratio=ratio, candidates=candidates)[0].astype(np.int64)


def triangulate_rootsift(rec, image_dir: Path, pairs, out: Path, feats: dict, guided=False, adaptive=True):
    """The RootSIFT model of ``rec``'s images (pycolmap.Reconstruction). guided: match among
    the candidates within 4 px Sampson distance of the known poses (what ``plloc triangulate
    --guided`` does) instead of over all keypoints; adaptive: the second pass of ``plloc
    triangulate`` (``TriangulationConfig.adaptive_limit``; SIFT runs at full resolution, so the
    floor is 2 px)."""
    from plloc.geometry import sampson_error, sampson_mask
    from plloc.mapping.colmap import create_database, fundamental_from_poses, write_two_view
    from plloc.mapping.triangulation import triangulate_adaptive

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
    scale = 1.0 if adaptive else None
    return triangulate_adaptive(
        rec, out / "database.db", image_dir, out / "model", max_reproj_error=4.0, min_angle=1.5, scale=scale
    )[0]


def localize_rootsift(query: tuple[np.ndarray, np.ndarray], model, feats: dict, camera):
    """cam_from_world 3 x 4 of a query against a RootSIFT model (None when it fails)."""
    import pycolmap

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
