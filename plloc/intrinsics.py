"""Query intrinsics you cannot trust blindly: a check of a pose's camera against its inliers.

Plausible wrong intrinsics (a focal 20 % off, cx and cy swapped) still give a pose with many
inliers, metres off. ``check_intrinsics`` looks at the inlier 2D-3D points of a localized
query: the reprojection errors under the given camera, the focal that the points fit best
when the pose is refined with it (a least-squares fit of pose and focal scale, pixels in the
ideal pinhole camera of the given calibration: distortion kept as given), and how far the
principal point lies from the image centre. ``intrinsics_warning`` turns the figures into a
sentence when they disagree beyond the thresholds (``LocalizationConfig.max_focal_error``,
``max_principal_offset``; chosen on castle-P19, checked on fountain-P11: README).
Pixels are COLMAP's (top-left pixel centre at (0.5, 0.5)); poses cam_from_world.
"""

from __future__ import annotations

import numpy as np

MIN_POINTS = 12  # fewer inlier points do not pin a focal down


def _rotation(rvec: np.ndarray) -> np.ndarray:
    from scipy.spatial.transform import Rotation

    return Rotation.from_rotvec(rvec).as_matrix()


def check_intrinsics(points2D, points3D, camera: dict, R, t) -> dict:
    """Figures of a pose's inlier points (N x 2 pixels, N x 3 world) under ``camera``.

    Returns a dict: ``points`` (N), ``median_error`` / ``p90_error`` (px, reprojection
    errors of the given camera and pose), ``focal_ratio`` (the best-fitting focal over the
    given one, pose refined with it), ``focal_sigma`` (its standard error),
    ``principal_offset`` (how far the principal point lies from the image centre, as a share
    of the image size: max(|cx - w/2| / w, |cy - h/2| / h)).
    ``focal_ratio`` is NaN with fewer than ``MIN_POINTS`` points.
    """
    from scipy.optimize import least_squares

    from .runtime import import_pycolmap

    pycolmap = import_pycolmap()
    p2 = np.asarray(points2D, np.float64).reshape(-1, 2)
    p3 = np.asarray(points3D, np.float64).reshape(-1, 3)
    R, t = np.asarray(R, np.float64), np.asarray(t, np.float64)
    cam = pycolmap.Camera(
        model=camera["model"], width=camera["width"], height=camera["height"], params=camera["params"]
    )
    w, h = camera["width"], camera["height"]
    K = cam.calibration_matrix()
    out = {"points": len(p2), "median_error": float("nan"), "p90_error": float("nan"),
           "focal_ratio": float("nan"), "focal_sigma": float("nan"),
           "principal_offset": float(max(abs(K[0, 2] - w / 2) / w, abs(K[1, 2] - h / 2) / h))}  # fmt: skip
    if not len(p2):
        return out
    xc = p3 @ R.T + t
    front = xc[:, 2] > 1e-9
    err = np.full(len(p2), np.inf)
    if front.any():
        proj = np.asarray(cam.img_from_cam(xc[front]), np.float64).reshape(-1, 2)
        err[front] = np.linalg.norm(proj - p2[front], axis=1)
    out["median_error"], out["p90_error"] = float(np.median(err)), float(np.percentile(err, 90))
    if len(p2) < MIN_POINTS:
        return out
    # ideal pinhole pixels of the given calibration (distortion removed as given)
    ideal = np.asarray(cam.cam_from_img(p2), np.float64).reshape(-1, 2) @ K[:2, :2].T + K[:2, 2]
    f, c = np.array([K[0, 0], K[1, 1]]), K[:2, 2]

    def residuals(x):
        Xc = p3 @ (_rotation(x[:3]) @ R).T + (t + x[3:6])
        z = np.maximum(Xc[:, 2:], 1e-9)
        return ((c + np.exp(x[6]) * f * Xc[:, :2] / z - ideal) / np.sqrt(len(p2))).ravel()

    fit = least_squares(residuals, np.zeros(7), loss="soft_l1", f_scale=2.0 / np.sqrt(len(p2)), x_scale="jac")
    if not fit.success or not np.isfinite(fit.x).all():
        return out
    J = fit.jac
    r = fit.fun * np.sqrt(len(p2))
    dof = max(2 * len(p2) - 7, 1)
    try:
        cov = np.linalg.inv(J.T @ J) * float(r @ r) / dof / len(p2)
        sigma = float(np.sqrt(max(cov[6, 6], 0.0)))
    except np.linalg.LinAlgError:  # a focal the points do not constrain
        sigma = float("inf")
    out["focal_ratio"], out["focal_sigma"] = float(np.exp(fit.x[6])), sigma
    return out


def focal_flagged(figures: dict, max_focal_error: float) -> bool:
    """Whether the best-fitting focal lies more than ``max_focal_error`` (a share) from the
    given one, and more than 3 standard errors (a query whose points barely constrain the
    focal is not flagged on noise)."""
    ratio, sigma = figures.get("focal_ratio", float("nan")), figures.get("focal_sigma", float("nan"))
    return bool(np.isfinite(ratio) and abs(ratio - 1) > max(max_focal_error, 3 * sigma))


def intrinsics_warning(figures: dict, max_focal_error: float, max_principal_offset: float) -> str:
    """A sentence when ``figures`` (``check_intrinsics``) say the intrinsics disagree with
    the query's points: the best-fitting focal more than ``max_focal_error`` (a share) from
    the given one, or the principal point more than ``max_principal_offset`` of the image
    size from its centre; "" otherwise."""
    problems = []
    if focal_flagged(figures, max_focal_error):
        ratio = figures["focal_ratio"]
        problems.append(
            f"the inliers fit a focal {ratio:.3f} x the given one (+-{figures['focal_sigma']:.3f}; "
            f"flagged beyond +-{max_focal_error:.0%})"
        )
    if figures.get("principal_offset", 0.0) > max_principal_offset:
        problems.append(
            f"the principal point lies {figures['principal_offset']:.0%} of the image size from its "
            f"centre (flagged beyond {max_principal_offset:.0%}: are cx and cy swapped, or given for "
            "another image size?)"
        )
    if not problems:
        return ""
    fix = "check the intrinsics file or pass --refine-intrinsics"
    return "intrinsics look wrong: " + "; ".join(problems) + f"; {fix}"


def refined_camera(camera: dict, figures: dict) -> dict:
    """``camera`` with its focal length(s) scaled by the check's ``focal_ratio``."""
    from .runtime import import_pycolmap

    pycolmap = import_pycolmap()
    ref = pycolmap.Camera.create_from_model_name(1, camera["model"], 1.0, camera["width"], camera["height"])
    params = list(camera["params"])
    for i in ref.focal_length_idxs():
        params[i] *= figures["focal_ratio"]
    return {**camera, "params": params}
