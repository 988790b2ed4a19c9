"""Numba core of the line segment detector (region growing on a level-line field).

The caller provides the gradient magnitude, the level-line field as unit vectors
(cos, sin of the level-line angle; (0, 0) where the angle is undefined) and an ordered
seed list; this module grows line-support regions, fits
rectangles, refines them when too sparse (LSD's density refinement) and, when asked,
validates them with the a-contrario NFA test (binomial tail) after LSD's rectangle
improvement. Coordinates here are indices of the magnitude/angle grid.

Angle tests are dot products with unit vectors (|a - b| <= prec iff
cos(a - b) >= cos(prec) for prec < pi), so the hot loops need no trigonometry; this
gives the same regions as LSD's angle comparisons.
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit, prange

_TWO_PI = 2.0 * math.pi
_THREE_HALF_PI = 1.5 * math.pi
# rectangle record: x1 y1 x2 y2 width cx cy theta dx dy prec p
_R_X1, _R_Y1, _R_X2, _R_Y2, _R_W, _R_CX, _R_CY, _R_TH, _R_DX, _R_DY, _R_PREC, _R_P = range(12)


@njit(cache=True, inline="always")
def _defined(uc: float, us: float) -> bool:
    return uc != 0.0 or us != 0.0


@njit(cache=True, inline="always")
def _angle_diff_signed(a: float, b: float) -> float:
    d = a - b
    while d <= -math.pi:
        d += _TWO_PI
    while d > math.pi:
        d -= _TWO_PI
    return d


@njit(cache=True)
def _region_grow(sx, sy, uc, us, state, reg_x, reg_y, prec):
    """Grow a region of aligned pixels from a seed. Returns (size, region angle).

    ``state`` is (H + 2) x (W + 2) with a border of 1: 0 = free, 1 = used or undefined,
    so each neighbour costs one byte load and no bounds test.
    """
    cp = math.cos(prec)
    reg_x[0] = sx
    reg_y[0] = sy
    size = 1
    sum_c = uc[sy, sx]
    sum_s = us[sy, sx]
    norm = 1.0
    state[sy + 1, sx + 1] = 1
    i = 0
    while i < size:
        px = reg_x[i]
        py = reg_y[i]
        for yy in range(py - 1, py + 2):
            for xx in range(px - 1, px + 2):
                if state[yy + 1, xx + 1] != 0:
                    continue
                c = uc[yy, xx]
                s = us[yy, xx]
                if c * sum_c + s * sum_s >= cp * norm:
                    state[yy + 1, xx + 1] = 1
                    reg_x[size] = xx
                    reg_y[size] = yy
                    size += 1
                    sum_c += c
                    sum_s += s
                    norm = math.sqrt(sum_c * sum_c + sum_s * sum_s)
        i += 1
    return size, math.atan2(sum_s, sum_c)


@njit(cache=True)
def _region_to_rect(reg_x, reg_y, size, modgrad, reg_angle, prec, p, rec):
    cx = 0.0
    cy = 0.0
    s = 0.0
    for i in range(size):
        wgt = modgrad[reg_y[i], reg_x[i]]
        cx += reg_x[i] * wgt
        cy += reg_y[i] * wgt
        s += wgt
    if s <= 0.0:
        return False
    cx /= s
    cy /= s
    ixx = 0.0
    iyy = 0.0
    ixy = 0.0
    for i in range(size):
        wgt = modgrad[reg_y[i], reg_x[i]]
        dx = reg_x[i] - cx
        dy = reg_y[i] - cy
        ixx += dy * dy * wgt
        iyy += dx * dx * wgt
        ixy -= dx * dy * wgt
    if abs(ixx) < 1e-12 and abs(iyy) < 1e-12 and abs(ixy) < 1e-12:
        return False
    lam = 0.5 * (ixx + iyy - math.sqrt((ixx - iyy) * (ixx - iyy) + 4.0 * ixy * ixy))
    if abs(ixx) > abs(iyy):
        theta = math.atan2(lam - ixx, ixy)
    else:
        theta = math.atan2(ixy, lam - iyy)
    if abs(_angle_diff_signed(theta, reg_angle)) > prec:
        theta += math.pi
    dx = math.cos(theta)
    dy = math.sin(theta)
    l_min = 0.0
    l_max = 0.0
    w_min = 0.0
    w_max = 0.0
    for i in range(size):
        rx = reg_x[i] - cx
        ry = reg_y[i] - cy
        ll = rx * dx + ry * dy
        ww = -rx * dy + ry * dx
        if ll > l_max:
            l_max = ll
        elif ll < l_min:
            l_min = ll
        if ww > w_max:
            w_max = ww
        elif ww < w_min:
            w_min = ww
    rec[_R_X1] = cx + l_min * dx
    rec[_R_Y1] = cy + l_min * dy
    rec[_R_X2] = cx + l_max * dx
    rec[_R_Y2] = cy + l_max * dy
    rec[_R_W] = max(w_max - w_min, 1.0)
    rec[_R_CX] = cx
    rec[_R_CY] = cy
    rec[_R_TH] = theta
    rec[_R_DX] = dx
    rec[_R_DY] = dy
    rec[_R_PREC] = prec
    rec[_R_P] = p
    return True


@njit(cache=True, inline="always")
def _density(size, rec):
    length = math.hypot(rec[_R_X2] - rec[_R_X1], rec[_R_Y2] - rec[_R_Y1])
    return size / (max(length, 1e-9) * rec[_R_W])


@njit(cache=True)
def _refine(reg_x, reg_y, size, modgrad, uc, us, state, reg_angle, prec, p, rec, density_th):
    """LSD's density refinement. Returns the new region size (0: rejected)."""
    if _density(size, rec) >= density_th:
        return size
    xc = reg_x[0]
    yc = reg_y[0]
    ang_c = math.atan2(us[yc, xc], uc[yc, xc])
    s = 0.0
    s2 = 0.0
    n = 0
    for i in range(size):
        state[reg_y[i] + 1, reg_x[i] + 1] = 0
        if math.hypot(reg_x[i] - xc, reg_y[i] - yc) < rec[_R_W]:
            a = math.atan2(us[reg_y[i], reg_x[i]], uc[reg_y[i], reg_x[i]])
            d = _angle_diff_signed(a, ang_c)
            s += d
            s2 += d * d
            n += 1
    mean = s / n
    tau = 2.0 * math.sqrt(max((s2 - 2.0 * mean * s) / n + mean * mean, 0.0))
    size, reg_angle = _region_grow(xc, yc, uc, us, state, reg_x, reg_y, tau)
    if size < 2:
        return 0
    if not _region_to_rect(reg_x, reg_y, size, modgrad, reg_angle, prec, p, rec):
        return 0
    if _density(size, rec) >= density_th:
        return size
    # reduce the region radius until the density is reached
    r1 = (xc - rec[_R_X1]) ** 2 + (yc - rec[_R_Y1]) ** 2
    r2 = (xc - rec[_R_X2]) ** 2 + (yc - rec[_R_Y2]) ** 2
    rad2 = max(r1, r2)
    while _density(size, rec) < density_th:
        rad2 *= 0.75 * 0.75
        i = 0
        while i < size:
            if (reg_x[i] - xc) ** 2 + (reg_y[i] - yc) ** 2 > rad2:
                state[reg_y[i] + 1, reg_x[i] + 1] = 0
                size -= 1
                reg_x[i] = reg_x[size]
                reg_y[i] = reg_y[size]
            else:
                i += 1
        if size < 2:
            return 0
        if not _region_to_rect(reg_x, reg_y, size, modgrad, reg_angle, prec, p, rec):
            return 0
    return size


