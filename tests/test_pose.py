"""plloc.estimate_pose: synthetic checks and the real 7Scenes Stairs query."""

import numpy as np
import pytest

import plloc
from plloc.localization import pose_errors

from .conftest import shared_path

CAM = {"model": "PINHOLE", "width": 640, "height": 480, "params": [500.0, 500.0, 320.0, 240.0]}


def project(X, R, t):
    x = X @ R.T + t
    f, _, cx, cy = CAM["params"][0], 0, CAM["params"][2], CAM["params"][3]
    return np.c_[f * x[:, 0] / x[:, 2] + cx, f * x[:, 1] / x[:, 2] + cy]


def synthetic(rng, n_pts=80, n_lines=30, outliers=0.3):
    from scipy.spatial.transform import Rotation

    R = Rotation.from_rotvec(rng.normal(0, 0.2, 3)).as_matrix()
    t = rng.normal(0, 0.5, 3)
    Xc = np.c_[rng.uniform(-2, 2, (n_pts, 2)), rng.uniform(3, 8, n_pts)]
    X = (Xc - t) @ R  # world points seen in front of the camera
    x = project(X, R, t) + rng.normal(0, 0.5, (n_pts, 2))
    bad = rng.random(n_pts) < outliers
    x[bad] = rng.uniform(0, 640, (bad.sum(), 2))
    Lc = np.c_[rng.uniform(-2, 2, (n_lines * 2, 2)), rng.uniform(3, 8, n_lines * 2)].reshape(n_lines, 2, 3)
    L = (Lc - t) @ R
    l2 = np.stack([project(L[:, 0], R, t), project(L[:, 1], R, t)], 1) + rng.normal(0, 0.5, (n_lines, 2, 2))
    return x, X, l2, L, R, t


def test_synthetic_points_and_lines():
    rng = np.random.default_rng(0)
    x, X, l2, L, R, t = synthetic(rng)
    for res in (plloc.estimate_pose(x, X, CAM), plloc.estimate_pose(x, X, CAM, l2, L)):
        assert res.ok and res.status == "ok"
        dt, dr = pose_errors(res.R, res.t, R, t)
        assert dt < 0.05 and dr < 0.5
        assert res.cam_from_world.shape == (3, 4) and abs(np.linalg.norm(res.qvec) - 1) < 1e-9
    assert res.num_line_inliers >= 25 and res.num_point_inliers >= 45
    # lines behind the camera are not counted as inliers (cheirality)
    behind = L.copy()
    behind[:5] = 2 * (-R.T @ t) - L[:5]  # mirrored through the camera centre
    res = plloc.estimate_pose(x, X, CAM, l2, behind)
    assert res.ok and not res.line_inliers[:5].any()


def test_failures_are_reported():
    rng = np.random.default_rng(1)
    res = plloc.estimate_pose(rng.uniform(0, 640, (2, 2)), rng.normal(size=(2, 3)), CAM)
    assert res.status == "failed" and "too few" in res.reason and res.R is None
    # pure noise: no consistent pose
    res = plloc.estimate_pose(
        rng.uniform(0, 640, (60, 2)),
        rng.normal(size=(60, 3)) + [0, 0, 5],
        CAM,
        max_point_error=1.0,
        min_inliers=15,
    )
    assert res.status == "failed" and "inliers" in res.reason and res.cam_from_world is None
    with pytest.raises(ValueError, match="points2D must be K x 2"):
        plloc.estimate_pose(np.zeros((5, 3)), np.zeros((5, 3)), CAM)
    with pytest.raises(ValueError, match="same length"):
        plloc.estimate_pose(np.zeros((5, 2)), np.zeros((4, 3)), CAM)
    with pytest.raises(ValueError, match="camera dict lacks"):
        plloc.estimate_pose(np.zeros((5, 2)), np.zeros((5, 3)), {"model": "PINHOLE"})


def test_pycolmap_camera_accepted():
    import pycolmap

    cam = pycolmap.Camera(model="PINHOLE", width=640, height=480, params=CAM["params"])
    rng = np.random.default_rng(2)
    x, X, _, _, R, t = synthetic(rng, outliers=0.0)
    res = plloc.estimate_pose(x, X, cam)
    assert res.ok and pose_errors(res.R, res.t, R, t)[0] < 0.05


def test_stairs_query_points_and_lines():
    d = np.load(shared_path("localization", "stairs_query1.npz"), allow_pickle=False)
    fx, fy, cx, cy = d["camera_params"]
    w, h = d["image_size"]
    cam = {"model": "PINHOLE", "width": int(w), "height": int(h), "params": [fx, fy, cx, cy]}
    lc = d["line_corr"]
    pts = plloc.estimate_pose(d["points2D"], d["points3D"], cam)
    both = plloc.estimate_pose(
        d["points2D"], d["points3D"], cam, d["lines2D"][lc[:, 0]], d["lines3D"][lc[:, 1]]
    )
    assert pts.ok and both.ok and both.num_line_inliers >= 5
    e_pts = pose_errors(pts.R, pts.t, d["pose_gt_R"], d["pose_gt_t"])
    e_both = pose_errors(both.R, both.t, d["pose_gt_R"], d["pose_gt_t"])
    assert e_both[0] <= 0.05 and e_both[1] <= 2.0
    assert e_both[0] <= e_pts[0] + 1e-3 and e_both[1] <= e_pts[1] + 1e-2
