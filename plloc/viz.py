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

from .types import Features, Matches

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
    if n == 0:  # (OpenCV refuses an empty image)
        return np.zeros((0, 3), int)
    hsv = np.stack([np.arange(n) * 37 % 180, np.full(n, 220), np.full(n, 255)], 1).astype(np.uint8)
    return cv2.cvtColor(hsv[None], cv2.COLOR_HSV2BGR)[0].astype(int)


def _label(canvas: np.ndarray, lines: list[str], origin=(10, 24)) -> None:
    """White text on a dark box (readable on any image)."""
    x, y = origin
    font, scale = cv2.FONT_HERSHEY_SIMPLEX, 0.6
    for k, text in enumerate(t for t in lines if t):
        (tw, th), base = cv2.getTextSize(text, font, scale, 1)
        yy = y + 24 * k
        x0, y0, x1, y1 = x - 4, yy - th - 4, min(x + tw + 4, canvas.shape[1] - 1), yy + base + 2
        canvas[max(y0, 0) : y1, max(x0, 0) : x1] = (canvas[max(y0, 0) : y1, max(x0, 0) : x1] * 0.3).astype(
            np.uint8
        )
        cv2.putText(canvas, text, (x, yy), font, scale, (255, 255, 255), 1, cv2.LINE_AA)


def draw_features(
    image: np.ndarray, feats: Features, max_lines: int | None = None, name: str | None = None
) -> np.ndarray:
    """Keypoints (red dots) and line segments (green) over a dimmed image (BGR uint8),
    with a legend giving their counts."""
    canvas = (_bgr(image) * 0.6).astype(np.uint8)
    segs = feats.lines[:max_lines]
    for seg in segs:
        cv2.line(canvas, _pt(seg[0]), _pt(seg[1]), (60, 230, 60), 1, cv2.LINE_AA, SHIFT)
    for p in feats.keypoints:
        cv2.circle(canvas, _pt(p), 2 << SHIFT, (40, 40, 255), -1, cv2.LINE_AA, SHIFT)
    text = [name] if name else []
    text.append(f"red: {len(feats.keypoints)} keypoints   green: {len(segs)} line segments")
    _label(canvas, text)
    return canvas


def draw_matches(
    image0: np.ndarray,
    image1: np.ndarray,
    f0: Features,
    f1: Features,
    matches: Matches,
    H: np.ndarray | None = None,
    max_points: int = 100,
    max_lines: int = 200,
    names: tuple[str, str] | None = None,
    point_inliers: np.ndarray | None = None,
    seed: int = 0,
) -> np.ndarray:
    """Side-by-side pair: top, point matches; bottom, line matches (BGR uint8).

    At most ``max_points`` point matches are drawn (the inliers when ``point_inliers``,
    a bool mask over the matches, is given; else a fixed random sample), so the picture
    stays readable; the labels give the image names and the full counts.
    """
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

    pm_all = matches.point_matches
    sel = np.arange(len(pm_all))
    if point_inliers is not None:
        sel = sel[np.asarray(point_inliers, bool)]
    if len(sel) > max_points:
        sel = np.sort(np.random.default_rng(seed).choice(sel, max_points, replace=False))
    pm = pm_all[sel]
    top = canvas()
    ok = None if H is None else point_errors(f0.keypoints, f1.keypoints, pm, H) <= 3.0
    for (i, j), col in zip(pm, colours(ok, len(pm)), strict=True):
        p, q = f0.keypoints[i], f1.keypoints[j] + np.array([off, 0])
        cv2.line(top, _pt(p), _pt(q), tuple(int(c) for c in col), 1, cv2.LINE_AA, SHIFT)
        for x in (p, q):
            cv2.circle(top, _pt(x), 2 << SHIFT, tuple(int(c) for c in col), -1, cv2.LINE_AA, SHIFT)
    lm = matches.line_matches[:max_lines]
    bottom = canvas()
    ok_l = None if H is None else line_match_errors(f0.lines, f1.lines, lm, H) <= 3.0
    for (i, j), col in zip(lm, colours(ok_l, len(lm)), strict=True):
        colour = tuple(int(c) for c in col)
        s0, s1 = f0.lines[i], f1.lines[j] + np.array([off, 0])
        cv2.line(bottom, _pt(s0[0]), _pt(s0[1]), colour, 2, cv2.LINE_AA, SHIFT)
        cv2.line(bottom, _pt(s1[0]), _pt(s1[1]), colour, 2, cv2.LINE_AA, SHIFT)
    n0, n1 = names or ("image 0", "image 1")
    what = "inliers" if point_inliers is not None else "matches"
    shown = (
        f"{len(pm)} of {len(pm_all)} point {what} drawn"
        if len(pm) < len(pm_all)
        else f"{len(pm)} point {what}"
    )
    legend = " (green: correct within 3 px, red: wrong)" if H is not None else ""
    _label(top, [f"{n0} ({len(f0.keypoints)} keypoints)", shown + legend])
    _label(top, [f"{n1} ({len(f1.keypoints)} keypoints)"], origin=(off + 10, 24))
    lshown = (
        f"{len(lm)} of {len(matches.line_matches)}" if len(lm) < len(matches.line_matches) else f"{len(lm)}"
    )
    _label(bottom, [f"{n0} ({len(f0.lines)} lines)", f"{lshown} line matches drawn" + legend])
    _label(bottom, [f"{n1} ({len(f1.lines)} lines)"], origin=(off + 10, 24))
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
