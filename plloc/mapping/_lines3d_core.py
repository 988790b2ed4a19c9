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
