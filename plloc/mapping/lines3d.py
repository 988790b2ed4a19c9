"""3D line lifting (LIMAP-like): proposals, multi-view scoring, tracks, merging, refinement.

Given cameras and poses (a pycolmap Reconstruction or plain arrays), each image's 2D
segments and the line matches of image pairs, ``lift_lines`` returns 3D segments with
their tracks. Steps:

1. **proposals.** For a match (line i of image a, line j of image b): the intersection of
   the two planes through each camera centre and its 2D line. Its conditioning is the
   angle between the planes (near 0 when the 2D line is close to an epipolar line); below
   ``min_plane_angle`` it is degenerate and dropped. A proposal is kept when it
   reprojects onto line j. Point-guided proposals (beyond LIMAP's two-view ones; plloc's
   own): a robust 3D line through the triangulated points observed on a 2D line, which
   also rescues matches whose plane intersection is degenerate.
2. **multi-view scoring.** Every proposal is projected into all views; a view *agrees*
   when one of its 2D lines lies within ``score_dist`` px of the projection (both
   endpoints), within ``score_angle`` deg, overlapping it by at least ``score_overlap``
   of the 2D line's length, and the view does not see the line along its viewing rays
   (the angle between the 3D line and the ray to it is at least ``min_view_angle``:
   there the 2D line says little about depth). A proposal's score sums, over the views
   other than its own, 1 - distance / score_dist of the agreeing line. Each 2D line keeps
   its best proposal if at least ``min_views`` - 1 other views agree with it.
3. **tracks.** Greedy clustering, strongest proposals first: a 2D line joins the lines its
   best proposal agrees with, never two lines of one image in a track.
4. **aggregation.** A robust (IRLS) line through the members' proposals, weighted by score
   and conditioning; *completion*: every view is searched again for the 2D line that
   agrees with it (lines missed by the matcher join the track, members that disagree
   leave it); the segment spans the 10th-90th percentile of the supporting endpoints'
   rays.
5. **merging.** Tracks whose 3D lines are collinear and overlap (fragments of one edge)
   are merged when every support still agrees with the refitted line.
6. **refinement** (``refine``): joint least squares of each line with the cameras fixed:
   perpendicular distances of the supporting 2D endpoints to the projected line, weighted
   by the 2D line's length (a long segment pins its line more tightly), plus the distance
   of the 3D points observed on the supporting 2D lines to the 3D line (point-on-line),
   in pixels at their depth.
7. **filters.** Each support must reproject within ``max_reproj`` px and ``max_angle``
   deg and not be near-ray; tracks need ``min_views`` supporting images.

Coordinates: 2D in COLMAP pixels (undistorted, see ``views_from_reconstruction``), poses
``cam_from_world``, 3D in the world frame.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from ..config import check_range, check_types, config_from_dict
from ._lines3d_core import best_agreeing, points_near_segments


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
        pts = np.asarray(pts, np.float64).reshape(-1, 2)
        M = np.linalg.inv(self.K).T @ self.R  # pixel (homogeneous) -> world direction
        return pts @ M[:2] + M[2]

    def line_rays(self) -> np.ndarray:
        """Unit world rays through the endpoints of every 2D line (L x 2 x 3), cached."""
        cache = self.__dict__.get("_line_rays")
        if cache is None or cache[0] is not self.lines:
            r = self.rays(self.lines.reshape(-1, 2))
            r /= np.maximum(np.linalg.norm(r, axis=1, keepdims=True), 1e-12)
            cache = (self.lines, r.reshape(-1, 2, 3))
            self.__dict__["_line_rays"] = cache
        return cache[1]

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


@dataclass(frozen=True)
class LiftConfig:
    """Options of ``lift_lines`` (angles in degrees, distances in pixels)."""

    min_plane_angle: float = 2.0  # two-view proposals: smallest angle between the back-projected planes
    min_ray_angle: float = 10.0  # rays closer to the 3D line do not bound its extent
    min_view_angle: float = 15.0  # a view seeing the line within this of its rays does not support it
    max_reproj: float = 2.0  # final support check: mean endpoint distance to the projected line
    max_angle: float = 3.0
    score_dist: float = 1.5  # multi-view scoring / completion: a 2D line agrees within this ...
    score_angle: float = 3.0  # ... and this angle ...
    score_overlap: float = 0.5  # ... covering at least this share of the 2D line
    min_views: int = 4
    min_length_3d: float = 0.0
    merge_angle: float = 2.0  # collinear tracks within this angle are merge candidates
    refine: bool = True
    point_weight: float = 0.0  # point-on-line terms in the refinement (measured: no gain, README)

    def __post_init__(self):
        check_types(self)
        check_range(self.min_views, "min_views", 2)
        for name in (
            "min_plane_angle",
            "min_ray_angle",
            "min_view_angle",
            "max_angle",
            "score_angle",
            "merge_angle",
        ):
            check_range(getattr(self, name), name, 0.0, 90.0)
        for name in ("max_reproj", "score_dist"):
            check_range(getattr(self, name), name, 0.0)
        check_range(self.score_overlap, "score_overlap", 0.0, 1.0)
        check_range(self.min_length_3d, "min_length_3d", 0.0)
        check_range(self.point_weight, "point_weight", 0.0)

    @classmethod
    def from_dict(cls, options: dict) -> LiftConfig:
        return config_from_dict(cls, options, "line lifting")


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
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """3D segments (M x 2 x 3) for the line matches of one pair, which are valid, and
    their conditioning (sine of the angle between the two back-projected planes)."""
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
    return seg, ok, np.sqrt(np.clip(1 - cosang**2, 0, 1))


def _fit_line(
    points: np.ndarray, weights: np.ndarray | None = None, iters: int = 5
) -> tuple[np.ndarray, np.ndarray]:
    """Robust principal axis (centre, unit direction) of 3D points (IRLS, Cauchy weights)."""
    base = np.ones(len(points)) if weights is None else np.asarray(weights, np.float64)
    w = base.copy()
    c, d = points.mean(0), np.array([1.0, 0, 0])
    for _ in range(iters):
        c = (w[:, None] * points).sum(0) / max(w.sum(), 1e-12)
        q = (points - c) * np.sqrt(w)[:, None]
        d = np.linalg.svd(q, full_matrices=False)[2][0]
        r = np.linalg.norm(np.cross(points - c, d), axis=1)
        scale = max(np.median(r), 1e-6)
        w = base / (1.0 + (r / (2 * scale)) ** 2)
    return c, d


def _closest_on_line(c: np.ndarray, d: np.ndarray, origin: np.ndarray, dirs: np.ndarray) -> np.ndarray:
    """Parameter s along the 3D line c + s d of its closest points to rays (origin, unit dirs)."""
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
    off, idx = points_near_segments(
        np.ascontiguousarray(segs, np.float64), np.ascontiguousarray(xy, np.float64), max_dist
    )
    for li in np.flatnonzero(np.diff(off) >= min_points):
        P = X[idx[off[li] : off[li + 1]]]
        c, dirn = _fit_line(P)
        r = np.linalg.norm(np.cross(P - c, dirn), axis=1)
        if np.median(r) > 0.01 * max(np.ptp(P @ dirn), 1e-9) + 1e-3:
            continue  # not collinear in 3D (points of different surfaces)
        rays = view.line_rays()[li]
        if (np.abs(rays @ dirn) > np.cos(np.radians(conf.min_ray_angle))).any():
            continue
        s = _closest_on_line(c, dirn, view.center, rays)
        out[int(li)] = np.stack([c + s[0] * dirn, c + s[1] * dirn])
    return out


def points_on_lines(segs: np.ndarray, xy: np.ndarray, max_dist: float) -> np.ndarray:
    """L x P: 2D points within ``max_dist`` px of each segment (inside its extent)."""
    a, b = segs[:, 0], segs[:, 1]
    d = b - a
    ln = np.maximum(np.linalg.norm(d, axis=1), 1e-9)
    u = d / ln[:, None]
    rel = xy[None] - a[:, None]  # L x P x 2
    along_t = np.einsum("lpc,lc->lp", rel, u)
    perp = np.abs(rel[..., 0] * u[:, None, 1] - rel[..., 1] * u[:, None, 0])
    return (perp <= max_dist) & (along_t >= 0) & (along_t <= ln[:, None])


# ---- multi-view agreement ---------------------------------------------------------------------


class _ViewLines:
    """Per view: unit directions and lengths of its 2D lines (computed once)."""

    def __init__(self, view: View):
        self.view = view
        seg = view.lines.reshape(-1, 2, 2)
        d = seg[:, 1] - seg[:, 0]
        self.length = np.maximum(np.linalg.norm(d, axis=1), 1e-9)
        self.dir = d / self.length[:, None]
        self.seg = seg
        # lines sorted by direction angle in [0, pi): candidates of a projection are a range
        ang = np.mod(np.arctan2(self.dir[:, 1], self.dir[:, 0]), np.pi)
        self.order = np.argsort(ang, kind="stable")
        self.sorted_angle = ang[self.order]


def agreeing_lines(
    vl: _ViewLines, segs3d: np.ndarray, conf: LiftConfig, chunk: int = 4096
) -> tuple[np.ndarray, np.ndarray]:
    """``_agreeing_lines`` in chunks of proposals (bounded memory)."""
    if len(segs3d) <= chunk:
        return _agreeing_lines(vl, segs3d, conf)
    parts = [_agreeing_lines(vl, segs3d[i : i + chunk], conf) for i in range(0, len(segs3d), chunk)]
    return np.concatenate([p[0] for p in parts]), np.concatenate([p[1] for p in parts])


def _agreeing_lines(vl: _ViewLines, segs3d: np.ndarray, conf: LiftConfig) -> tuple[np.ndarray, np.ndarray]:
    """For each 3D segment (P x 2 x 3): the index of the 2D line of this view that agrees
    best with its projection (-1 when none) and that line's mean endpoint distance (px).

    Agreement: both endpoints of the 2D line within ``score_dist`` of the projected line,
    direction within ``score_angle``, at least ``score_overlap`` of the 2D line inside the
    projected segment, the 3D segment in front of the camera and not seen along the rays
    (``min_view_angle``)."""
    n = len(segs3d)
    best = np.full(n, -1, np.int64)
    bdist = np.full(n, np.inf)
    if n == 0 or len(vl.seg) == 0:
        return best, bdist
    v = vl.view
    p, z = v.project(segs3d.reshape(-1, 3))
    p, z = p.reshape(n, 2, 2), z.reshape(n, 2)
    d3 = segs3d[:, 1] - segs3d[:, 0]
    d3 /= np.maximum(np.linalg.norm(d3, axis=1, keepdims=True), 1e-12)
    ray = segs3d.mean(1) - v.center
    ray /= np.maximum(np.linalg.norm(ray, axis=1, keepdims=True), 1e-12)
    sharp = np.abs((d3 * ray).sum(1)) < np.cos(np.radians(conf.min_view_angle))
    valid = (z > 1e-6).all(1) & sharp & np.isfinite(p).all((1, 2))
    pd = p[:, 1] - p[:, 0]
    plen = np.linalg.norm(pd, axis=1)
    valid &= plen > 1.0
    idx = np.flatnonzero(valid)
    if len(idx) == 0:
        return best, bdist
    u = pd[idx] / plen[idx, None]
    qa = np.mod(np.arctan2(u[:, 1], u[:, 0]), np.pi)
    bi, bd = best_agreeing(
        np.ascontiguousarray(p[idx, 0]),
        np.ascontiguousarray(p[idx, 1]),
        qa,
        vl.sorted_angle,
        vl.order,
        np.ascontiguousarray(vl.seg, np.float64),
        vl.length,
        float(np.radians(conf.score_angle)),
        float(conf.score_dist),
        float(conf.score_overlap),
    )
    best[idx], bdist[idx] = bi, bd
    return best, bdist


# ---- lifting ------------------------------------------------------------------------------


class _UnionFind:
    def __init__(self):
        self.parent: dict = {}
        self.images: dict = {}

    def find(self, x):
        self.parent.setdefault(x, x)
        self.images.setdefault(x, {x[0]})
        while self.parent[x] != x:
            self.parent[x] = self.parent[self.parent[x]]
            x = self.parent[x]
        return x

    def union_if_disjoint(self, a, b) -> bool:
        """Join two clusters unless they hold lines of the same image."""
        ra, rb = self.find(a), self.find(b)
        if ra == rb:
            return True
        if self.images[ra] & self.images[rb]:
            return False
        self.parent[rb] = ra
        self.images[ra] |= self.images.pop(rb)
        return True


def _bounded(
    views: list[View], supports, c: np.ndarray, d: np.ndarray, conf: LiftConfig, min_cover: int = 2
) -> np.ndarray | None:
    """Segment of the 3D line c + s d that at least ``min_cover`` of the supporting images
    see: each image's supporting 2D segments are back-projected onto the line (their
    endpoints' rays, except rays within ``min_ray_angle`` of it) and the segment spans
    the part covered by ``min_cover`` of these intervals. Short fragments that are
    collinear with the line in each view but lie at different places along it do not
    stretch it; a line no two views see in common has no segment (None)."""
    cmax = np.cos(np.radians(conf.min_ray_angle))
    spans: dict[int, tuple[float, float]] = {}
    for img, li in supports:
        v = views[img]
        rays = v.line_rays()[li]
        if (np.abs(rays @ d) >= cmax).any():
            continue
        s0, s1 = _closest_on_line(c, d, v.center, rays)
        lo, hi = (s0, s1) if s0 <= s1 else (s1, s0)
        if img in spans:
            lo, hi = min(lo, spans[img][0]), max(hi, spans[img][1])
        spans[img] = (lo, hi)
    if len(spans) < min_cover:
        return None
    iv = np.array(list(spans.values()))
    events = np.r_[iv[:, 0], iv[:, 1]]
    delta = np.r_[np.ones(len(iv)), -np.ones(len(iv))]
    order = np.lexsort((-delta, events))  # at equal positions, openings first
    cover = np.cumsum(delta[order])
    pos = events[order]
    ok = np.flatnonzero(cover >= min_cover)
    if len(ok) == 0:
        return None
    lo, hi = pos[ok[0]], pos[min(ok[-1] + 1, len(pos) - 1)]
    if hi - lo <= 0:
        return None
    return np.stack([c + lo * d, c + hi * d])


def _complete_all(
    vls: list[_ViewLines], segs: list[np.ndarray], conf: LiftConfig, candidates: list[set[int]]
) -> list[list[tuple[int, int]]]:
    """For each 3D segment, the best agreeing 2D line of each of its candidate views
    (track completion)."""
    out: list[list[tuple[int, int]]] = [[] for _ in segs]
    if not segs:
        return out
    arr = np.array(segs)
    by_view: dict[int, list[int]] = {}
    for t, cand in enumerate(candidates):
        for k in cand:
            by_view.setdefault(k, []).append(t)
    for k in sorted(by_view):
        sel = np.array(by_view[k], np.int64)
        best, _ = agreeing_lines(vls[k], arr[sel], conf)
        for t, b in zip(sel, best, strict=True):
            if b >= 0:
                out[t].append((k, int(b)))
    for o in out:
        o.sort()
    return out


def _neighbours(line_matches: dict, n: int, hops: int = 2) -> list[np.ndarray]:
    """Per view, the views within ``hops`` image pairs of it (pairs of the line matches),
    itself excluded. Two hops: views that see an edge from far apart are rarely paired
    directly (castle-P19: one hop kept 378 of the 595 lines, 359 of the 542 confirmed), and
    the number of voting views stays bounded by the pairing, not the collection."""
    direct: list[set[int]] = [set() for _ in range(n)]
    for a, b in line_matches:
        direct[a].add(b)
        direct[b].add(a)
    out = []
    for v in range(n):
        reach, frontier = set(direct[v]), set(direct[v])
        for _ in range(hops - 1):
            frontier = set().union(*(direct[u] for u in frontier)) - reach - {v} if frontier else set()
            reach |= frontier
        reach.discard(v)
        out.append(np.array(sorted(reach), np.int64))
    return out


def _ranges(starts: np.ndarray, stops: np.ndarray) -> np.ndarray:
    """The concatenation of ``arange(a, b)`` over (a, b) in zip(starts, stops)."""
    lens = np.maximum(np.asarray(stops, np.int64) - starts, 0)
    if lens.sum() == 0:
        return np.zeros(0, np.int64)
    offs = np.repeat(np.asarray(starts, np.int64) - np.cumsum(lens) + lens, lens)
    return offs + np.arange(int(lens.sum()))


def _collect_proposals(views, line_matches, conf, guided):
    """Node (image, line) -> list of (segment, conditioning)."""
    props: dict[tuple[int, int], list[tuple[np.ndarray, float]]] = {}
    for (a, b), m in line_matches.items():
        if len(m) == 0:
            continue
        m = np.asarray(m, np.int64)
        for (x, y), mm in (((a, b), m), ((b, a), m[:, ::-1])):
            seg, ok, cond = two_view_proposals(views[x], views[y], mm, conf)
            for (i, _j), s, c in zip(mm[ok], seg[ok], cond[ok], strict=True):
                props.setdefault((x, int(i)), []).append((s, float(c)))
    for x, g in guided.items():
        for i, s in g.items():
            props.setdefault((x, int(i)), []).append((s, 1.0))
    return props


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
        point_obs: optional image index -> (N x 2 observations, N x 3 triangulated points
            [, N point ids]): point-guided proposals, and point-on-line terms in the
            refinement (ids tell which observations in different images are one point).
    """
    conf = config or LiftConfig()
    point_obs = point_obs or {}
    guided = {k: point_guided_proposals(views[k], obs[0], obs[1], conf) for k, obs in point_obs.items()}
    props = _collect_proposals(views, line_matches, conf, guided)
    if not props:
        return []
    vls = [_ViewLines(v) for v in views]

    # multi-view scoring: view by view, each proposal in the views that neighbour its own
    # (the image pairs of the line matches): linear in the number of views
    adj = _neighbours(line_matches, len(views))
    nodes = sorted(props)
    flat = [(n, s, c) for n in nodes for s, c in props[n]]
    segs = np.array([s for _, s, _ in flat])
    owner = np.array([n[0] for n, _, _ in flat])
    score = np.zeros(len(flat))
    hit_p, hit_v, hit_l = [], [], []
    # proposals are sorted by their view: view u owns proposals by_owner[u]:by_owner[u + 1]
    by_owner = np.searchsorted(owner, np.arange(len(views) + 1))
    for k, vl in enumerate(vls):
        sel = _ranges(by_owner[adj[k]], by_owner[adj[k] + 1])  # never the proposal's own view
        if len(sel) == 0:
            continue
        best, dist = agreeing_lines(vl, segs[sel], conf)
        ok = best >= 0
        hit_p.append(sel[ok])
        hit_v.append(np.full(int(ok.sum()), k, np.int64))
        hit_l.append(best[ok])
        score[sel[ok]] += 1.0 - dist[ok] / max(conf.score_dist, 1e-9)
    hp = np.concatenate(hit_p) if hit_p else np.zeros(0, np.int64)
    order = np.argsort(hp, kind="stable")
    hp = hp[order]
    hv = (np.concatenate(hit_v) if hit_v else np.zeros(0, np.int64))[order]
    hl = (np.concatenate(hit_l) if hit_l else np.zeros(0, np.int64))[order]
    first = np.searchsorted(hp, np.arange(len(flat) + 1))  # CSR: agreements of proposal j
    nviews = np.diff(first)
    start = 0
    best_of: dict[tuple[int, int], int] = {}
    for n in nodes:
        k = len(props[n])
        j = start + int(np.argmax(score[start : start + k] + 1e-3 * np.array([c for _, c in props[n]])))
        if nviews[j] >= conf.min_views - 1:
            best_of[n] = j
        start += k

    # tracks: strongest proposals first, one line per image
    uf = _UnionFind()
    for n in sorted(best_of, key=lambda m: -score[best_of[m]]):
        j = best_of[n]
        uf.find(n)
        for q in range(first[j], first[j + 1]):
            uf.union_if_disjoint(n, (int(hv[q]), int(hl[q])))
    groups: dict = {}
    for n in best_of:
        groups.setdefault(uf.find(n), []).append(n)

    fitted = []
    for members in groups.values():
        pts = np.concatenate([segs[best_of[m]] for m in members])
        w = np.repeat([max(score[best_of[m]], 1e-3) * flat[best_of[m]][2] for m in members], 2)
        c, d = _fit_line(pts, w)
        seg = _bounded(views, members, c, d, conf)
        if seg is not None:
            near = set()
            for img, _ in members:  # completion searches the members' views and their neighbours
                near.add(img)
                near.update(adj[img].tolist())
            fitted.append((c, d, seg, near))
    tracks = []
    completed = _complete_all(vls, [f[2] for f in fitted], conf, [f[3] for f in fitted])
    for (c, d, _, _), sup in zip(fitted, completed, strict=True):
        if len({i for i, _ in sup}) < conf.min_views:
            continue
        seg = _bounded(views, sup, c, d, conf)
        if seg is not None:
            tracks.append(LineTrack(seg, sup))
    tracks = _merge_collinear(views, vls, tracks, conf)
    if conf.refine and tracks:
        refined = refine_segments(views, tracks, point_obs, conf.point_weight)
        for k, seg in enumerate(refined):
            d2 = (seg[1] - seg[0]) / max(np.linalg.norm(seg[1] - seg[0]), 1e-12)
            b = _bounded(views, tracks[k].supports, seg[0], d2, conf)
            tracks[k] = LineTrack(tracks[k].segment if b is None else b, tracks[k].supports)
    ok = _supports_ok(views, tracks, conf)
    out = []
    for tr, keep in zip(tracks, ok, strict=True):
        seg = tr.segment
        sup = [s for s, k in zip(tr.supports, keep, strict=True) if k]
        if len({i for i, _ in sup}) < conf.min_views or np.linalg.norm(seg[1] - seg[0]) <= conf.min_length_3d:
            continue
        out.append(LineTrack(seg, sup))
    return out


