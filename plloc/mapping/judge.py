"""Judging a 3D line map in its own images: is each line where the image shows an edge?

Every 3D line is projected into an image of the map (undistorted pinhole view, COLMAP
pixels) and put in one of these classes when at least ``MIN_VISIBLE`` px of it land inside
the image, in front of the camera:

* ``lifted``: one of the image's own 2D segments is in the line's track (the image saw it);
* ``along``: not in its track, but at least half of the projection runs along 2D segments
  of this image (within 2 px and 5 deg, ``evaluation_lines3d.support_fraction``): an edge
  the image shows whose line match was missed;
* ``occluded``: not supported, and 3D points this image observes lie in front of it
  (closer to the camera by over 10 % where the line projects): hidden from this view;
* ``unsupported``: not supported and nothing seen in front: the image has no 2D segment
  there, because the detector missed it (a faint or short edge) or the 3D line is off.

A good map has few ``unsupported`` lines in the images that see it; ``lines_in_view.png``
draws the classes in one image and ``summary()`` counts them over up to ``MAX_VIEWS``
images.
"""

from __future__ import annotations

import numpy as np

from ..evaluation_lines3d import HeldOutView, support_fraction, visible_projection

CLASSES = ("lifted", "along", "occluded", "unsupported")
# BGR colours of the classes in lines_in_view.png, and the words of its legend
COLOURS = {
    "lifted": (60, 220, 60),
    "along": (230, 200, 40),
    "occluded": (40, 160, 250),
    "unsupported": (50, 50, 240),
}
LEGEND = {
    "lifted": "green: lifted from this image (its 2D line is in the track)",
    "along": "cyan: along this image's 2D lines, match missed (>= 50 % within 2 px, 5 deg)",
    "occluded": "orange: no 2D line; 3D points of this image lie in front: likely occluded",
    "unsupported": "red: no 2D line here: a missed 2D detection or a misplaced 3D line",
}
MIN_VISIBLE = 10.0  # px of a projection inside the image for the line to count as seen
MAX_VIEWS = 12
OCCLUSION_RADIUS = 8.0  # px around a projected sample searched for 3D points in front
OCCLUSION_MARGIN = 0.9  # a point in front is closer than this fraction of the line's depth


def _visible_part(view, seg3d: np.ndarray):
    """(2 x 2 projection, 2 x 3 visible 3D part) of a segment in a view, or None."""
    vis = visible_projection(view, seg3d)
    if vis is None or np.linalg.norm(vis[0][1] - vis[0][0]) < MIN_VISIBLE:
        return None
    return vis


def _occluded(view, seg3d: np.ndarray, q: np.ndarray, tree, depths: np.ndarray) -> bool:
    """Whether 3D points observed in the view lie in front of the line along most of the
    samples of its projection ``q`` that have points nearby."""
    if tree is None:
        return False
    n = max(int(np.linalg.norm(q[1] - q[0]) / 4) + 1, 5)
    samples = q[0] + np.linspace(0, 1, n)[:, None] * (q[1] - q[0])
    # depth of the line at each sample: intersect the sample's ray with the 3D segment's
    # plane through the camera (the segment's depth interpolates projectively)
    xc = seg3d @ view.R.T + view.t
    rays = np.c_[samples, np.ones(n)] @ np.linalg.inv(view.K).T
    d = xc[1] - xc[0]
    normal = np.cross(xc[0], d)
    perp = np.cross(normal, d)  # within the plane, perpendicular to the segment
    denom = rays @ perp
    with np.errstate(divide="ignore", invalid="ignore"):
        lam = (xc[0] @ perp) / denom
    line_depth = lam  # rays have z = 1: lambda is the depth
    votes = []
    for near, z in zip(tree.query_ball_point(samples, OCCLUSION_RADIUS), line_depth, strict=True):
        if near and np.isfinite(z) and z > 0:
            votes.append(float(np.median(depths[near])) < OCCLUSION_MARGIN * z)
    return len(votes) >= 3 and float(np.mean(votes)) >= 0.5


