"""Pictures: keypoints and lines of one image, point and line matches of a pair (PNG).

Inputs are plloc features in COLMAP pixels; drawing converts to OpenCV's integer-centre
raster (subtract 0.5). Point matches are drawn green / red as inliers / outliers of a
given mask (``epipolar_inliers``: a fundamental matrix's RANSAC; or a pose's inliers), or,
with a ground-truth homography (COLMAP pixels), as correct / wrong (points: reprojection
<= 3 px; lines: orthogonal distance <= 3 px); without either, in colours by index. The
labels give the full counts.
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


def epipolar_inliers(
    f0: Features, f1: Features, matches: Matches, threshold: float = 2.0, seed: int = 0
) -> tuple[np.ndarray, str]:
    """Which point matches agree with one epipolar geometry: a fundamental matrix fitted by
    RANSAC (OpenCV's MAGSAC++, ``threshold`` px, fixed seed; under 8 matches: none).
    Returns (K bool mask over ``matches.point_matches``, what the inliers are, in words)."""
    pm = np.asarray(matches.point_matches, np.int64).reshape(-1, 2)
    what = f"epipolar inliers (fundamental matrix, RANSAC at {threshold:g} px)"
    if len(pm) < 8:
        return np.zeros(len(pm), bool), what
    a = f0.keypoints[pm[:, 0]].astype(np.float64)
    b = f1.keypoints[pm[:, 1]].astype(np.float64)
    cv2.setRNGSeed(seed)
    _, mask = cv2.findFundamentalMat(a, b, cv2.USAC_MAGSAC, threshold, 0.9999, 10000)
    if mask is None:
        return np.zeros(len(pm), bool), what
    return mask.ravel().astype(bool), what


def draw_matches(
    image0: np.ndarray,
    image1: np.ndarray,
    f0: Features,
    f1: Features,
    matches: Matches,
    H: np.ndarray | None = None,
    max_points: int = 200,
    max_lines: int = 200,
    names: tuple[str, str] | None = None,
    point_inliers: np.ndarray | None = None,
    seed: int = 0,
    inliers_what: str = "inliers",
) -> np.ndarray:
    """Side-by-side pair: top, point matches; bottom, line matches (BGR uint8).

    Points: with ``point_inliers`` (a bool mask over the matches, e.g. from
    ``epipolar_inliers`` or a pose's RANSAC, named by ``inliers_what``) inliers are drawn
    green and outliers red; with a ground-truth homography ``H``, correct (<= 3 px) green and
    wrong red; with neither, in colours by index. At most ``max_points`` are drawn (a fixed
    random sample, outliers in proportion), so the picture stays readable; the labels give
    the full counts, which are the ones a caller prints.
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

    green, red = np.array([60, 220, 60]), np.array([50, 50, 240])

    def colours(ok, n):
        if ok is None:
            return _palette(n)
        return np.where(ok[:, None], green[None], red[None])

    pm_all = matches.point_matches
    if point_inliers is not None:
        ok_all = np.asarray(point_inliers, bool).reshape(-1)
        if len(ok_all) != len(pm_all):
            raise ValueError(f"point_inliers has {len(ok_all)} entries for {len(pm_all)} point matches.")
    elif H is not None:
        ok_all = point_errors(f0.keypoints, f1.keypoints, pm_all, H) <= 3.0
    else:
        ok_all = None
    sel = np.arange(len(pm_all))
    if len(sel) > max_points:
        sel = np.sort(np.random.default_rng(seed).choice(sel, max_points, replace=False))
    pm = pm_all[sel]
    ok = None if ok_all is None else ok_all[sel]
    top = canvas()
    order = np.arange(len(pm)) if ok is None else np.argsort(ok, kind="stable")  # inliers on top
    cols = colours(ok, len(pm))
    for k in order:
        (i, j), col = pm[k], tuple(int(c) for c in cols[k])
        p, q = f0.keypoints[i], f1.keypoints[j] + np.array([off, 0])
        cv2.line(top, _pt(p), _pt(q), col, 1, cv2.LINE_AA, SHIFT)
        for x in (p, q):
            cv2.circle(top, _pt(x), 2 << SHIFT, col, -1, cv2.LINE_AA, SHIFT)
    lm = matches.line_matches[:max_lines]
    bottom = canvas()
    ok_l = None if H is None else line_match_errors(f0.lines, f1.lines, lm, H) <= 3.0
    for (i, j), col in zip(lm, colours(ok_l, len(lm)), strict=True):
        colour = tuple(int(c) for c in col)
        s0, s1 = f0.lines[i], f1.lines[j] + np.array([off, 0])
        cv2.line(bottom, _pt(s0[0]), _pt(s0[1]), colour, 2, cv2.LINE_AA, SHIFT)
        cv2.line(bottom, _pt(s1[0]), _pt(s1[1]), colour, 2, cv2.LINE_AA, SHIFT)
    n0, n1 = names or ("image 0", "image 1")
    drawn = f" ({len(pm)} drawn)" if len(pm) < len(pm_all) else ""
    if ok_all is None:
        point_text = [f"{len(pm_all)} point matches{drawn}, coloured by index"]
    else:
        good = "correct within 3 px (GT homography)" if point_inliers is None else inliers_what
        bad = "wrong" if point_inliers is None else "outliers"
        n_ok = int(ok_all.sum())
        point_text = [
            f"{len(pm_all)} point matches{drawn}:",
            f"green: {n_ok} {good}",
            f"red: {len(pm_all) - n_ok} {bad}",
        ]
    _label(top, [f"{n0} ({len(f0.keypoints)} keypoints)", *point_text])
    _label(top, [f"{n1} ({len(f1.keypoints)} keypoints)"], origin=(off + 10, 24))
    lshown = (
        f"{len(lm)} of {len(matches.line_matches)}" if len(lm) < len(matches.line_matches) else f"{len(lm)}"
    )
    legend = " (green: correct within 3 px, red: wrong)" if H is not None else ", coloured by index"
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