@njit(cache=True)
def _nfa(n, k, p, log_nt):
    """-log10(NFA) of k aligned points among n with probability p (binomial tail)."""
    if n == 0 or k == 0:
        return -log_nt
    if n == k:
        return -log_nt - n * math.log10(p)
    p_term = p / (1.0 - p)
    log1term = (
        math.lgamma(n + 1.0)
        - math.lgamma(k + 1.0)
        - math.lgamma(n - k + 1.0)
        + k * math.log(p)
        + (n - k) * math.log(1.0 - p)
    )
    term = math.exp(log1term)
    if term == 0.0:
        if k > n * p:
            return -log1term / math.log(10.0) - log_nt
        return -log_nt
    tail = term
    for i in range(k + 1, n + 1):
        bin_term = (n - i + 1) / i
        mult = bin_term * p_term
        term *= mult
        tail += term
        if bin_term < 1.0:
            err = term * ((1.0 - mult ** (n - i + 1)) / (1.0 - mult) - 1.0)
            if err < 0.1 * abs(-math.log10(tail) - log_nt) * tail:
                break
    return -math.log10(tail) - log_nt


@njit(cache=True)
def _rect_nfa(rec, uc, us, log_nt):
    """Count grid points inside the rectangle and those aligned with it."""
    h, w = uc.shape
    tc = math.cos(rec[_R_TH])
    ts = math.sin(rec[_R_TH])
    cp = math.cos(rec[_R_PREC])
    x1, y1, x2, y2 = rec[_R_X1], rec[_R_Y1], rec[_R_X2], rec[_R_Y2]
    dx, dy = rec[_R_DX], rec[_R_DY]
    hw = rec[_R_W] / 2.0
    length = (x2 - x1) * dx + (y2 - y1) * dy
    ys = (y1 + dx * hw, y2 + dx * hw, y2 - dx * hw, y1 - dx * hw)
    y_lo = max(int(math.ceil(min(ys) - 1e-9)), 0)
    y_hi = min(int(math.floor(max(ys) + 1e-9)), h - 1)
    eps = 1e-9
    n = 0
    k = 0
    for y in range(y_lo, y_hi + 1):
        ry = y - y1
        lo = -1e18
        hi = 1e18
        # along-line constraint 0 <= (x-x1)dx + ry dy <= length
        if abs(dx) > 1e-12:
            a = (0.0 - ry * dy) / dx
            b = (length - ry * dy) / dx
            if a > b:
                a, b = b, a
            lo = max(lo, a)
            hi = min(hi, b)
        elif not (-eps <= ry * dy <= length + eps):
            continue
        # across-line constraint -hw <= -(x-x1)dy + ry dx <= hw
        if abs(dy) > 1e-12:
            a = (ry * dx - hw) / dy
            b = (ry * dx + hw) / dy
            if a > b:
                a, b = b, a
            lo = max(lo, a)
            hi = min(hi, b)
        elif not (-hw - eps <= ry * dx <= hw + eps):
            continue
        x_lo = max(int(math.ceil(x1 + lo - eps)), 0)
        x_hi = min(int(math.floor(x1 + hi + eps)), w - 1)
        for x in range(x_lo, x_hi + 1):
            n += 1
            c = uc[y, x]
            s = us[y, x]
            if _defined(c, s) and c * tc + s * ts >= cp:
                k += 1
    return _nfa(n, k, rec[_R_P], log_nt)


