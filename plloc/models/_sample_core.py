"""Numba kernel of SDDH's bilinear sampling on the CPU.

``bilinear_rows(table, h, w, points)`` equals ``upal._bilinear_gather``: bilinear
interpolation of an (H*W) x C row table (a channels-last feature map) at N x 2 (x, y)
integer-centre positions, zero outside the map, accumulated in float32. The torch version
gathers four N x C corner blocks, converts and weights them (seven N x C temporaries);
this one reads each value once. bf16 tables are passed as their uint16 bits.
"""

from __future__ import annotations

import math

import numpy as np
from numba import config, get_thread_id, njit, prange


@njit(cache=True, inline="always")
def _corners(x, y, h, w):
    """Rows of the (H*W) x C table and bilinear weights of the 4 corners of (x, y) (row -1
    for corners outside the map): r00, r01, r10, r11, w00, w01, w10, w11."""
    x0, y0 = math.floor(x), math.floor(y)
    x1, y1 = x0 + 1, y0 + 1
    fx, fy = x - x0, y - y0
    in_x0, in_x1 = 0 <= x0 <= w - 1, 0 <= x1 <= w - 1
    in_y0, in_y1 = 0 <= y0 <= h - 1, 0 <= y1 <= h - 1
    r00 = int(y0) * w + int(x0) if in_y0 and in_x0 else -1
    r01 = int(y0) * w + int(x1) if in_y0 and in_x1 else -1
    r10 = int(y1) * w + int(x0) if in_y1 and in_x0 else -1
    r11 = int(y1) * w + int(x1) if in_y1 and in_x1 else -1
    w00, w01 = np.float32((1 - fy) * (1 - fx)), np.float32((1 - fy) * fx)
    w10, w11 = np.float32(fy * (1 - fx)), np.float32(fy * fx)
    return r00, r01, r10, r11, w00, w01, w10, w11


@njit(cache=True, inline="always")
def _acc(out, p, table, row, wgt):
    if row >= 0:
        for k in range(out.shape[1]):
            out[p, k] += wgt * table[row, k]


@njit(cache=True, inline="always")
def _acc_bf16(out, p, table, row, wgt, bits, vals):
    if row >= 0:
        for k in range(out.shape[1]):
            bits[k] = np.uint32(table[row, k]) << 16  # bf16 -> fp32: the high half
        for k in range(out.shape[1]):
            out[p, k] += wgt * vals[k]


@njit(cache=True, parallel=True, nogil=True)
def _bilinear_f32(table, h, w, pts, out):
    n, c = out.shape
    for p in prange(n):
        r00, r01, r10, r11, w00, w01, w10, w11 = _corners(pts[p, 0], pts[p, 1], h, w)
        for k in range(c):
            out[p, k] = 0.0
        _acc(out, p, table, r00, w00)
        _acc(out, p, table, r01, w01)
        _acc(out, p, table, r10, w10)
        _acc(out, p, table, r11, w11)


@njit(cache=True, parallel=True, nogil=True)
def _bilinear_bf16(table, h, w, pts, out, bits_all, vals_all):
    n, c = out.shape
    for p in prange(n):
        tid = get_thread_id()
        bits = bits_all[tid]  # per-thread scratch: uint32 bits and their float32 view
        vals = vals_all[tid]
        r00, r01, r10, r11, w00, w01, w10, w11 = _corners(pts[p, 0], pts[p, 1], h, w)
        for k in range(c):
            out[p, k] = 0.0
        _acc_bf16(out, p, table, r00, w00, bits, vals)
        _acc_bf16(out, p, table, r01, w01, bits, vals)
        _acc_bf16(out, p, table, r10, w10, bits, vals)
        _acc_bf16(out, p, table, r11, w11, bits, vals)


@njit(cache=True, parallel=True, nogil=True)
def _to_bf16_bits(x, out):
    """float32 -> bf16 bits (round to nearest even), as uint16."""
    flat = x.ravel()
    o = out.ravel()
    u = flat.view(np.uint32)
    for i in prange(flat.size):
        b = u[i]
        o[i] = np.uint16((b + np.uint32(0x7FFF) + ((b >> np.uint32(16)) & np.uint32(1))) >> np.uint32(16))


def to_bf16_bits(x: np.ndarray) -> np.ndarray:
    out = np.empty(x.shape, np.uint16)
    _to_bf16_bits(np.ascontiguousarray(x, np.float32), out)
    return out


