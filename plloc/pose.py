"""Absolute camera pose from 2D-3D point and line correspondences (PoseLib LO-RANSAC).

Conventions: 2D coordinates and the camera's principal point in COLMAP pixels (centre of
the top-left pixel at (0.5, 0.5)); the returned pose is ``cam_from_world``
(x_cam = R X_world + t).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

MIN_POINTS = 3  # P3P; with lines, P2P1LL / P1P2LL / P3LL need three features in total


@dataclass
class PoseResult:
    """Outcome of ``estimate_pose``.

    status: "ok" or "failed"; reason says why a query failed (empty when ok).
    R, t: cam_from_world rotation (3x3) and translation (3,); None when failed.
    num_point_inliers, num_line_inliers: RANSAC inliers (lines after the cheirality check).
    point_inliers, line_inliers: boolean masks over the inputs.
    """

    status: str
    reason: str = ""
    R: np.ndarray | None = None
    t: np.ndarray | None = None
    num_point_inliers: int = 0
    num_line_inliers: int = 0
    point_inliers: np.ndarray = field(default_factory=lambda: np.zeros(0, bool))
    line_inliers: np.ndarray = field(default_factory=lambda: np.zeros(0, bool))
    warning: str = ""  # an ok pose whose intrinsics look wrong (``check_intrinsics``)
    intrinsics: dict = field(default_factory=dict)  # the check's figures (``check_intrinsics``)

    @property
    def ok(self) -> bool:
        return self.status == "ok"

    @property
    def cam_from_world(self) -> np.ndarray | None:
        """3 x 4 [R | t], world-to-camera; None when failed."""
        return None if self.R is None else np.c_[self.R, self.t]

    @property
    def qvec(self) -> np.ndarray | None:
        """Rotation as a unit quaternion (w, x, y, z), COLMAP's order."""
        return None if self.R is None else rotmat_to_qvec(self.R)


def rotmat_to_qvec(R: np.ndarray) -> np.ndarray:
    from scipy.spatial.transform import Rotation

    x, y, z, w = Rotation.from_matrix(R).as_quat()
    q = np.array([w, x, y, z])
    return q if q[0] >= 0 else -q


def camera_dict(camera) -> dict:
    """A COLMAP-style camera dict (model, width, height, params) from a dict or a
    pycolmap.Camera."""
    if isinstance(camera, dict):
        missing = [k for k in ("model", "width", "height", "params") if k not in camera]
        if missing:
            raise ValueError(f"camera dict lacks {missing}; give model, width, height, params (COLMAP).")
        model = camera["model"]
        model = getattr(model, "name", model)
        return {
            "model": str(model),
            "width": int(camera["width"]),
            "height": int(camera["height"]),
            "params": [float(p) for p in camera["params"]],
        }
    if all(hasattr(camera, a) for a in ("model", "width", "height", "params")):
        model = camera.model
        return {
            "model": str(getattr(model, "name", model)),
            "width": int(camera.width),
            "height": int(camera.height),
            "params": [float(p) for p in np.asarray(camera.params)],
        }
    raise ValueError(f"camera must be a COLMAP-style dict or a pycolmap.Camera, not {type(camera).__name__}.")


def check_camera(camera, image_size: tuple[int, int] | None = None, where: str = "camera") -> dict:
    """A validated COLMAP-style camera dict: a known COLMAP model, the right number of
    parameters, and (when ``image_size`` (w, h) is given) the size of that image.
    ValueError naming ``where`` and the problem otherwise."""
    from .runtime import import_pycolmap

    pycolmap = import_pycolmap()

    cam = camera_dict(camera)
    valid = [m for m in pycolmap.CameraModelId.__members__ if m not in ("INVALID",)]
    if cam["model"] not in valid:
        raise ValueError(f"{where}: unknown camera model {cam['model']!r}; COLMAP models are {valid}.")
    if cam["width"] <= 0 or cam["height"] <= 0:
        raise ValueError(f"{where}: camera size {cam['width']} x {cam['height']} must be positive.")
    ref = pycolmap.Camera.create_from_model_name(1, cam["model"], 1.0, cam["width"], cam["height"])
    if len(cam["params"]) != len(ref.params):
        raise ValueError(
            f"{where}: a {cam['model']} camera takes {len(ref.params)} parameters ({ref.params_info}), "
            f"got {len(cam['params'])}."
        )
    if not np.isfinite(cam["params"]).all():
        raise ValueError(f"{where}: camera parameters must be finite numbers.")
    params = np.asarray(cam["params"])
    focal = params[list(ref.focal_length_idxs())]
    if len(focal) and (focal <= 0).any():
        raise ValueError(
            f"{where}: focal length(s) {focal.tolist()} must be > 0 (COLMAP's {cam['model']} parameters are "
            f"{ref.params_info})."
        )
    pp = params[list(ref.principal_point_idxs())]  # (none for EQUIRECTANGULAR)
    if len(pp) == 2 and not (0 <= pp[0] <= cam["width"] and 0 <= pp[1] <= cam["height"]):
        raise ValueError(
            f"{where}: principal point ({pp[0]:g}, {pp[1]:g}) lies outside the {cam['width']} x "
            f"{cam['height']} image; give it in pixels of this image size (COLMAP's order: "
            f"{ref.params_info})."
        )
    if image_size is not None and (cam["width"], cam["height"]) != tuple(int(v) for v in image_size):
        raise ValueError(
            f"{where}: the camera is for {cam['width']} x {cam['height']} images but the image is "
            f"{image_size[0]} x {image_size[1]}; give the intrinsics of this image size."
        )
    return cam


