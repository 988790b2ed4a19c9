"""COLMAP database and triangulation glue (pycolmap 4.x).

Keypoints go into the database as plloc returns them: COLMAP's pixel convention (centre of
the top-left pixel at (0.5, 0.5)) is plloc's. Poses are COLMAP's ``cam_from_world``.
"""

from __future__ import annotations

import logging
from pathlib import Path

import numpy as np
import pycolmap

logger = logging.getLogger(__name__)


def read_reference(path: str | Path) -> pycolmap.Reconstruction:
    """A COLMAP model folder (text or binary) with known cameras and poses."""
    path = Path(path)
    if not path.is_dir():
        raise FileNotFoundError(f"Reference model folder not found: {path}.")
    names = {p.name for p in path.iterdir()}
    if not ({"cameras.txt", "images.txt"} <= names or {"cameras.bin", "images.bin"} <= names):
        raise FileNotFoundError(
            f"{path} holds no COLMAP model (cameras.txt/images.txt or cameras.bin/images.bin)."
        )
    rec = pycolmap.Reconstruction(str(path))
    if rec.num_images() == 0:
        raise ValueError(f"The reference model {path} has no images.")
    return rec


def check_image_names(rec: pycolmap.Reconstruction, image_dir: str | Path) -> list[str]:
    """Names of the model's images; error listing those missing from the folder."""
    image_dir = Path(image_dir)
    names = sorted(im.name for im in rec.images.values())
    missing = [n for n in names if not (image_dir / n).is_file()]
    if missing:
        raise FileNotFoundError(
            f"{len(missing)} image(s) of the reference model are not in {image_dir}: {missing[:5]}"
            f"{' ...' if len(missing) > 5 else ''}. "
            "Point --images at the folder the model's image names are relative to."
        )
    return names


def pose_matrix(image: pycolmap.Image) -> np.ndarray:
    """3 x 4 cam_from_world of a registered image."""
    return np.asarray(image.cam_from_world().matrix())


def fundamental_from_poses(
    rec: pycolmap.Reconstruction, im0: pycolmap.Image, im1: pycolmap.Image
) -> np.ndarray:
    """F with x1^T F x0 = 0 (COLMAP pixels) from the two images' known poses and intrinsics."""
    P0, P1 = pose_matrix(im0), pose_matrix(im1)
    R = P1[:, :3] @ P0[:, :3].T
    t = P1[:, 3] - R @ P0[:, 3]
    tx = np.array([[0, -t[2], t[1]], [t[2], 0, -t[0]], [-t[1], t[0], 0]])
    K0 = rec.cameras[im0.camera_id].calibration_matrix()
    K1 = rec.cameras[im1.camera_id].calibration_matrix()
    return np.linalg.inv(K1).T @ tx @ R @ np.linalg.inv(K0)


def create_database(db_path: str | Path, rec: pycolmap.Reconstruction) -> pycolmap.Database:
    """A fresh database holding the model's cameras, rigs, frames and images (same ids)."""
    db_path = Path(db_path)
    db_path.unlink(missing_ok=True)
    db = pycolmap.Database.open(str(db_path))
    for cam in rec.cameras.values():
        db.write_camera(cam, use_camera_id=True)
    for rig in rec.rigs.values():
        db.write_rig(rig, use_rig_id=True)
    for frame in rec.frames.values():
        db.write_frame(frame, use_frame_id=True)
    for im in rec.images.values():
        db.write_image(im, use_image_id=True)
    return db


def write_two_view(
    db: pycolmap.Database, id0: int, id1: int, matches: np.ndarray, inliers: np.ndarray
) -> None:
    db.write_matches(id0, id1, matches.astype(np.uint32))
    tvg = pycolmap.TwoViewGeometry()
    tvg.config = pycolmap.TwoViewGeometryConfiguration.CALIBRATED
    tvg.inlier_matches = matches[inliers].astype(np.uint32)
    db.write_two_view_geometry(id0, id1, tvg)


def triangulate(
    rec: pycolmap.Reconstruction,
    db_path: str | Path,
    image_dir: str | Path,
    output: str | Path,
    max_reproj_error: float = 4.0,
    min_angle: float = 1.5,
) -> pycolmap.Reconstruction:
    """pycolmap.triangulate_points on a copy of the model (known poses, intrinsics fixed).

    max_reproj_error: px, for creating, completing, merging and filtering tracks;
    min_angle: degrees, the smallest triangulation angle of a kept point.
    """
    output = Path(output)
    output.mkdir(parents=True, exist_ok=True)
    opts = pycolmap.IncrementalPipelineOptions()
    opts.triangulation.complete_max_reproj_error = max_reproj_error
    opts.triangulation.merge_max_reproj_error = max_reproj_error
    opts.triangulation.min_angle = min_angle
    opts.mapper.filter_max_reproj_error = max_reproj_error
    opts.mapper.filter_min_tri_angle = min_angle
    level = pycolmap.logging.minloglevel
    if not logger.isEnabledFor(logging.DEBUG):
        pycolmap.logging.minloglevel = 1  # COLMAP's per-image INFO lines only with -v
    try:
        return pycolmap.triangulate_points(rec, str(db_path), str(image_dir), str(output), options=opts)
    finally:
        pycolmap.logging.minloglevel = level