def _supports_ok(views: list[View], tracks: list[LineTrack], conf: LiftConfig) -> list[np.ndarray]:
    """``_support_ok`` for every support of every track, batched per view."""
    rows = [(k, i, li) for k, t in enumerate(tracks) for i, li in t.supports]
    if not rows:
        return [np.zeros(0, bool) for _ in tracks]
    r = np.array(rows, np.int64)
    segs = np.array([t.segment for t in tracks]).reshape(-1, 2, 3)
    good = np.zeros(len(r), bool)
    cos_sharp = np.cos(np.radians(conf.min_view_angle))
    for i in np.unique(r[:, 1]):
        sel = np.flatnonzero(r[:, 1] == i)
        v = views[i]
        seg, l2 = segs[r[sel, 0]], v.lines[r[sel, 2]]
        dist, ang, ov = line_reprojection(v, seg, l2)
        p, _ = v.project(seg.reshape(-1, 3))
        p = p.reshape(-1, 2, 2)
        u = p[:, 1] - p[:, 0]
        plen = np.maximum(np.linalg.norm(u, axis=1), 1e-9)
        u = u / plen[:, None]
        t = ((l2 - p[:, :1]) * u[:, None]).sum(-1)
        inside = np.minimum(t.max(1), plen) - np.maximum(t.min(1), 0.0)
        llen = np.maximum(np.linalg.norm(l2[:, 1] - l2[:, 0], axis=1), 1e-9)
        d = seg[:, 1] - seg[:, 0]
        d = d / np.maximum(np.linalg.norm(d, axis=1, keepdims=True), 1e-12)
        ray = seg.mean(1) - v.center
        ray = ray / np.maximum(np.linalg.norm(ray, axis=1, keepdims=True), 1e-12)
        sharp = np.abs((d * ray).sum(1)) < cos_sharp
        good[sel] = (
            (dist <= conf.max_reproj)
            & (ang <= conf.max_angle)
            & ov
            & (inside >= conf.score_overlap * llen)
            & sharp
        )
    out, start = [], 0
    for t in tracks:
        out.append(good[start : start + len(t.supports)])
        start += len(t.supports)
    return out