@njit(cache=True)
def _rect_improve(rec, uc, us, log_nt, log_eps):
    delta = 0.5
    half = delta / 2.0
    best = _rect_nfa(rec, uc, us, log_nt)
    if best > log_eps:
        return best
    r = rec.copy()
    for stage in range(5):
        r[:] = rec
        for _ in range(5):
            if stage == 0 or stage == 4:  # finer precision
                r[_R_P] /= 2.0
                r[_R_PREC] = r[_R_P] * math.pi
            else:
                if r[_R_W] - delta < 0.5:
                    continue
                if stage == 2 or stage == 3:  # shift one side inwards
                    sgn = 1.0 if stage == 2 else -1.0
                    r[_R_X1] += -r[_R_DY] * half * sgn
                    r[_R_Y1] += r[_R_DX] * half * sgn
                    r[_R_X2] += -r[_R_DY] * half * sgn
                    r[_R_Y2] += r[_R_DX] * half * sgn
                r[_R_W] -= delta  # thinner (stage 1) or one side moved in
            v = _rect_nfa(r, uc, us, log_nt)
            if v > best:
                best = v
                rec[:] = r
        if best > log_eps:
            return best
    return best


@njit(cache=True)
def grow_segments(
    modgrad,
    uc,
    us,
    seeds,
    prec,
    p,
    log_nt,
    min_reg_size,
    density_th,
    refine,
    validate,
    log_eps,
):
    """Detect segments from an ordered seed list.

    Args:
        modgrad: H x W float64 magnitude (region weights).
        uc, us: H x W float64 cos and sin of the level-line angle, both 0 where undefined.
        seeds: S x 2 int64 (x, y) visited in order; used or undefined seeds are skipped.
        prec, p: angle tolerance (radians) and its probability p = prec / pi.
        log_nt: log10 of the number of tests; min_reg_size: smallest region kept.
        density_th: density of region points in the rectangle (refinement).
        refine: apply the density refinement; validate: apply the NFA test.
        log_eps: detection threshold on -log10(NFA).

    Returns:
        L x 7 float64: x1, y1, x2, y2 (grid indices), width, p, -log10(NFA)
        (NaN when not validated).
    """
    h, w = uc.shape
    state = np.ones((h + 2, w + 2), dtype=np.uint8)
    for y in range(h):
        for x in range(w):
            if _defined(uc[y, x], us[y, x]):
                state[y + 1, x + 1] = 0
    reg_x = np.empty(h * w, dtype=np.int64)
    reg_y = np.empty(h * w, dtype=np.int64)
    rec = np.empty(12, dtype=np.float64)
    out = np.empty((256, 12), dtype=np.float64)
    count = 0
    for si in range(seeds.shape[0]):
        sx = seeds[si, 0]
        sy = seeds[si, 1]
        if state[sy + 1, sx + 1] != 0:
            continue
        size, reg_angle = _region_grow(sx, sy, uc, us, state, reg_x, reg_y, prec)
        if size < min_reg_size:
            continue
        if not _region_to_rect(reg_x, reg_y, size, modgrad, reg_angle, prec, p, rec):
            continue
        if refine:
            size = _refine(reg_x, reg_y, size, modgrad, uc, us, state, reg_angle, prec, p, rec, density_th)
            if size == 0:
                continue
        if count == out.shape[0]:
            grown = np.empty((2 * count, 12), dtype=np.float64)
            grown[:count] = out
            out = grown
        out[count] = rec
        count += 1
    # Validation does not change which pixels are used (LSD keeps a rejected region's
    # pixels used), so all candidates are validated after growing, in parallel.
    cand = out[:count]
    nfa = np.full(count, math.nan)
    if validate:
        _validate_all(cand, uc, us, log_nt, log_eps, nfa)
    n_ok = 0
    for i in range(count):
        if not validate or nfa[i] > log_eps:
            n_ok += 1
    res = np.empty((n_ok, 7), dtype=np.float64)
    j = 0
    for i in range(count):
        if not validate or nfa[i] > log_eps:
            res[j, 0] = cand[i, _R_X1]
            res[j, 1] = cand[i, _R_Y1]
            res[j, 2] = cand[i, _R_X2]
            res[j, 3] = cand[i, _R_Y2]
            res[j, 4] = cand[i, _R_W]
            res[j, 5] = cand[i, _R_P]
            res[j, 6] = nfa[i]
            j += 1
    return res


