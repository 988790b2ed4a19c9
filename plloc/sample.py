"""A generated sample image (no download): a textured room corner with boxes and posters.

Used by the README's quick start and by tests that need an image with straight edges.
"""

from __future__ import annotations

import cv2
import numpy as np


def sample_image(width: int = 640, height: int = 480, seed: int = 0) -> np.ndarray:
    """An H x W x 3 uint8 RGB image with many straight edges and blob texture."""
    rng = np.random.default_rng(seed)
    img = np.zeros((height, width, 3), np.float32)
    # smooth random background texture
    noise = rng.random((height // 8 + 1, width // 8 + 1, 3)).astype(np.float32)
    img[:] = cv2.resize(noise, (width, height), interpolation=cv2.INTER_CUBIC)[:height, :width] * 80 + 60
    # floor / wall split with perspective
    pts = np.array(
        [[0, int(height * 0.7)], [width, int(height * 0.6)], [width, height], [0, height]], np.int32
    )
    cv2.fillPoly(img, [pts], (90, 70, 50))
    for _ in range(14):
        x0, y0 = int(rng.integers(0, width - 60)), int(rng.integers(0, height - 60))
        w, h = int(rng.integers(30, 160)), int(rng.integers(30, 140))
        colour = tuple(float(c) for c in rng.integers(20, 235, 3))
        cv2.rectangle(img, (x0, y0), (x0 + w, y0 + h), colour, -1)
        if rng.random() < 0.5:  # stripes: many parallel edges
            for k in range(y0, y0 + h, 8):
                cv2.line(img, (x0, k), (x0 + w, k), tuple(255 - c for c in colour), 2)
    for _ in range(40):  # blobs: keypoint texture
        c = (int(rng.integers(0, width)), int(rng.integers(0, height)))
        cv2.circle(img, c, int(rng.integers(2, 7)), tuple(float(v) for v in rng.integers(0, 255, 3)), -1)
    img = cv2.GaussianBlur(img, (3, 3), 0.7)
    img += rng.normal(0, 2.0, img.shape).astype(np.float32)
    return np.clip(img, 0, 255).astype(np.uint8)
