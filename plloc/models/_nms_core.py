"""Numba kernel of DKD's non-maximum suppression on the CPU.

``topk_nms`` gives the same strongest ``k`` maxima as ``upal.simple_nms`` (SuperPoint's
NMS: local maxima, then two rounds that recover maxima among the scores left outside the
suppressed areas) followed by top-k. ``max_pool2d`` is slow on one-channel images on a
CPU; here the first round is one separable max filter and the recovery rounds only visit
the pixels that can still reach the top k: with T the k-th largest first-round maximum,
a pixel below T can neither enter the top k nor change whether a pixel above T is a
maximum or suppressed (its window max or suppressor would have to be above it).
"""

from __future__ import annotations

import numpy as np
from numba import njit, prange


@njit(cache=True, parallel=True, nogil=True)
def _max_filter(a, r):
    """(2r+1) x (2r+1) max filter, -inf outside the image (max_pool2d's padding)."""
    h, w = a.shape
    tmp = np.empty_like(a)
    out = np.empty_like(a)
    for i in prange(h):
        for j in range(w):
            m = -np.inf
            for k in range(max(j - r, 0), min(j + r + 1, w)):
                if a[i, k] > m:
                    m = a[i, k]
            tmp[i, j] = m
    for i in prange(h):
        lo, hi = max(i - r, 0), min(i + r + 1, h)
        for j in range(w):
            m = -np.inf
            for k in range(lo, hi):
                if tmp[k, j] > m:
                    m = tmp[k, j]
            out[i, j] = m
    return out


@njit(cache=True, nogil=True)
def topk_nms(scores, r, k, border):
    """NMS map (H x W float32: scores at kept maxima, 0 elsewhere) that is exact for its
    k largest values outside a ``border``-pixel frame (which the caller clears); maxima
    below the k-th largest first-round maximum inside the frame are dropped."""
    h, w = scores.shape
    mf = _max_filter(scores, r)
    is_max = scores == mf
    inner = is_max[border : h - border, border : w - border]
    vals = scores[border : h - border, border : w - border].ravel()[inner.ravel()]
    thr = -np.inf
    if k > 0 and vals.size > k:
        thr = np.partition(vals, vals.size - k)[vals.size - k]
    # candidates: pixels >= thr (their state is exact); others never matter
    cand_i = np.empty(h * w, np.int64)
    cand_j = np.empty(h * w, np.int64)
    n = 0
    for i in range(h):
        for j in range(w):
            if scores[i, j] >= thr:
                cand_i[n], cand_j[n] = i, j
                n += 1
    mask = np.zeros((h, w), np.bool_)
    for c in range(n):
        i, j = cand_i[c], cand_j[c]
        mask[i, j] = is_max[i, j]
    supp = np.zeros((h, w), np.bool_)
    ss = np.zeros((h, w), np.float32)
    for _ in range(2):
        for c in range(n):  # suppressed: a current maximum within the window
            i, j = cand_i[c], cand_j[c]
            s = False
            for a in range(max(i - r, 0), min(i + r + 1, h)):
                for b in range(max(j - r, 0), min(j + r + 1, w)):
                    if mask[a, b]:
                        s = True
                        break
                if s:
                    break
            supp[i, j] = s
            ss[i, j] = 0.0 if s else scores[i, j]
        for c in range(n):  # new maxima of the unsuppressed scores
            i, j = cand_i[c], cand_j[c]
            if supp[i, j]:
                continue
            v = ss[i, j]
            ok = True
            for a in range(max(i - r, 0), min(i + r + 1, h)):
                for b in range(max(j - r, 0), min(j + r + 1, w)):
                    if ss[a, b] > v:
                        ok = False
                        break
                if not ok:
                    break
            if ok:
                mask[i, j] = True
        for c in range(n):
            i, j = cand_i[c], cand_j[c]
            ss[i, j] = 0.0
    out = np.zeros((h, w), np.float32)
    for c in range(n):
        i, j = cand_i[c], cand_j[c]
        if mask[i, j]:
            out[i, j] = scores[i, j]
    return out