def _support_ok(view: View, seg: np.ndarray, li: int, conf: LiftConfig) -> bool:
    """Final check of one support: reprojection distance and angle, at least
    ``score_overlap`` of the 2D line inside the projected segment, not near-ray."""
    dist, ang, ov = line_reprojection(view, seg[None], view.lines[li][None])
    if ov[0]:
        p, _ = view.project(seg)
        u = p[1] - p[0]
        plen = max(float(np.linalg.norm(u)), 1e-9)
        u = u / plen
        l2 = view.lines[li]
        t = (l2 - p[0]) @ u
        inside = min(t.max(), plen) - max(t.min(), 0.0)
        ov[0] = inside >= conf.score_overlap * max(float(np.linalg.norm(l2[1] - l2[0])), 1e-9)
    d = (seg[1] - seg[0]) / max(np.linalg.norm(seg[1] - seg[0]), 1e-12)
    ray = seg.mean(0) - view.center
    ray /= max(np.linalg.norm(ray), 1e-12)
    sharp = abs(d @ ray) < np.cos(np.radians(conf.min_view_angle))
    return bool(dist[0] <= conf.max_reproj and ang[0] <= conf.max_angle and ov[0] and sharp)


def _merge_candidates(mid: np.ndarray, ln: np.ndarray, u: np.ndarray, max_angle: float) -> np.ndarray:
    """Pairs (i < j, in lexicographic order) of near-parallel segments whose midpoints are
    close enough for ``_merge_collinear``'s tests to pass: those tests (j's midpoint within
    0.02 max(len) of i's line, j's span within i's extended by 0.1 len_i) imply
    ``|mid_i - mid_j| <= 0.6 len_i + 0.5 len_j + 0.02 max(len) <= 0.62 (len_i + len_j)``,
    which for the shorter j of a pair is at most 1.24 len_i. A k-d tree finds them in
    about linear time; an all-pairs angle matrix was quadratic in memory (50k tracks: 20 GB)."""
    from scipy.spatial import cKDTree

    tree = cKDTree(mid)
    near = tree.query_ball_point(mid, 1.24 * ln * (1 + 1e-9) + 1e-12)
    cos_min = np.cos(np.radians(max_angle))
    out = set()
    for i, js in enumerate(near):
        js = np.asarray(js, np.int64)
        js = js[(js != i) & (ln[js] <= ln[i])]
        js = js[np.abs(u[js] @ u[i]) >= cos_min]
        out.update((min(i, j), max(i, j)) for j in js.tolist())
    return np.array(sorted(out), np.int64).reshape(-1, 2)


