"""Data contracts shared by every plloc module.

Conventions (at every API boundary):
* pixels: COLMAP convention, the centre of the top-left pixel is (0.5, 0.5);
* keypoints: N x 2 float32 (x, y); scores N; descriptors N x D float32, L2-normalised;
* line segments: L x 2 x 2 float32 (endpoint, xy); line descriptors L x 2 x D
  (one descriptor per endpoint, in the same endpoint order);
* poses: ``cam_from_world`` (world-to-camera: x_cam = R X_world + t).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

FEATURE_FIELDS = (
    "keypoints",
    "keypoint_scores",
    "descriptors",
    "lines",
    "line_scores",
    "line_descriptors",
)


@dataclass
class Features:
    """Local features of one image, in original-image pixels (COLMAP convention).

    Attributes:
        keypoints: N x 2 float32 (x, y).
        keypoint_scores: N float32 detection scores in [0, 1].
        descriptors: N x 128 float32, L2-normalised.
        lines: L x 2 x 2 float32 segment endpoints (x, y).
        line_scores: L float32 (sqrt of the length in pixels).
        line_descriptors: L x 2 x 128 float32 descriptors of the two endpoints.
        image_size: (width, height) of the original image.
        distance_field: H x W float32 distance to the nearest line in pixels, (0, 5],
            at the resolution the network ran at (None when the model has no DF head or
            when read back from a features file).
    """

    keypoints: np.ndarray
    keypoint_scores: np.ndarray
    descriptors: np.ndarray
    lines: np.ndarray
    line_scores: np.ndarray
    line_descriptors: np.ndarray
    image_size: tuple[int, int]
    distance_field: np.ndarray | None = field(default=None, repr=False)

    @classmethod
    def empty(cls, image_size: tuple[int, int], dim: int = 128) -> Features:
        return cls(
            keypoints=np.zeros((0, 2), np.float32),
            keypoint_scores=np.zeros((0,), np.float32),
            descriptors=np.zeros((0, dim), np.float32),
            lines=np.zeros((0, 2, 2), np.float32),
            line_scores=np.zeros((0,), np.float32),
            line_descriptors=np.zeros((0, 2, dim), np.float32),
            image_size=(int(image_size[0]), int(image_size[1])),
        )

    def __len__(self) -> int:
        return len(self.keypoints)

    def __repr__(self) -> str:
        w, h = self.image_size
        return (
            f"Features({len(self.keypoints)} keypoints, {len(self.lines)} lines, "
            f"image {w}x{h}, dim {self.descriptors.shape[1]})"
        )


MATCH_FIELDS = ("point_matches", "point_scores", "line_matches", "line_scores", "line_flips")


@dataclass
class Matches:
    """Point and line matches of one image pair (name0, name1).

    Attributes:
        point_matches: K x 2 int32, indices into image 0's and image 1's keypoints.
        point_scores: K float32 (cosine similarity).
        line_matches: M x 2 int32, indices into the two images' lines.
        line_scores: M float32 (assignment probability).
        line_flips: M bool: endpoint 0 of image 0's line corresponds to endpoint 1 of
            image 1's.
    """

    point_matches: np.ndarray
    point_scores: np.ndarray
    line_matches: np.ndarray
    line_scores: np.ndarray
    line_flips: np.ndarray

    @classmethod
    def empty(cls) -> Matches:
        z = np.zeros((0, 2), np.int32)
        return cls(z, np.zeros(0, np.float32), z.copy(), np.zeros(0, np.float32), np.zeros(0, bool))

    def swapped(self) -> Matches:
        """The same matches seen from (name1, name0): columns swapped, flips unchanged."""
        return Matches(
            self.point_matches[:, ::-1].copy(),
            self.point_scores,
            self.line_matches[:, ::-1].copy(),
            self.line_scores,
            self.line_flips,
        )

    def __repr__(self) -> str:
        return f"Matches({len(self.point_matches)} points, {len(self.line_matches)} lines)"
