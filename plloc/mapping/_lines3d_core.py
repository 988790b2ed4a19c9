"""Numba kernel of the multi-view agreement test of ``lines3d.agreeing_lines``.

For each projected 3D segment (a query), the 2D lines of one view are searched among
those whose direction is within the angle tolerance (a range of the lines sorted by
direction, three ranges to wrap around pi), and the one closest to the projection that
passes the distance and overlap tests is kept.
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit


@njit(cache=True, nogil=True)
def best_agreeing(q0, q1, q_angle, sorted_angle, order, seg, length, tol, max_dist, min_overlap):
    """q0, q1: Q x 2 projected endpoints; q_angle: Q directions in [0, pi); sorted_angle,
    order: the view's line directions sorted and their indices; seg: L x 2 x 2; length: L.
    Returns (best line index or -1, its mean endpoint distance)."""
    nq = q0.shape[0]
    best = np.full(nq, -1, np.int64)
    bdist = np.full(nq, np.inf)
    for i in range(nq):
        ax, ay = q0[i, 0], q0[i, 1]
        dx, dy = q1[i, 0] - ax, q1[i, 1] - ay
        plen = math.sqrt(dx * dx + dy * dy)
        if plen <= 1.0:
            continue
        ux, uy = dx / plen, dy / plen
        nx, ny = -uy, ux
        for shift in (0.0, math.pi, -math.pi):
            lo = np.searchsorted(sorted_angle, q_angle[i] - tol + shift, side="left")
            hi = np.searchsorted(sorted_angle, q_angle[i] + tol + shift, side="right")
            for k in range(lo, hi):
                li = order[k]
                ex0, ey0 = seg[li, 0, 0] - ax, seg[li, 0, 1] - ay
                ex1, ey1 = seg[li, 1, 0] - ax, seg[li, 1, 1] - ay
                d0 = abs(ex0 * nx + ey0 * ny)
                d1 = abs(ex1 * nx + ey1 * ny)
                if d0 > max_dist or d1 > max_dist:
                    continue
                t0 = ex0 * ux + ey0 * uy
                t1 = ex1 * ux + ey1 * uy
                lo_t, hi_t = min(t0, t1), max(t0, t1)
                inside = min(hi_t, plen) - max(lo_t, 0.0)
                if inside < min_overlap * length[li]:
                    continue
                md = 0.5 * (d0 + d1)
                if md < bdist[i]:
                    bdist[i] = md
                    best[i] = li
    return best, bdist


@njit(cache=True, nogil=True)
def points_near_segments(segs, xy, max_dist):
    """CSR (offsets L+1, indices) of the points within ``max_dist`` px of each segment,
    inside its extent (the projection onto the segment falls between its endpoints)."""
    nl, npt = segs.shape[0], xy.shape[0]
    counts = np.zeros(nl + 1, np.int64)
    idx = np.empty(0, np.int64)
    hits = []
    for li in range(nl):
        ax, ay = segs[li, 0, 0], segs[li, 0, 1]
        dx, dy = segs[li, 1, 0] - ax, segs[li, 1, 1] - ay
        ln = math.sqrt(dx * dx + dy * dy)
        if ln < 1e-9:
            continue
        ux, uy = dx / ln, dy / ln
        for p in range(npt):
            rx, ry = xy[p, 0] - ax, xy[p, 1] - ay
            t = rx * ux + ry * uy
            if t < 0 or t > ln:
                continue
            if abs(rx * uy - ry * ux) <= max_dist:
                hits.append((li, p))
                counts[li + 1] += 1
    offsets = np.cumsum(counts)
    idx = np.empty(len(hits), np.int64)
    fill = offsets[:-1].copy()
    for li, p in hits:
        idx[fill[li]] = p
        fill[li] += 1
    return offsets, idx
