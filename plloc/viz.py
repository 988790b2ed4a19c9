"""Pictures: keypoints and lines of one image, point and line matches of a pair (PNG).

Inputs are plloc features in COLMAP pixels; drawing converts to OpenCV's integer-centre
raster (subtract 0.5). With a ground-truth homography (COLMAP pixels), matches are drawn
green when correct (points: reprojection <= 3 px; lines: orthogonal distance <= 3 px)
and red otherwise; without one, in colours by index.
"""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np

from .types import Features

SHIFT = 4  # cv2 fixed-point sub-pixel bits


def _pt(p) -> tuple[int, int]:
    return tuple(int(round((v - 0.5) * (1 << SHIFT))) for v in p)


def _bgr(image: np.ndarray) -> np.ndarray:
    img = np.asarray(image)
    if img.dtype != np.uint8:
        img = np.clip(img * (255.0 if img.max() <= 1.0 else 1.0), 0, 255).astype(np.uint8)
    if img.ndim == 2:
        return cv2.cvtColor(img, cv2.COLOR_GRAY2BGR)
    return cv2.cvtColor(img, cv2.COLOR_RGB2BGR)


def _palette(n: int) -> np.ndarray:
    hsv = np.stack([np.arange(n) * 37 % 180, np.full(n, 220), np.full(n, 255)], 1).astype(np.uint8)
    return cv2.cvtColor(hsv[None], cv2.COLOR_HSV2BGR)[0].astype(int)


def draw_features(image: np.ndarray, feats: Features, max_lines: int | None = None) -> np.ndarray:
    """Keypoints (red dots) and line segments (green) over a dimmed image (BGR uint8)."""
    canvas = (_bgr(image) * 0.6).astype(np.uint8)
    for seg in feats.lines[:max_lines]:
        cv2.line(canvas, _pt(seg[0]), _pt(seg[1]), (60, 230, 60), 1, cv2.LINE_AA, SHIFT)
    for p in feats.keypoints:
        cv2.circle(canvas, _pt(p), 2 << SHIFT, (40, 40, 255), -1, cv2.LINE_AA, SHIFT)
    return canvas


def draw_matches(
    image0: np.ndarray,
    image1: np.ndarray,
    f0: Features,
    f1: Features,
    matches: dict[str, np.ndarray],
    H: np.ndarray | None = None,
    max_points: int = 300,
    max_lines: int = 200,
) -> np.ndarray:
    """Side-by-side pair: top, point matches; bottom, line matches (BGR uint8)."""
    from .evaluation import line_match_errors, point_errors

    a, b = _bgr(image0), _bgr(image1)
    h = max(a.shape[0], b.shape[0])
    off = a.shape[1]

    def canvas():
        c = np.zeros((h, a.shape[1] + b.shape[1], 3), np.uint8)
        c[: a.shape[0], :off] = (a * 0.6).astype(np.uint8)
        c[: b.shape[0], off:] = (b * 0.6).astype(np.uint8)
        return c

    def colours(ok, n):
        if ok is None:
            return _palette(n)
        return np.where(ok[:, None], np.array([[60, 220, 60]]), np.array([[50, 50, 240]]))

    pm = matches["point_matches"][:max_points]
    top = canvas()
    ok = None if H is None else point_errors(f0.keypoints, f1.keypoints, pm, H) <= 3.0
    for (i, j), col in zip(pm, colours(ok, len(pm)), strict=True):
        p, q = f0.keypoints[i], f1.keypoints[j] + np.array([off, 0])
        cv2.line(top, _pt(p), _pt(q), tuple(int(c) for c in col), 1, cv2.LINE_AA, SHIFT)
    lm = matches["line_matches"][:max_lines]
    bottom = canvas()
    ok = None if H is None else line_match_errors(f0.lines, f1.lines, lm, H) <= 3.0
    for (i, j), col in zip(lm, colours(ok, len(lm)), strict=True):
        colour = tuple(int(c) for c in col)
        s0, s1 = f0.lines[i], f1.lines[j] + np.array([off, 0])
        cv2.line(bottom, _pt(s0[0]), _pt(s0[1]), colour, 2, cv2.LINE_AA, SHIFT)
        cv2.line(bottom, _pt(s1[0]), _pt(s1[1]), colour, 2, cv2.LINE_AA, SHIFT)
    for c, text in (
        (top, f"{len(matches['point_matches'])} point matches"),
        (bottom, f"{len(matches['line_matches'])} line matches"),
    ):
        cv2.putText(c, text, (10, 24), cv2.FONT_HERSHEY_SIMPLEX, 0.7, (255, 255, 255), 2, cv2.LINE_AA)
    return np.concatenate([top, bottom], axis=0)


def save_png(path: str | Path, canvas: np.ndarray) -> Path:
    """Write a BGR canvas atomically (temp file + rename)."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(path.name + ".tmp.png")
    if not cv2.imwrite(str(tmp), canvas):
        raise ValueError(f"Cannot write {path}: use a .png path in a writable folder.")
    tmp.replace(path)
    return path
