"""Random homographies for homographic adaptation and training augmentation.

All matrices map *integer-centre* pixel coordinates (OpenCV's convention, the one
``cv2.warpPerspective`` uses) of a source image to those of a warped image.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from ..config import check_choice, check_types


@dataclass(frozen=True)
class HomographyParams:
    """How far a random homography may move the corners of a source patch.

    patch_ratio: side of the source patch as a fraction of the image's (before scaling).
    scale_std: std of the scale factor (N(1, scale_std), clipped to [0.6, 1.4]), used
        when ``scale_range`` is None.
    scale_range: (lo, hi): the scale factor is log-uniform in [lo, hi] instead.
    max_rotation: rotation amplitude in radians (uniform in [-max, max]).
    full_rotation_prob: probability of drawing the rotation uniformly in [-pi, pi]
        instead (upside-down and 90 deg views).
    perspective: corner displacement amplitude as a fraction of the patch side.
    aspect: "output": the patch has the aspect ratio of the image it is warped onto, so
        the homography does not stretch one axis more than the other (a square patch for
        a square crop); "source": the patch has the source image's aspect ratio whatever
        the output's (plloc's first training runs: a 481 x 321 image's patch was squeezed
        onto a square crop, 1.5x more magnified vertically than horizontally).
    """

    patch_ratio: float = 0.85
    scale_std: float = 0.1
    max_rotation: float = 1.57
    perspective: float = 0.2
    scale_range: tuple[float, float] | None = None
    full_rotation_prob: float = 0.0
    aspect: str = "output"

    def __post_init__(self):
        check_types(self)
        check_choice(self.aspect, ("output", "source"), "aspect")


def sample_quad(
    rng: np.random.Generator,
    src_hw: tuple[int, int],
    params: HomographyParams,
    out_wh: tuple[int, int] | None = None,
    tries: int = 50,
) -> np.ndarray:
    """A random quadrilateral (4 x 2, x y, clockwise from top-left) inside the source image,
    to be warped onto an image of size ``out_wh`` (w, h; None: the source's size). Its
    aspect ratio follows ``params.aspect`` ("source" ignores ``out_wh``); its longer side is
    ``patch_ratio * scale`` times the source's shorter side before the perspective jitter,
    shrunk by 0.9 per retry when the draw does not fit in the image (the rotation too)."""
    h, w = src_hw
    ow, oh = (w, h) if out_wh is None or params.aspect == "source" else out_wh
    best = None
    for i in range(tries):
        shrink = 0.9**i  # fall back to smaller, milder quads when the draw leaves the image
        side = params.patch_ratio * shrink
        unit = np.array([[-0.5, -0.5], [0.5, -0.5], [0.5, 0.5], [-0.5, 0.5]]) * side
        unit = unit + rng.uniform(-1, 1, (4, 2)) * params.perspective * side * 0.5
        if params.scale_range is None:
            scale = float(np.clip(rng.normal(1.0, params.scale_std), 0.6, 1.4))
        else:
            lo, hi = np.log(params.scale_range)
            scale = float(np.exp(rng.uniform(lo, hi)))
        full = params.full_rotation_prob > 0 and rng.random() < params.full_rotation_prob
        amp = np.pi if full else params.max_rotation
        ang = rng.uniform(-amp, amp) * shrink
        rot = np.array([[np.cos(ang), -np.sin(ang)], [np.sin(ang), np.cos(ang)]])
        # (this order of operations gives the quads of the runs before ``aspect`` to the bit)
        pts = unit @ rot.T * scale * np.array([ow, oh]) / max(ow, oh) * min(w, h)
        # translate to a random position keeping the quad inside [0, w-1] x [0, h-1]
        lo = -pts.min(axis=0)
        hi = np.array([w - 1, h - 1]) - pts.max(axis=0)
        if np.all(hi >= lo):
            return pts + rng.uniform(lo, hi)
        best = pts
    assert best is not None
    return best - best.min(axis=0)


def quad_to_rect(quad: np.ndarray, out_wh: tuple[int, int]) -> np.ndarray:
    """Homography mapping the quad's corners onto the corners of an out_w x out_h image."""
    ow, oh = out_wh
    dst = np.array([[0, 0], [ow - 1, 0], [ow - 1, oh - 1], [0, oh - 1]], np.float32)
    return cv2.getPerspectiveTransform(quad.astype(np.float32), dst).astype(np.float64)


def random_homography(
    rng: np.random.Generator, src_hw: tuple[int, int], out_wh: tuple[int, int], params: HomographyParams
) -> np.ndarray:
    return quad_to_rect(sample_quad(rng, src_hw, params, out_wh), out_wh)


def local_scale(H: np.ndarray, pts: np.ndarray) -> np.ndarray:
    """sqrt(|det J|) of the homography at each point: how much it stretches distances."""
    pts = np.asarray(pts, np.float64).reshape(-1, 2)
    p = np.concatenate([pts, np.ones((len(pts), 1))], axis=1) @ H.T
    z = p[:, 2]
    return np.sqrt(np.abs(np.linalg.det(H)) / np.abs(z) ** 3)