@njit(cache=True, parallel=True)
def _validate_all(cand, uc, us, log_nt, log_eps, nfa):
    """rect_improve + NFA of every candidate rectangle (rows of cand, improved in place)."""
    for i in prange(cand.shape[0]):
        nfa[i] = _rect_improve(cand[i], uc, us, log_nt, log_eps)


@njit(cache=True)
def pseudo_order(modgrad, uc, us, n_bins):
    """LSD's pseudo-ordering: pixels with a defined angle, by decreasing magnitude bin.

    A counting sort (O(N)); ties keep row-major order. Returns S x 2 int64 (x, y).
    """
    h, w = modgrad.shape
    max_g = 0.0
    for y in range(h):
        for x in range(w):
            if _defined(uc[y, x], us[y, x]) and modgrad[y, x] > max_g:
                max_g = modgrad[y, x]
    coef = (n_bins - 1) / max_g if max_g > 0 else 0.0
    starts = np.zeros(n_bins + 1, dtype=np.int64)
    nvalid = 0
    for y in range(h):
        for x in range(w):
            if _defined(uc[y, x], us[y, x]):
                b = n_bins - 1 - min(int(modgrad[y, x] * coef), n_bins - 1)
                starts[b + 1] += 1
                nvalid += 1
    for i in range(1, n_bins + 1):
        starts[i] += starts[i - 1]
    seeds = np.empty((nvalid, 2), dtype=np.int64)
    for y in range(h):
        for x in range(w):
            if _defined(uc[y, x], us[y, x]):
                b = n_bins - 1 - min(int(modgrad[y, x] * coef), n_bins - 1)
                j = starts[b]
                seeds[j, 0] = x
                seeds[j, 1] = y
                starts[b] += 1
    return seeds