def _merge_collinear(views, vls, tracks: list[LineTrack], conf: LiftConfig) -> list[LineTrack]:
    """Merge tracks whose 3D segments are collinear and overlap, when every support of
    both agrees with the line refitted to their union."""
    if len(tracks) < 2:
        return tracks
    segs = np.array([t.segment for t in tracks])
    d = segs[:, 1] - segs[:, 0]
    ln = np.maximum(np.linalg.norm(d, axis=1), 1e-12)
    u = d / ln[:, None]
    mid = segs.mean(1)
    parent = list(range(len(tracks)))

    def find(x):
        while parent[x] != x:
            parent[x] = parent[parent[x]]
            x = parent[x]
        return x

    for i, j in _merge_candidates(mid, ln, u, conf.merge_angle):
        # close in space: j's midpoint within 2 % of i's length from i's line, and overlapping
        rel = mid[j] - segs[i, 0]
        off = np.linalg.norm(rel - (rel @ u[i]) * u[i])
        if off > 0.02 * max(ln[i], ln[j]):
            continue
        t = (segs[j] - segs[i, 0]) @ u[i]
        if max(t.min(), 0) > min(t.max(), ln[i]) + 0.1 * ln[i]:
            continue
        ri, rj = find(i), find(j)
        if ri == rj:
            continue
        sup = sorted(set(tracks[ri].supports) | set(tracks[rj].supports))
        pts = np.concatenate([tracks[ri].segment, tracks[rj].segment])
        c, dd = _fit_line(pts)
        seg = _bounded(views, sup, c, dd, conf)
        if seg is None or not all(_support_ok(views[a], seg, b, conf) for a, b in sup):
            continue
        tracks[ri] = LineTrack(seg, sup)
        parent[rj] = ri
    return [tracks[k] for k in range(len(tracks)) if find(k) == k]