def bilinear_rows(table: np.ndarray, h: int, w: int, pts: np.ndarray, bf16: bool) -> np.ndarray:
    """N x C float32 bilinear samples of an (H*W) x C table (float32, or bf16 as uint16)."""
    out = np.empty((len(pts), table.shape[1]), np.float32)
    pts = np.ascontiguousarray(pts, np.float32)
    if bf16:
        bits = np.empty((config.NUMBA_NUM_THREADS, table.shape[1]), np.uint32)
        _bilinear_bf16(table, h, w, pts, out, bits, bits.view(np.float32))
    else:
        _bilinear_f32(table, h, w, pts, out)
    return out


@njit(cache=True, inline="always")
def _upsample_into(acc, base, low, i, j, h, w):
    """Bilinear (align_corners=True) value of the h_l x w_l x C_l map ``low`` at output
    pixel (i, j) of an h x w grid, written to acc[base:base + C_l]; returns base + C_l."""
    hl, wl, cl = low.shape
    sy = i * (hl - 1) / (h - 1) if h > 1 else 0.0
    sx = j * (wl - 1) / (w - 1) if w > 1 else 0.0
    y0, x0 = int(sy), int(sx)
    y1, x1 = min(y0 + 1, hl - 1), min(x0 + 1, wl - 1)
    ly, lx = np.float32(sy - y0), np.float32(sx - x0)
    w00, w01 = (1 - ly) * (1 - lx), (1 - ly) * lx
    w10, w11 = ly * (1 - lx), ly * lx
    a, b, c, d = low[y0, x0], low[y0, x1], low[y1, x0], low[y1, x1]
    for k in range(cl):
        acc[base + k] = w00 * a[k] + w01 * b[k] + w10 * c[k] + w11 * d[k]
    return base + cl


@njit(cache=True, inline="always")
def _lows_and_norm(acc, c0, low1, low2, low3, i, j, h, w):
    """acc[c0:] = the three upsampled lower-resolution parts at pixel (i, j); returns the
    L2 norm of the whole acc (floored at 1e-12)."""
    base = _upsample_into(acc, c0, low1, i, j, h, w)
    base = _upsample_into(acc, base, low2, i, j, h, w)
    _upsample_into(acc, base, low3, i, j, h, w)
    s = np.float32(0.0)
    for k in range(acc.shape[0]):
        s += acc[k] * acc[k]
    return np.float32(max(math.sqrt(s), 1e-12))


@njit(cache=True, parallel=True, nogil=True)
def _upsample_cat_normalize(full, low1, low2, low3, out, norm, fbits, fvals):
    """Per output pixel: the full-resolution part's channels (bf16 bits), the three
    lower-resolution parts (float32) upsampled bilinearly (align_corners=True),
    L2-normalised over all channels in fp32; written as bf16 bits; the norm kept (fp32)."""
    h, w, c0 = full.shape
    ctot = out.shape[2]
    for i in prange(h):
        tid = get_thread_id()
        bits = fbits[tid]
        vals = fvals[tid]  # float32 view of bits
        acc = np.empty(ctot, np.float32)
        for j in range(w):
            for k in range(c0):
                bits[k] = np.uint32(full[i, j, k]) << 16
            for k in range(c0):
                acc[k] = vals[k]
            n = _lows_and_norm(acc, c0, low1, low2, low3, i, j, h, w)
            norm[i, j] = n
            inv = np.float32(1.0) / n
            for k in range(ctot):
                vals[k] = acc[k] * inv
            for k in range(ctot):  # fp32 bits -> bf16 (round to nearest even)
                bb = bits[k]
                out[i, j, k] = np.uint16(
                    (bb + np.uint32(0x7FFF) + ((bb >> np.uint32(16)) & np.uint32(1))) >> np.uint32(16)
                )


@njit(cache=True, parallel=True, nogil=True)
def _upsample_cat_normalize_f32(full, low1, low2, low3, out, norm):
    """The float32 version of ``_upsample_cat_normalize``: ``full`` and ``out`` float32."""
    h, w, c0 = full.shape
    ctot = out.shape[2]
    for i in prange(h):
        acc = np.empty(ctot, np.float32)
        for j in range(w):
            for k in range(c0):
                acc[k] = full[i, j, k]
            n = _lows_and_norm(acc, c0, low1, low2, low3, i, j, h, w)
            norm[i, j] = n
            inv = np.float32(1.0) / n
            for k in range(ctot):
                out[i, j, k] = acc[k] * inv


