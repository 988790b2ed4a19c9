"""3D line lifting (LIMAP-like): two-view proposals, tracks, robust aggregation, filters.

Given cameras and poses (a pycolmap Reconstruction or plain arrays), each image's 2D
segments and the line matches of image pairs, ``lift_lines`` returns 3D segments with
their tracks. Steps:

1. proposals: for a match (line i in image a, line j in image b), intersect the two
   planes through each camera centre and its 2D line; degenerate when the planes are
   nearly parallel (the 2D line is close to an epipolar line, angle < ``min_plane_angle``)
   or the segment is behind a camera; the 3D segment spans image a's endpoints. A
   proposal is kept when its reprojection into image b lies within ``max_reproj`` px of
   line j (mean endpoint-to-line distance) and overlaps it;
2. tracks: union-find over the 2D lines linked by kept proposals;
3. aggregation: the 3D line through the track's proposal endpoints by a robust
   (iteratively reweighted) principal-axis fit, endpoints = the extent of the supporting
   2D lines back-projected onto it (10th/90th percentiles);
4. filters: each support must reproject within ``max_reproj`` px and ``max_angle``
   degrees; tracks need >= ``min_views`` supporting images.

Coordinates: 2D in COLMAP pixels, poses ``cam_from_world``, 3D in the world frame.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np


@dataclass
class View:
    """One image: K (3x3, COLMAP pixels), R, t (cam_from_world) and its 2D segments."""

    K: np.ndarray
    R: np.ndarray
    t: np.ndarray
    lines: np.ndarray  # L x 2 x 2

    @property
    def center(self) -> np.ndarray:
        return -self.R.T @ self.t

    def rays(self, pts: np.ndarray) -> np.ndarray:
        """World directions of the rays through pixels (N x 2)."""
        h = np.c_[pts, np.ones(len(pts))] @ np.linalg.inv(self.K).T
        return h @ self.R  # R^T h

    def project(self, X: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Pixels (N x 2) and depths (N) of world points."""
        xc = X @ self.R.T + self.t
        z = xc[:, 2]
        p = xc @ self.K.T
        return p[:, :2] / np.where(np.abs(p[:, 2:3]) < 1e-12, 1e-12, p[:, 2:3]), z

    def planes(self, segs: np.ndarray) -> np.ndarray:
        """World planes (n, d), n.X + d = 0, through the camera centre and each segment."""
        r0, r1 = self.rays(segs[:, 0]), self.rays(segs[:, 1])
        n = np.cross(r0, r1)
        n /= np.maximum(np.linalg.norm(n, axis=1, keepdims=True), 1e-12)
        return np.c_[n, -n @ self.center]


@dataclass
class LineTrack:
    """A 3D segment (2 x 3, world) and its supports [(image index, line index), ...]."""

    segment: np.ndarray
    supports: list[tuple[int, int]] = field(default_factory=list)

    @property
    def num_views(self) -> int:
        return len({i for i, _ in self.supports})


@dataclass
class LiftConfig:
    min_plane_angle: float = 5.0  # degrees
    min_ray_angle: float = 10.0  # degrees: rays closer to the 3D line do not bound its extent
    max_reproj: float = 3.0  # px
    max_angle: float = 5.0  # degrees
    min_views: int = 3
    min_length_3d: float = 0.0
    refine: bool = False  # least-squares refinement of each track with the cameras fixed (slower)


def _ray_plane(origin: np.ndarray, dirs: np.ndarray, plane: np.ndarray) -> np.ndarray:
    """Points where rays (origin + s dir) meet planes (row-wise)."""
    denom = np.einsum("ij,ij->i", dirs, plane[:, :3])
    s = -(plane[:, :3] @ origin + plane[:, 3]) / np.where(np.abs(denom) < 1e-12, 1e-12, denom)
    return origin + s[:, None] * dirs, s