def refine_segments(
    views: list[View],
    tracks: list[LineTrack],
    point_obs: dict[int, tuple[np.ndarray, np.ndarray]] | None = None,
    point_weight: float = 1.0,
    iterations: int = 10,
) -> list[np.ndarray]:
    """Refine 3D segments with fixed cameras, all tracks at once (batched Levenberg-
    Marquardt, Cauchy-robust, numeric Jacobian). Residuals of a track: the perpendicular
    distances (px) of its supporting 2D endpoints to the projected line, weighted by
    sqrt(2D length / 30 px) (a long segment pins its line more tightly), and, weighted by
    ``point_weight``, the distances of the 3D points observed on the supporting 2D lines
    (within 1.5 px) of at least two of the track's views to the 3D line, in pixels at
    their depth. A track keeps its refined
    segment only when its robust cost went down."""
    T = len(tracks)
    x = np.array([t.segment for t in tracks], np.float64).reshape(T, 6)
    Ps = [v.K @ np.c_[v.R, v.t] for v in views]
    rows_t, rows_P, rows_xy, rows_w = [], [], [], []
    pts_t, pts_X, pts_s = [], [], []
    for k, tr in enumerate(tracks):
        for i, li in tr.supports:
            l2 = views[i].lines[li]
            w = np.sqrt(max(float(np.linalg.norm(l2[1] - l2[0])), 1.0) / 30.0)
            for e in l2:
                rows_t.append(k)
                rows_P.append(i)
                rows_xy.append(e)
                rows_w.append(w)
        if not (point_obs and point_weight > 0):
            continue
        # 3D points observed on the track's 2D lines in at least two of its views (a point
        # seen on the line in one view only may lie on a surface behind an occluding edge)
        seen: dict = {}
        for i, li in tr.supports:
            if i not in point_obs:
                continue
            xy, X, ids = point_obs[i] if len(point_obs[i]) == 3 else (*point_obs[i], None)
            on = np.flatnonzero(points_on_lines(views[i].lines[li][None], xy, 1.5)[0])
            for q in on:
                key = int(ids[q]) if ids is not None else tuple(np.round(X[q], 9))
                seen.setdefault(key, [X[q], set(), i])[1].add(i)
        for X, imgs, i in seen.values():
            if len(imgs) >= 2:
                v = views[i]
                z = X @ v.R[2] + v.t[2]
                f = 0.5 * (v.K[0, 0] + v.K[1, 1])
                pts_t.append(k)
                pts_X.append(X[None])
                pts_s.append(np.array([point_weight * f / max(z, 1e-6)]))
    rt, rw = np.array(rows_t), np.array(rows_w)
    rP = np.stack([Ps[i] for i in rows_P])
    rxy = np.array(rows_xy)
    pt = np.array(pts_t, np.int64)
    pX = np.concatenate(pts_X) if pts_X else np.zeros((0, 3))
    ps = np.concatenate(pts_s) if pts_s else np.zeros(0)

    def residuals(xx: np.ndarray) -> np.ndarray:
        A, B = xx[rt, :3], xx[rt, 3:]
        pa = np.einsum("rij,rj->ri", rP, np.c_[A, np.ones(len(A))])
        pb = np.einsum("rij,rj->ri", rP, np.c_[B, np.ones(len(B))])
        pa, pb = pa[:, :2] / pa[:, 2:3], pb[:, :2] / pb[:, 2:3]
        d = pb - pa
        n = np.c_[-d[:, 1], d[:, 0]] / np.maximum(np.linalg.norm(d, axis=1, keepdims=True), 1e-9)
        r_lines = rw * ((rxy - pa) * n).sum(1)
        if not len(pt):
            return r_lines
        a, bb = xx[pt, :3], xx[pt, 3:]
        u = (bb - a) / np.maximum(np.linalg.norm(bb - a, axis=1, keepdims=True), 1e-12)
        rel = pX - a
        perp = rel - (rel * u).sum(1, keepdims=True) * u
        return np.r_[r_lines, ps * np.sqrt((perp**2).sum(1) + 1e-12)]

    owner = np.r_[rt, pt]

    def cost(r: np.ndarray) -> np.ndarray:  # Cauchy, scale 1 px, per track
        return np.bincount(owner, np.log1p(r**2), minlength=T)

    r = residuals(x)
    c0 = cost(r)
    lam = np.full(T, 1e-3)
    scale = np.maximum(np.abs(x), 1.0) * 1e-6
    for _ in range(iterations):
        J = np.empty((len(r), 6))
        for j in range(6):
            xp = x.copy()
            xp[:, j] += scale[:, j]
            J[:, j] = (residuals(xp) - r) / scale[owner, j]
        wr = 1.0 / (1.0 + r**2)  # IRLS weights of the Cauchy loss
        JTJ = np.zeros((T, 6, 6))
        JTr = np.zeros((T, 6))
        np.add.at(JTJ, owner, (wr[:, None, None] * J[:, :, None] * J[:, None, :]))
        np.add.at(JTr, owner, wr[:, None] * J * r[:, None])
        H = JTJ + lam[:, None, None] * (
            np.eye(6)[None] * (np.diagonal(JTJ, axis1=1, axis2=2)[:, :, None] + 1e-9)
        )
        step = -np.linalg.solve(H, JTr[..., None])[..., 0]
        x_new = x + step
        r_new = residuals(x_new)
        c_new = cost(r_new)
        better = np.isfinite(c_new) & (c_new < cost(r))
        x = np.where(better[:, None], x_new, x)
        lam = np.where(better, lam * 0.3, lam * 10)
        r = residuals(x)
    keep = cost(r) < c0
    out = np.where(keep[:, None], x, np.array([t.segment for t in tracks]).reshape(T, 6))
    return [o.reshape(2, 3) for o in out]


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
    are replaced by the pinhole camera with their calibration matrix and the 2D lines are
    undistorted into it (``colmap.undistort_segments``)."""
    from .colmap import undistort_segments

    names, views = [], []
    for im in sorted(rec.images.values(), key=lambda x: x.name):
        if im.name not in lines_by_name or not im.has_pose:
            continue
        P = np.asarray(im.cam_from_world().matrix())
        cam = rec.cameras[im.camera_id]
        segs = np.asarray(lines_by_name[im.name], np.float64).reshape(-1, 2, 2)
        segs = undistort_segments(cam, segs)
        views.append(View(cam.calibration_matrix(), P[:, :3], P[:, 3], segs))
        names.append(im.name)
    return views, names