def judge_view(
    view, view_index: int, tracks, width: int, height: int, points2d=None, depths=None
) -> tuple[np.ndarray, list]:
    """Classes of all tracks in one view.

    Args:
        view: ``lines3d.View`` (K, R, t, its 2D lines undistorted).
        view_index: the view's index in the tracks' supports.
        points2d, depths: the view's observed 3D points (N x 2 undistorted pixels, N depths)
            for the occlusion test (None: no test).

    Returns:
        (T int8 class index into ``CLASSES``, -1 where not seen; T projections 2 x 2 or None).
    """
    from scipy.spatial import cKDTree

    hv = HeldOutView(view.K, view.R, view.t, width, height, np.asarray(view.lines, np.float64))
    tree = cKDTree(points2d) if points2d is not None and len(points2d) else None
    cls = np.full(len(tracks), -1, np.int8)
    proj: list = [None] * len(tracks)
    for k, tr in enumerate(tracks):
        vis = _visible_part(hv, tr.segment)
        if vis is None:
            continue
        q, seg = vis
        proj[k] = q
        if any(i == view_index for i, _ in tr.supports):
            cls[k] = 0
        elif support_fraction(q, hv.lines) >= 0.5:
            cls[k] = 1
        elif _occluded(hv, seg, q, tree, depths):
            cls[k] = 2
        else:
            cls[k] = 3
    return cls, proj


def view_observations(rec, image, camera) -> tuple[np.ndarray, np.ndarray]:
    """(N x 2 undistorted pixels, N depths) of the 3D points an image observes."""
    from .colmap import undistort

    obs = [(p.xy, rec.points3D[p.point3D_id].xyz) for p in image.points2D if p.has_point3D()]
    if not obs:
        return np.zeros((0, 2)), np.zeros(0)
    P = np.asarray(image.cam_from_world().matrix())
    xyz = np.array([b for _, b in obs])
    return undistort(camera, np.array([a for a, _ in obs])), xyz @ P[2, :3] + P[2, 3]


def judge_map(rec, tracks, views, names, max_views: int = MAX_VIEWS) -> dict:
    """Class counts of the tracks over up to ``max_views`` images of the map (evenly spread
    in name order): {"images": n, "seen": projections counted, class: count, ...}."""
    by_name = {im.name: im for im in rec.images.values()}
    picks = np.unique(np.linspace(0, len(views) - 1, min(max_views, len(views))).round().astype(int))
    counts = dict.fromkeys(CLASSES, 0)
    if not tracks or not len(views):
        return {"images": 0, "seen": 0, **counts}
    for k in picks:
        im = by_name[names[k]]
        cam = rec.cameras[im.camera_id]
        xy, z = view_observations(rec, im, cam)
        cls, _ = judge_view(views[k], int(k), tracks, cam.width, cam.height, xy, z)
        for c, name in enumerate(CLASSES):
            counts[name] += int((cls == c).sum())
    return {"images": len(picks), "seen": sum(counts.values()), **counts}


def format_judgement(j: dict) -> str:
    """One line: '78 % of 5123 projections in 12 images supported (61 % lifted, 17 % along
    2D lines); unsupported: 9 % likely occluded, 13 % no 2D line'."""
    n = j.get("seen", 0)
    if not n:
        return "no 3D line seen in the judged images"

    def pc(x):
        return f"{100 * x / n:.0f} %"

    sup = j["lifted"] + j["along"]
    return (
        f"{pc(sup)} of {n} projections in {j['images']} images supported ({pc(j['lifted'])} lifted from "
        f"the image, {pc(j['along'])} along its 2D lines); unsupported: {pc(j['occluded'])} likely "
        f"occluded, {pc(j['unsupported'])} no 2D line"
    )


def undistort_image(camera, image: np.ndarray) -> np.ndarray:
    """The image as the ideal pinhole camera with the camera's calibration matrix sees it
    (what ``views_from_reconstruction``'s undistorted lines live in); pinhole models as is."""
    import cv2

    if camera.model.name in ("SIMPLE_PINHOLE", "PINHOLE"):
        return image
    h, w = image.shape[:2]
    K = camera.calibration_matrix()
    u, v = np.meshgrid(np.arange(w) + 0.5, np.arange(h) + 0.5)  # COLMAP pixel centres
    rays = np.stack([(u - K[0, 2]) / K[0, 0], (v - K[1, 2]) / K[1, 1], np.ones_like(u)], -1).reshape(-1, 3)
    src = np.asarray(camera.img_from_cam(rays, check_cheirality=False), np.float64).reshape(h, w, 2) - 0.5
    return cv2.remap(image, src[..., 0].astype(np.float32), src[..., 1].astype(np.float32), cv2.INTER_LINEAR)