def line_reprojection(
    view: View, seg3d: np.ndarray, seg2d: np.ndarray
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Per row: mean distance (px) of the 2D endpoints to the projected 3D line, angle (deg)
    between the projected and the 2D segment, and whether their extents overlap."""
    n = len(seg3d)
    p, z = view.project(seg3d.reshape(-1, 3))
    p, z = p.reshape(n, 2, 2), z.reshape(n, 2)
    a, b = p[:, 0], p[:, 1]
    d = b - a
    ln = np.linalg.norm(d, axis=1)
    u = d / np.maximum(ln, 1e-12)[:, None]
    normal = np.c_[-u[:, 1], u[:, 0]]
    dist = np.abs(np.einsum("ikc,ic->ik", seg2d - a[:, None], normal)).mean(1)
    v = seg2d[:, 1] - seg2d[:, 0]
    v = v / np.maximum(np.linalg.norm(v, axis=1), 1e-12)[:, None]
    ang = np.degrees(np.arccos(np.clip(np.abs(np.einsum("ic,ic->i", u, v)), 0, 1)))
    t = np.einsum("ikc,ic->ik", seg2d - a[:, None], u)
    lo, hi = t.min(1), t.max(1)
    overlap = (hi > 0) & (lo < ln) & (z > 0).all(1)
    bad = ~np.isfinite(dist)
    dist[bad], ang[bad], overlap[bad] = np.inf, 90.0, False
    return dist, ang, overlap


def two_view_proposals(
    va: View, vb: View, matches: np.ndarray, conf: LiftConfig
) -> tuple[np.ndarray, np.ndarray]:
    """3D segments (M x 2 x 3) for the line matches of one pair, and which are valid."""
    la, lb = va.lines[matches[:, 0]], vb.lines[matches[:, 1]]
    pa, pb = va.planes(la), vb.planes(lb)
    cosang = np.abs(np.einsum("ij,ij->i", pa[:, :3], pb[:, :3]))
    ok = cosang < np.cos(np.radians(conf.min_plane_angle))
    ends = []
    for k in range(2):
        X, s = _ray_plane(va.center, va.rays(la[:, k]), pb)
        ok &= s > 0
        ends.append(X)
    seg = np.stack(ends, 1)
    dist, ang, overlap = line_reprojection(vb, seg, lb)
    ok &= (dist <= conf.max_reproj) & (ang <= conf.max_angle) & overlap
    ok &= np.isfinite(seg).all((1, 2))
    return seg, ok


class _UnionFind:
    def __init__(self):
        self.parent: dict = {}

    def find(self, x):
        self.parent.setdefault(x, x)
        while self.parent[x] != x:
            self.parent[x] = self.parent[self.parent[x]]
            x = self.parent[x]
        return x

    def union(self, a, b):
        ra, rb = self.find(a), self.find(b)
        if ra != rb:
            self.parent[rb] = ra


def _fit_line(points: np.ndarray, iters: int = 5) -> tuple[np.ndarray, np.ndarray]:
    """Robust principal axis (centre, unit direction) of 3D points (IRLS, Cauchy weights)."""
    w = np.ones(len(points))
    c, d = points.mean(0), np.array([1.0, 0, 0])
    for _ in range(iters):
        c = (w[:, None] * points).sum(0) / w.sum()
        q = (points - c) * np.sqrt(w)[:, None]
        d = np.linalg.svd(q, full_matrices=False)[2][0]
        r = np.linalg.norm(np.cross(points - c, d), axis=1)
        scale = max(np.median(r), 1e-6)
        w = 1.0 / (1.0 + (r / (2 * scale)) ** 2)
    return c, d


def _closest_on_line(c: np.ndarray, d: np.ndarray, origin: np.ndarray, dirs: np.ndarray) -> np.ndarray:
    """Parameter s along the 3D line c + s d of its closest points to rays (origin, dirs)."""
    dirs = dirs / np.linalg.norm(dirs, axis=1, keepdims=True)
    w0 = c - origin
    b = dirs @ d
    dd = w0 @ d
    e = dirs @ w0
    den = 1 - b * b
    return np.where(den > 1e-9, (b * e - dd) / np.maximum(den, 1e-9), -dd)


def point_guided_proposals(
    view: View, xy: np.ndarray, X: np.ndarray, conf: LiftConfig, max_dist: float = 1.5, min_points: int = 3
) -> dict[int, np.ndarray]:
    """3D segments for the 2D lines of one image from the triangulated points observed on
    them: points whose 2D observation lies within ``max_dist`` px of a segment (inside its
    extent) are fitted with a robust 3D line when they are collinear in 3D; the segment is
    bounded by the 2D endpoints' rays. Returns {line index: 2 x 3 segment}."""
    out: dict[int, np.ndarray] = {}
    segs = view.lines
    if len(xy) < min_points or len(segs) == 0:
        return out
    a, b = segs[:, 0], segs[:, 1]
    d = b - a
    ln = np.maximum(np.linalg.norm(d, axis=1), 1e-9)
    u = d / ln[:, None]
    rel = xy[None] - a[:, None]  # L x P x 2
    along_t = np.einsum("lpc,lc->lp", rel, u)
    perp = np.abs(rel[..., 0] * u[:, None, 1] - rel[..., 1] * u[:, None, 0])
    near = (perp <= max_dist) & (along_t >= 0) & (along_t <= ln[:, None])
    for li in np.flatnonzero(near.sum(1) >= min_points):
        P = X[near[li]]
        c, dirn = _fit_line(P)
        r = np.linalg.norm(np.cross(P - c, dirn), axis=1)
        if np.median(r) > 0.01 * max(np.ptp(P @ dirn), 1e-9) + 1e-3:
            continue  # not collinear in 3D (points of different surfaces)
        rays = view.rays(segs[li])
        rays /= np.linalg.norm(rays, axis=1, keepdims=True)
        if (np.abs(rays @ dirn) > np.cos(np.radians(conf.min_ray_angle))).any():
            continue
        s = _closest_on_line(c, dirn, view.center, rays)
        out[int(li)] = np.stack([c + s[0] * dirn, c + s[1] * dirn])
    return out


def _bounded(
    views: list[View], supports, c: np.ndarray, d: np.ndarray, conf: LiftConfig
) -> np.ndarray | None:
    """Segment of the 3D line c + s d spanning the 10th-90th percentile of the supporting
    2D endpoints' rays (rays within ``min_ray_angle`` of the line do not bound it)."""
    s = []
    for img, li in supports:
        v = views[img]
        rays = v.rays(v.lines[li])
        rays = rays / np.linalg.norm(rays, axis=1, keepdims=True)
        good = np.abs(rays @ d) < np.cos(np.radians(conf.min_ray_angle))
        s.extend(_closest_on_line(c, d, v.center, rays[good]))
    if len(s) < 2:
        return None
    lo, hi = np.percentile(s, [10, 90])
    return np.stack([c + lo * d, c + hi * d])


def lift_lines(
    views: list[View],
    line_matches: dict[tuple[int, int], np.ndarray],
    config: LiftConfig | None = None,
    point_obs: dict[int, tuple[np.ndarray, np.ndarray]] | None = None,
) -> list[LineTrack]:
    """3D line tracks from per-image segments and pairwise line matches.

    Args:
        views: cameras, poses and 2D segments of each image.
        line_matches: (a, b) -> M x 2 int (line index in a, in b).
        point_obs: optional image index -> (N x 2 observations, N x 3 triangulated points):
            adds point-guided proposals, which also link line matches whose two-view
            plane intersection is degenerate (line close to an epipolar line).
    """
    conf = config or LiftConfig()
    uf = _UnionFind()
    props: dict[tuple[int, int], list[np.ndarray]] = {}
    guided = {k: point_guided_proposals(views[k], *obs, conf) for k, obs in (point_obs or {}).items()}
    for (a, b), m in line_matches.items():
        if len(m) == 0:
            continue
        m = np.asarray(m, np.int64)
        for (x, y), mm in (((a, b), m), ((b, a), m[:, ::-1])):
            seg, ok = two_view_proposals(views[x], views[y], mm, conf)
            for (i, j), s in zip(mm[ok], seg[ok], strict=True):
                uf.union((x, int(i)), (y, int(j)))
                props.setdefault((x, int(i)), []).append(s)
            # point-guided: a proposal of line i that reprojects onto line j links them too
            gx = guided.get(x, {})
            for (i, j), k in zip(mm, ok, strict=True):
                g = gx.get(int(i))
                if g is None or k:
                    continue
                dist, ang, ov = line_reprojection(views[y], g[None], views[y].lines[int(j)][None])
                if dist[0] <= conf.max_reproj and ang[0] <= conf.max_angle and ov[0]:
                    uf.union((x, int(i)), (y, int(j)))
                    props.setdefault((x, int(i)), []).append(g)
    groups: dict = {}
    for node in props:
        groups.setdefault(uf.find(node), set()).add(node)
    tracks = []
    for nodes in groups.values():
        if len({i for i, _ in nodes}) < conf.min_views:
            continue
        pts = np.concatenate([np.concatenate(props[n]) for n in nodes if n in props])
        c, d = _fit_line(pts)
        # supports: reprojection checks against the fitted infinite line
        nodes = sorted(nodes)
        seg_inf = np.stack([c - d, c + d])
        keep = []
        for img, li in nodes:
            dist, ang, _ = line_reprojection(views[img], seg_inf[None], views[img].lines[li][None])
            if dist[0] <= conf.max_reproj and ang[0] <= conf.max_angle:
                keep.append((img, li))
        if len({i for i, _ in keep}) < conf.min_views:
            continue
        seg = _bounded(views, keep, c, d, conf)
        if seg is None:
            continue
        if conf.refine:  # refine the infinite line, then re-bound it by the same rays
            r = refine_segment(views, seg, keep)
            d2 = (r[1] - r[0]) / max(np.linalg.norm(r[1] - r[0]), 1e-12)
            seg2 = _bounded(views, keep, r[0], d2, conf)
            seg = seg if seg2 is None else seg2
        if np.linalg.norm(seg[1] - seg[0]) <= conf.min_length_3d:
            continue
        dist, overlap = line_reprojection_many(views, seg, keep)
        keep = [k for k, dd, ov in zip(keep, dist, overlap, strict=True) if dd <= conf.max_reproj and ov]
        if len({i for i, _ in keep}) >= conf.min_views:
            tracks.append(LineTrack(seg, keep))
    return tracks


def refine_segment(views: list[View], seg: np.ndarray, supports) -> np.ndarray:
    """Refine a 3D segment with fixed cameras: minimise the perpendicular distances (px) of
    the supporting 2D endpoints to the projected line (scipy least_squares, soft-L1)."""
    from scipy.optimize import least_squares

    data = [(views[i], views[i].lines[li]) for i, li in supports]

    def residuals(x):
        s3 = x.reshape(2, 3)
        out = []
        for v, l2 in data:
            p, _ = v.project(s3)
            d = p[1] - p[0]
            n = np.array([-d[1], d[0]]) / max(np.linalg.norm(d), 1e-9)
            out.extend((l2 - p[0]) @ n)
        return np.asarray(out)

    res = least_squares(residuals, seg.reshape(-1), loss="soft_l1", f_scale=1.0, max_nfev=50)
    return res.x.reshape(2, 3) if res.success else seg


def line_reprojection_many(views: list[View], seg: np.ndarray, supports) -> tuple[np.ndarray, np.ndarray]:
    out_d, out_o = [], []
    for img, li in supports:
        d, _, o = line_reprojection(views[img], seg[None], views[img].lines[li][None])
        out_d.append(d[0])
        out_o.append(o[0])
    return np.array(out_d), np.array(out_o)


def track_errors(views: list[View], tracks: list[LineTrack]) -> np.ndarray:
    """Reprojection error (px, mean endpoint-to-line distance) of every support."""
    errs = [line_reprojection_many(views, t.segment, t.supports)[0] for t in tracks]
    return np.concatenate(errs) if errs else np.zeros(0)


def views_from_reconstruction(rec, lines_by_name: dict[str, np.ndarray]) -> tuple[list[View], list[str]]:
    """Views of a pycolmap Reconstruction's registered images. Cameras with distortion
    are replaced by the pinhole camera with their calibration matrix and the 2D line
    endpoints are undistorted into it (``colmap.undistort``)."""
    from .colmap import undistort

    names, views = [], []
    for im in sorted(rec.images.values(), key=lambda x: x.name):
        if im.name not in lines_by_name or not im.has_pose:
            continue
        P = np.asarray(im.cam_from_world().matrix())
        cam = rec.cameras[im.camera_id]
        segs = np.asarray(lines_by_name[im.name], np.float64).reshape(-1, 2, 2)
        segs = undistort(cam, segs.reshape(-1, 2)).reshape(-1, 2, 2)
        views.append(View(cam.calibration_matrix(), P[:, :3], P[:, 3], segs))
        names.append(im.name)
    return views, names
