"""Judging 3D line maps: held-out views and, on synthetic scenes, the true geometry.

Held-out views (real scenes with GT cameras): the map is built from some views; every 3D
segment is projected into the other views and sampled every 2 px along its visible
part; a sample is *supported* when a segment of OpenCV's LSD in that image passes within
``max_dist`` px with a direction within ``max_angle`` deg. A 3D segment is *visible* in a
held-out view when at least ``min_length`` px of it project inside the image, in front of
the camera, and *confirmed* when, over the held-out views that see it, the median
supported fraction is >= 0.5. Precision = confirmed / visible. A line that lies along
its cameras' viewing rays reprojects well into its own views and is wrong in depth; in
held-out views it lands away from the edge.

``near_ray_fraction``: share of 3D lines within 20 deg of the viewing ray of one of the
cameras that built them (degenerate, depth-unreliable triangulations).

Synthetic scenes (``plloc.synthetic``, exact geometry, metres): LIMAP's line-map metrics,
the share of 3D line length within 1 / 5 / 10 mm of the true surfaces (precision) and the
length of the true geometric edges (quad boundaries) within 5 mm of a 3D line (recall).

Coordinates: COLMAP pixels, ``cam_from_world`` poses, world metres.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass
class HeldOutView:
    """A view the map was not built from: K (3x3), cam_from_world R, t, size, 2D lines."""

    K: np.ndarray
    R: np.ndarray
    t: np.ndarray
    width: int
    height: int
    lines: np.ndarray  # L x 2 x 2 detected segments (COLMAP pixels)

    @property
    def center(self) -> np.ndarray:
        return -self.R.T @ self.t


def opencv_lsd(image: np.ndarray) -> np.ndarray:
    """OpenCV's LSD at its defaults, in COLMAP pixels (L x 2 x 2)."""
    import cv2

    grey = image if image.ndim == 2 else cv2.cvtColor(image, cv2.COLOR_RGB2GRAY)
    segs = cv2.createLineSegmentDetector().detect(grey)[0]
    return np.zeros((0, 2, 2)) if segs is None else segs.reshape(-1, 2, 2).astype(np.float64) + 0.5


def _clip_near(seg: np.ndarray, R, t, near: float = 1e-3) -> np.ndarray | None:
    """The part of a 3D segment in front of the camera (z > near), or None."""
    z = seg @ R[2] + t[2]
    if (z <= near).all():
        return None
    if (z > near).all():
        return seg
    a, b = (seg[0], seg[1]) if z[0] > near else (seg[1], seg[0])
    za, zb = (z[0], z[1]) if z[0] > near else (z[1], z[0])
    s = (za - near) / (za - zb)
    return np.stack([a, a + s * (b - a)])


def _clip_rect(p: np.ndarray, w: float, h: float) -> np.ndarray | None:
    """Liang-Barsky clipping of a 2D segment to [0, w] x [0, h]."""
    d = p[1] - p[0]
    t0, t1 = 0.0, 1.0
    for q, r in ((-d[0], p[0, 0]), (d[0], w - p[0, 0]), (-d[1], p[0, 1]), (d[1], h - p[0, 1])):
        if q == 0:
            if r < 0:
                return None
            continue
        u = r / q
        if q < 0:
            t0 = max(t0, u)
        else:
            t1 = min(t1, u)
        if t0 > t1:
            return None
    return np.stack([p[0] + t0 * d, p[0] + t1 * d])


def visible_projection(view: HeldOutView, seg3d: np.ndarray) -> tuple[np.ndarray, np.ndarray] | None:
    """(visible 2D part 2 x 2, the 3D part in front of the camera 2 x 3) of a 3D segment in a
    view, or None when no part of it is in front of the camera and inside the image."""
    seg = _clip_near(np.asarray(seg3d, np.float64), view.R, view.t)
    if seg is None:
        return None
    xc = seg @ view.R.T + view.t
    p = xc @ view.K.T
    p = p[:, :2] / p[:, 2:3]
    q = _clip_rect(p, view.width, view.height)
    return None if q is None else (q, seg)


def project_segment(view: HeldOutView, seg3d: np.ndarray) -> np.ndarray | None:
    """Visible 2D part (2 x 2) of a 3D segment in a view, or None."""
    vis = visible_projection(view, seg3d)
    return None if vis is None else vis[0]


def support_fraction(
    seg2d: np.ndarray, lines: np.ndarray, max_dist: float = 2.0, max_angle: float = 5.0, step: float = 2.0
) -> float:
    """Share of the samples of a 2D segment (every ``step`` px) that a detected segment
    passes within ``max_dist`` px of, with a direction within ``max_angle`` deg."""
    d = seg2d[1] - seg2d[0]
    length = float(np.linalg.norm(d))
    if length < 1e-9 or len(lines) == 0:
        return 0.0
    u = d / length
    n = max(int(length / step) + 1, 5)
    samples = seg2d[0] + np.linspace(0, 1, n)[:, None] * d
    ld = lines[:, 1] - lines[:, 0]
    ll = np.maximum(np.linalg.norm(ld, axis=1), 1e-9)
    cand = np.abs(ld @ u) / ll >= np.cos(np.radians(max_angle))
    # coarse spatial filter: candidates near the segment's bounding box
    lo, hi = seg2d.min(0) - max_dist, seg2d.max(0) + max_dist
    cand &= (np.maximum(lines[:, 0], lines[:, 1]) >= lo).all(1) & (
        np.minimum(lines[:, 0], lines[:, 1]) <= hi
    ).all(1)
    if not cand.any():
        return 0.0
    a, v, lv = lines[cand, 0], ld[cand], ll[cand]
    rel = samples[:, None] - a[None]  # S x C x 2
    tt = np.clip((rel * v[None]).sum(-1) / lv[None] ** 2, 0, 1)
    dist = np.linalg.norm(rel - tt[..., None] * v[None], axis=-1)
    return float((dist.min(1) <= max_dist).mean())


