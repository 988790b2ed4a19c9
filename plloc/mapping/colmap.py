"""COLMAP database and triangulation glue (pycolmap 4.x).

Keypoints go into the database as plloc returns them: COLMAP's pixel convention (centre of
the top-left pixel at (0.5, 0.5)) is plloc's. Poses are COLMAP's ``cam_from_world``.
"""

from __future__ import annotations

import contextlib
import logging
from pathlib import Path

import numpy as np

from ..runtime import import_pycolmap

pycolmap = import_pycolmap()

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
    try:
        rec = pycolmap.Reconstruction(str(path))
    except Exception as e:  # noqa: BLE001 - pycolmap raises plain RuntimeError/ValueError on bad files
        msg = str(e).strip().splitlines()[-1] if str(e).strip() else type(e).__name__
        raise ValueError(
            f"Cannot read the COLMAP model {path}: {msg[:200]}. Check that every image's camera "
            "(and frame) exists and that the files are complete."
        ) from None
    if rec.num_images() == 0:
        raise ValueError(f"The reference model {path} has no images.")
    for cam in rec.cameras.values():
        if not cam.verify_params():
            raise ValueError(
                f"Camera {cam.camera_id} of {path} has {len(cam.params)} parameters, which do not fit "
                f"its model {cam.model.name}."
            )
    unposed = sorted(im.name for im in rec.images.values() if not im.has_pose)
    if unposed:
        raise ValueError(f"{len(unposed)} image(s) of {path} have no pose: {unposed[:5]}.")
    check_model(rec, path)
    return rec


def check_model(rec: pycolmap.Reconstruction, path) -> None:
    """Validate a model's cameras like query cameras (``plloc.pose.check_camera``: a known
    model, focal > 0, the principal point inside the image) and its poses (finite, unit
    quaternions): ValueError naming the camera or image and ``path``."""
    from ..pose import camera_dict, check_camera

    for cid, cam in rec.cameras.items():
        used = sorted(im.name for im in rec.images.values() if im.camera_id == cid)[:1]
        of = f" (used by {used[0]})" if used else ""
        check_camera(camera_dict(cam), where=f"{path}: camera {cid}{of}")
    for im in rec.images.values():
        pose = im.cam_from_world()
        q, t = np.asarray(pose.rotation.quat, np.float64), np.asarray(pose.translation, np.float64)
        if not (np.isfinite(q).all() and np.isfinite(t).all()):
            raise ValueError(
                f"{path}: the pose of image {im.name} holds NaN or infinite values; fix or remove the image."
            )
        if abs(np.linalg.norm(q) - 1.0) > 1e-3:
            raise ValueError(
                f"{path}: the rotation quaternion of image {im.name} has norm {np.linalg.norm(q):.4g}, "
                "not 1; "
                "COLMAP poses need unit quaternions (QW QX QY QZ): fix or remove the image."
            )


def subset_model(rec: pycolmap.Reconstruction, names: list[str], source) -> pycolmap.Reconstruction:
    """A new model with only the named images (and their cameras, rigs and frames), no points."""
    have = {im.name: im for im in rec.images.values()}
    missing = sorted(set(names) - set(have))
    if missing:
        raise ValueError(f"{len(missing)} image(s) of the list are not in the model {source}: {missing[:5]}.")
    if not names:
        raise ValueError("The image list is empty.")
    out = pycolmap.Reconstruction()
    keep = [have[n] for n in sorted(set(names))]
    for cid in sorted({im.camera_id for im in keep}):
        out.add_camera(rec.cameras[cid])
    frames = {im.frame_id for im in keep}
    for rig_id in sorted({rec.frames[f].rig_id for f in frames}):
        out.add_rig(rec.rigs[rig_id])
    for f in sorted(frames):
        src = rec.frames[f]
        frame = pycolmap.Frame(frame_id=f, rig_id=src.rig_id)
        for d in src.data_ids:
            if d.sensor_id.type != pycolmap.SensorType.CAMERA or d.id in {im.image_id for im in keep}:
                frame.add_data_id(d)
        frame.rig_from_world = src.rig_from_world
        out.add_frame(frame)
    for im in keep:
        out.add_image(
            pycolmap.Image(name=im.name, camera_id=im.camera_id, image_id=im.image_id, frame_id=im.frame_id)
        )
    for f in sorted(frames):
        out.register_frame(f)
    return out