def upsample_cat_normalize(full, lows, out, norm) -> None:
    """See ``_upsample_cat_normalize``: ``full`` H x W x C0 and ``out`` H x W x C, either
    both uint16 (bf16 bits) or both float32; ``lows`` three h_k x w_k x C_k float32;
    ``norm`` H x W float32."""
    if out.dtype == np.float32:
        _upsample_cat_normalize_f32(full, lows[0], lows[1], lows[2], out, norm)
        return
    c = max(out.shape[2], 1)
    bits = np.empty((config.NUMBA_NUM_THREADS, c), np.uint32)
    _upsample_cat_normalize(full, lows[0], lows[1], lows[2], out, norm, bits, bits.view(np.float32))


# ---- the fast model's lazy path: Fn is never built at full resolution ----------------------


@njit(cache=True, parallel=True, nogil=True)
def _upsample_add(base, low1, low2, low3, out):
    """out[i, j] = base[i, j] + the three lower-resolution maps upsampled bilinearly
    (align_corners=True) at (i, j); all float32, channels last, the same channel count."""
    h, w, c = base.shape
    for i in prange(h):
        acc = np.empty(c, np.float32)
        for j in range(w):
            for k in range(c):
                out[i, j, k] = base[i, j, k]
            for low in (low1, low2, low3):
                _upsample_into(acc, 0, low, i, j, h, w)
                for k in range(c):
                    out[i, j, k] += acc[k]


def upsample_add(base: np.ndarray, lows: list, out: np.ndarray) -> None:
    """See ``_upsample_add``: ``base`` and ``out`` H x W x C, ``lows`` three h_k x w_k x C."""
    _upsample_add(base, lows[0], lows[1], lows[2], out)


@njit(cache=True, inline="always")
def _fn_pixel_acc(out, p, wgt, full, low1, low2, low3, i, j, acc):
    """out[p] += wgt * Fn at padded pixel (i, j): the full-resolution part's channels and the
    three upsampled parts, L2-normalised over all channels (floored at 1e-12), in float32."""
    hp, wp, c0 = full.shape
    for k in range(c0):
        acc[k] = full[i, j, k]
    inv = np.float32(1.0) / _lows_and_norm(acc, c0, low1, low2, low3, i, j, hp, wp)
    for k in range(acc.shape[0]):
        out[p, k] += wgt * (acc[k] * inv)


@njit(cache=True, parallel=True, nogil=True)
def _lazy_bilinear(full, low1, low2, low3, top, left, h, w, pts, out):
    ctot = out.shape[1]
    for p in prange(pts.shape[0]):
        acc = np.empty(ctot, np.float32)
        for k in range(ctot):
            out[p, k] = 0.0
        r00, r01, r10, r11, w00, w01, w10, w11 = _corners(pts[p, 0], pts[p, 1], h, w)
        for r, wgt in ((r00, w00), (r01, w01), (r10, w10), (r11, w11)):
            if r >= 0:
                _fn_pixel_acc(out, p, wgt, full, low1, low2, low3, r // w + top, r % w + left, acc)


@njit(cache=True, parallel=True, nogil=True)
def _lazy_rows(full, low1, low2, low3, top, left, w, rows, out):
    ctot = out.shape[1]
    for p in prange(rows.shape[0]):
        acc = np.empty(ctot, np.float32)
        for k in range(ctot):
            out[p, k] = 0.0
        r = rows[p]
        _fn_pixel_acc(out, p, np.float32(1.0), full, low1, low2, low3, r // w + top, r % w + left, acc)


def lazy_fn_bilinear(full, lows, top: int, left: int, h: int, w: int, pts: np.ndarray) -> np.ndarray:
    """Bilinear samples of Fn (the normalised 128-channel map) at N x 2 (x, y) integer-centre
    points of the h x w crop that starts at (top, left) of the padded map, zero outside the
    crop: the values ``bilinear_rows`` gives on the materialised Fn, computed per sample from
    the four parts (``full`` Hp x Wp x C0, ``lows`` three h_k x w_k x C_k; float32)."""
    ctot = full.shape[2] + sum(v.shape[2] for v in lows)
    out = np.empty((len(pts), ctot), np.float32)
    pts = np.ascontiguousarray(pts, np.float32)
    _lazy_bilinear(full, lows[0], lows[1], lows[2], top, left, h, w, pts, out)
    return out


def lazy_fn_rows(full, lows, top: int, left: int, w: int, rows: np.ndarray) -> np.ndarray:
    """Fn at flat pixel indices ``rows`` (row * w + col) of the crop (see ``lazy_fn_bilinear``)."""
    ctot = full.shape[2] + sum(v.shape[2] for v in lows)
    out = np.empty((len(rows), ctot), np.float32)
    _lazy_rows(full, lows[0], lows[1], lows[2], top, left, w, np.ascontiguousarray(rows, np.int64), out)
    return out