def _array(x, shape_tail: tuple[int, ...], name: str) -> np.ndarray:
    a = np.asarray(x, np.float64)
    if a.ndim != 1 + len(shape_tail) or a.shape[1:] != shape_tail:
        want = "K x " + " x ".join(map(str, shape_tail))
        raise ValueError(f"{name} must be {want}, got shape {a.shape}.")
    if not np.isfinite(a).all():
        raise ValueError(f"{name} has NaN or infinite values; drop those correspondences first.")
    return a


def estimate_pose(
    points2D,
    points3D,
    camera,
    lines2D=None,
    lines3D=None,
    max_point_error: float = 5.0,
    max_line_error: float = 5.0,
    min_inliers: int = 6,
    min_inlier_ratio: float = 0.0,
    max_iterations: int = 100000,
    refine: bool = True,
) -> PoseResult:
    """Camera pose from 2D-3D points and, optionally, 2D-3D lines.

    Args:
        points2D: N x 2 pixels (COLMAP convention); points3D: N x 3 world points.
        camera: COLMAP-style dict {model, width, height, params} or a pycolmap.Camera.
        lines2D: K x 2 x 2 segments (endpoints, pixels); lines3D: K x 2 x 3 world
            segments; row i corresponds to row i (give a 2D line once per 3D candidate
            for one-to-many correspondences).
        max_point_error: RANSAC threshold on point reprojection error (px).
        max_line_error: RANSAC threshold on the line error (px, distance of the 2D
            endpoints to the projected 3D line).
        min_inliers: fewer point + line inliers than this reports a failure.
        min_inlier_ratio: so does an inlier share of the correspondences below this.

    Returns:
        ``PoseResult``; with lines the solver is PoseLib's P3P / P2P1LL / P1P2LL / P3LL
        LO-RANSAC (``estimate_absolute_pose_pnpl``), else P3P (``estimate_absolute_pose``).
    """
    import poselib

    p2 = _array(points2D, (2,), "points2D")
    p3 = _array(points3D, (3,), "points3D")
    if len(p2) != len(p3):
        raise ValueError(f"points2D ({len(p2)}) and points3D ({len(p3)}) must have the same length.")
    use_lines = lines2D is not None and lines3D is not None
    if (lines2D is None) != (lines3D is None):
        raise ValueError("Give both lines2D and lines3D, or neither.")
    l2 = _array(lines2D, (2, 2), "lines2D") if use_lines else np.zeros((0, 2, 2))
    l3 = _array(lines3D, (2, 3), "lines3D") if use_lines else np.zeros((0, 2, 3))
    if len(l2) != len(l3):
        raise ValueError(f"lines2D ({len(l2)}) and lines3D ({len(l3)}) must have the same length.")
    cam = check_camera(camera)
    empty = {"point_inliers": np.zeros(len(p2), bool), "line_inliers": np.zeros(len(l2), bool)}
    if len(p2) + len(l2) < MIN_POINTS or len(p2) < 1 and len(l2) < 3:
        return PoseResult("failed", f"too few correspondences ({len(p2)} points, {len(l2)} lines)", **empty)
    ransac = {
        "max_reproj_error": float(max_point_error),
        "max_epipolar_error": float(max_line_error),
        "max_iterations": int(max_iterations),
    }
    bundle = {} if refine else {"max_iterations": 0}
    if len(l2):
        pose, info = poselib.estimate_absolute_pose_pnpl(
            p2, p3, l2[:, 0], l2[:, 1], l3[:, 0], l3[:, 1], cam, ransac, bundle
        )
        lin = np.asarray(info.get("inliers_lines", np.zeros(len(l2))), bool)
    else:
        pose, info = poselib.estimate_absolute_pose(p2, p3, cam, ransac, bundle)
        lin = np.zeros(0, bool)
    pin = np.asarray(info.get("inliers", np.zeros(len(p2))), bool)
    R, t = np.asarray(pose.R), np.asarray(pose.t)
    if len(l2):  # cheirality: both 3D endpoints of an inlier line in front of the camera
        depth = (l3 @ R.T + t)[..., 2]
        lin &= (depth > 0).all(1)
    n = int(pin.sum() + lin.sum())
    if not np.isfinite(R).all() or not np.isfinite(t).all():
        return PoseResult("failed", "the solver returned no valid pose", **empty)
    counts = {"num_point_inliers": int(pin.sum()), "num_line_inliers": int(lin.sum())}  # said in the status
    if n < min_inliers:
        return PoseResult(
            "failed",
            f"only {int(pin.sum())} point and {int(lin.sum())} line inliers (< {min_inliers})",
            **counts,
            **empty,
        )
    total = len(p2) + len(l2)
    if n < min_inlier_ratio * total:
        return PoseResult(
            "failed",
            f"only {n} of {total} correspondences are inliers (< {min_inlier_ratio:.0%}): "
            "the query is probably not in the map",
            **counts,
            **empty,
        )
    return PoseResult("ok", "", R, t, int(pin.sum()), int(lin.sum()), pin, lin)