def undistort(camera: pycolmap.Camera, xy: np.ndarray) -> np.ndarray:
    """Pixels (N x 2, COLMAP convention) of a distorted camera -> the pixels of the ideal
    pinhole camera with the same calibration matrix (identity for pinhole models)."""
    xy = np.asarray(xy, np.float64).reshape(-1, 2)
    if camera.model.name in ("SIMPLE_PINHOLE", "PINHOLE") or len(xy) == 0:
        return xy
    n = np.asarray(camera.cam_from_img(xy), np.float64).reshape(-1, 2)
    K = camera.calibration_matrix()
    return n @ K[:2, :2].T + K[:2, 2]


def undistort_segments(camera: pycolmap.Camera, segs: np.ndarray, samples: int = 9) -> np.ndarray:
    """2D segments (L x 2 x 2) of a distorted camera -> straight segments of the ideal
    pinhole camera. A segment detected in a distorted image approximates a curved image of
    a straight edge; its samples are undistorted and fitted with a line (total least
    squares), and the undistorted endpoints are projected onto that line."""
    segs = np.asarray(segs, np.float64).reshape(-1, 2, 2)
    if camera.model.name in ("SIMPLE_PINHOLE", "PINHOLE") or len(segs) == 0:
        return segs
    tt = np.linspace(0, 1, samples)
    pts = segs[:, :1] + tt[None, :, None] * (segs[:, 1:] - segs[:, :1])  # L x S x 2
    und = undistort(camera, pts.reshape(-1, 2)).reshape(len(segs), samples, 2)
    c = und.mean(1, keepdims=True)
    q = und - c
    cov = np.einsum("lsi,lsj->lij", q, q)
    _, vecs = np.linalg.eigh(cov)
    d = vecs[:, :, 1]  # principal direction
    ends = und[:, [0, -1]] - c
    along = np.einsum("lki,li->lk", ends, d)
    return c + along[..., None] * d[:, None, :]


def model_digest(rec: pycolmap.Reconstruction) -> str:
    """Content digest of a model: cameras, image poses, 2D points and 3D points."""
    import hashlib

    h = hashlib.sha256()
    for cid in sorted(rec.cameras):
        c = rec.cameras[cid]
        h.update(f"{cid}{c.model.name}{c.width}{c.height}".encode())
        h.update(np.asarray(c.params, np.float64).tobytes())
    for iid in sorted(rec.images):
        im = rec.images[iid]
        h.update(f"{iid}{im.name}{im.camera_id}".encode())
        if im.has_pose:
            h.update(np.asarray(im.cam_from_world().matrix(), np.float64).tobytes())
        xy = np.array([p.xy for p in im.points2D], np.float64).reshape(-1, 2)
        h.update(xy.tobytes())
    for pid in sorted(rec.points3D):
        h.update(np.int64(pid).tobytes())
        h.update(np.asarray(rec.points3D[pid].xyz, np.float64).tobytes())
    return h.hexdigest()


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


def camera_and_poses(rec: pycolmap.Reconstruction) -> tuple[dict, dict[str, np.ndarray]]:
    """(COLMAP-style dict of the first image's camera, name -> 3 x 4 cam_from_world) of a model."""
    from ..pose import camera_dict

    first = next(iter(rec.images.values()))
    return camera_dict(rec.cameras[first.camera_id]), {im.name: pose_matrix(im) for im in rec.images.values()}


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
    filter_max_reproj_error: float | None = None,
) -> pycolmap.Reconstruction:
    """pycolmap.triangulate_points with the known poses and intrinsics fixed (the points of
    ``rec`` are replaced; pycolmap may fill ``rec`` itself and return it).

    max_reproj_error: px, for completing and merging tracks (and filtering them unless
    filter_max_reproj_error is given); min_angle: degrees, the smallest triangulation angle
    of a kept point; filter_max_reproj_error: px, observations with a larger error are
    removed after each bundle adjustment (default: max_reproj_error).
    """
    output = Path(output)
    output.mkdir(parents=True, exist_ok=True)
    opts = pycolmap.IncrementalPipelineOptions()
    opts.triangulation.complete_max_reproj_error = max_reproj_error
    opts.triangulation.merge_max_reproj_error = max_reproj_error
    opts.triangulation.min_angle = min_angle
    opts.mapper.filter_max_reproj_error = (
        max_reproj_error if filter_max_reproj_error is None else filter_max_reproj_error
    )
    opts.mapper.filter_min_tri_angle = min_angle
    with quiet_colmap():
        return pycolmap.triangulate_points(rec, str(db_path), str(image_dir), str(output), options=opts)


@contextlib.contextmanager
def quiet_colmap():
    """COLMAP's own log (INFO and WARNING lines) only with -v / DEBUG logging."""
    level = pycolmap.logging.minloglevel
    if not logger.isEnabledFor(logging.DEBUG):
        pycolmap.logging.minloglevel = 2
    try:
        yield
    finally:
        pycolmap.logging.minloglevel = level