def evaluate_held_out(
    segments: np.ndarray,
    views: list[HeldOutView],
    min_length: float = 10.0,
    max_dist: float = 2.0,
    max_angle: float = 5.0,
) -> dict:
    """Lines / visible / confirmed / precision of 3D segments (T x 2 x 3) in held-out views.
    Also returns the per-segment median support (NaN when not visible)."""
    med = np.full(len(segments), np.nan)
    for k, seg in enumerate(np.asarray(segments, np.float64).reshape(-1, 2, 3)):
        fr = []
        for v in views:
            p = project_segment(v, seg)
            if p is None or np.linalg.norm(p[1] - p[0]) < min_length:
                continue
            fr.append(support_fraction(p, v.lines, max_dist, max_angle))
        if fr:
            med[k] = float(np.median(fr))
    visible = int(np.isfinite(med).sum())
    confirmed = int((med >= 0.5).sum())
    return {
        "lines": len(segments),
        "visible": visible,
        "confirmed": confirmed,
        "precision": confirmed / visible if visible else float("nan"),
        "median_support": med,
    }


def near_ray_fraction(
    segments: np.ndarray, centers_per_segment: list[np.ndarray], angle: float = 20.0
) -> float:
    """Share of 3D segments within ``angle`` deg of the ray from one of their cameras
    (N_k x 3 centres per segment) to the segment's midpoint."""
    if len(segments) == 0:
        return float("nan")
    cos = np.cos(np.radians(angle))
    near = 0
    for seg, centers in zip(np.asarray(segments).reshape(-1, 2, 3), centers_per_segment, strict=True):
        d = seg[1] - seg[0]
        d = d / max(np.linalg.norm(d), 1e-12)
        rays = seg.mean(0) - np.asarray(centers).reshape(-1, 3)
        rays /= np.maximum(np.linalg.norm(rays, axis=1, keepdims=True), 1e-12)
        near += bool((np.abs(rays @ d) >= cos).any())
    return near / len(segments)


def surface_distance(scene, pts: np.ndarray) -> np.ndarray:
    """Exact distance of each point (N x 3) to the nearest quad of a synthetic scene."""
    best = np.full(len(pts), np.inf)
    for q in scene.quads:
        rel = pts - q.origin
        a = np.clip(rel @ q.u / (q.u @ q.u), 0, 1)
        b = np.clip(rel @ q.v / (q.v @ q.v), 0, 1)
        closest = q.origin + a[:, None] * q.u + b[:, None] * q.v
        best = np.minimum(best, np.linalg.norm(pts - closest, axis=1))
    return best


def _point_segment_distance(pts: np.ndarray, segs: np.ndarray) -> np.ndarray:
    """Distance of each point to the nearest of the segments (P, S x 2 x 3), in chunks."""
    out = np.full(len(pts), np.inf)
    if len(segs) == 0:
        return out
    a, d = segs[:, 0], segs[:, 1] - segs[:, 0]
    dd = np.maximum((d * d).sum(1), 1e-18)
    for i in range(0, len(pts), 2048):
        p = pts[i : i + 2048]
        rel = p[:, None] - a[None]
        t = np.clip((rel * d[None]).sum(-1) / dd[None], 0, 1)
        out[i : i + 2048] = np.linalg.norm(rel - t[..., None] * d[None], axis=-1).min(1)
    return out


def synthetic_line_metrics(segments: np.ndarray, scene, step: float = 0.005) -> dict:
    """LIMAP's line-map metrics against a synthetic scene's exact geometry (metres):
    share of 3D line length within 1 / 5 / 10 mm of the surfaces, and the length (m) and
    share of the scene's geometric edges within 5 mm of a 3D line."""
    segs = np.asarray(segments, np.float64).reshape(-1, 2, 3)
    out = {}
    if len(segs):
        pts, wts = [], []
        for s in segs:
            length = float(np.linalg.norm(s[1] - s[0]))
            n = max(int(length / step), 1)
            tt = (np.arange(n) + 0.5) / n
            pts.append(s[0] + tt[:, None] * (s[1] - s[0]))
            wts.append(np.full(n, length / n))
        pts, wts = np.concatenate(pts), np.concatenate(wts)
        dist = surface_distance(scene, pts)
        for mm in (1, 5, 10):
            out[f"precision@{mm}mm"] = float(wts[dist <= mm / 1000].sum() / wts.sum())
        out["length_m"] = float(wts.sum())
    else:
        out.update(
            {"precision@1mm": float("nan"), "precision@5mm": float("nan"), "precision@10mm": float("nan")}
        )
        out["length_m"] = 0.0
    edges = []
    for q in scene.quads:
        c = [q.origin, q.origin + q.u, q.origin + q.u + q.v, q.origin + q.v]
        edges += [np.stack([c[i], c[(i + 1) % 4]]) for i in range(4)]
    edges = np.array(edges)
    epts, ew = [], []
    for e in edges:
        length = float(np.linalg.norm(e[1] - e[0]))
        n = max(int(length / 0.01), 1)
        tt = (np.arange(n) + 0.5) / n
        epts.append(e[0] + tt[:, None] * (e[1] - e[0]))
        ew.append(np.full(n, length / n))
    epts, ew = np.concatenate(epts), np.concatenate(ew)
    covered = _point_segment_distance(epts, segs) <= 0.005
    out["recall_m"] = float(ew[covered].sum())
    out["recall"] = float(ew[covered].sum() / ew.sum())
    return out