@njit(cache=True, nogil=True, parallel=True)
def df_field(grey, dist, kernel, r, max_dist, min_grad, stride, fraction, n_bins):
    """The fast LSD's level-line field and seeds in one CPU pass (the CPU twin of
    ``detect.df_level_lines``' tensor ops).

    grey: H x W float32 in [0, 255]; dist: H x W distance field (px, NaN allowed);
    kernel: 1-D Gaussian taps (odd length) for the separable, replicate-border blur.
    Returns modgrad, cos, sin ((H-1) x (W-1)) and seeds S x 2 (x, y): the ``fraction``
    lowest-DF points of the stride grid with a defined angle, by increasing DF
    (counting sort into n_bins bins over [0, max_dist]; ties in row-major order).
    """
    h, w = grey.shape
    half = kernel.shape[0] // 2
    tmp = np.empty((h, w), np.float32)
    for y in prange(h):
        for x in range(w):
            acc = 0.0
            for i in range(-half, half + 1):
                xx = min(max(x + i, 0), w - 1)
                acc += kernel[i + half] * grey[y, xx]
            tmp[y, x] = acc
    g = np.empty((h, w), np.float32)
    for y in prange(h):
        for x in range(w):
            acc = 0.0
            for i in range(-half, half + 1):
                yy = min(max(y + i, 0), h - 1)
                acc += kernel[i + half] * tmp[yy, x]
            g[y, x] = acc
    hh, ww = h - 1, w - 1
    modgrad = np.zeros((hh, ww), np.float32)
    uc = np.zeros((hh, ww), np.float32)
    us = np.zeros((hh, ww), np.float32)
    dcs = np.empty((hh, ww), np.float32)
    min_g2 = 4.0 * min_grad * min_grad
    for y in prange(hh):
        for x in range(ww):
            s = 0.0
            for dy in range(2):
                for dx in range(2):
                    v = dist[y + dy, x + dx]
                    if not (v >= 0.0):  # NaN or negative
                        v = r if v != v else 0.0
                    s += min(v, r)
            dc = 0.25 * s
            dcs[y, x] = dc
            modgrad[y, x] = max(r - dc, 0.0)
            da = g[y + 1, x + 1] - g[y, x]
            bc = g[y, x + 1] - g[y + 1, x]
            gx, gy = da + bc, da - bc
            n2 = gx * gx + gy * gy
            if dc <= max_dist and n2 > min_g2:
                inv = 1.0 / np.sqrt(max(n2, 1e-12))
                uc[y, x] = -gy * inv
                us[y, x] = gx * inv
    gh = (hh + stride - 1) // stride
    gw = (ww + stride - 1) // stride
    k = max(int(fraction * gh * gw), 1)
    counts = np.zeros(n_bins + 1, np.int64)
    coef = n_bins / max_dist if max_dist > 0 else 0.0
    for y in range(0, hh, stride):
        for x in range(0, ww, stride):
            if uc[y, x] != 0.0 or us[y, x] != 0.0:
                counts[min(int(dcs[y, x] * coef), n_bins - 1) + 1] += 1
    for i in range(1, n_bins + 1):
        counts[i] += counts[i - 1]
    total = min(k, counts[n_bins])
    seeds = np.empty((total, 2), np.int64)
    for y in range(0, hh, stride):
        for x in range(0, ww, stride):
            if uc[y, x] != 0.0 or us[y, x] != 0.0:
                b = min(int(dcs[y, x] * coef), n_bins - 1)
                j = counts[b]
                counts[b] += 1
                if j < total:
                    seeds[j, 0] = x
                    seeds[j, 1] = y
    return modgrad, uc, us, seeds
