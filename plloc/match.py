"""Matching stage: features.h5 + pairs -> matches.h5 (resumable, atomic).

Like extraction, the output is built in ``<output>.partial`` and renamed when every
pair is done; a rerun skips pairs already matched with the same configuration.
"""

from __future__ import annotations

import logging
import os
from collections.abc import Callable
from dataclasses import asdict, dataclass, field
from pathlib import Path

import h5py
import numpy as np
from tqdm import tqdm

from .config import config_from_dict
from .extract import _open_resumable
from .geometry import sampson_mask
from .io import list_images, list_pairs, read_features_from, write_matches
from .matching import (
    LineMatchConfig,
    guided_line_mask,
    match_lines,
    match_points,
    two_view_geometry,
)
from .types import Features

logger = logging.getLogger(__name__)


@dataclass
class MatchConfig:
    """Options of the matching stage.

    ratio / min_similarity: point matcher options (None = plain mutual NN).
    lines: ``LineMatchConfig`` fields.
    guided: restrict line matching to the candidates allowed by the two-view geometry:
        the known fundamental matrix when there is one, else the homography or
        fundamental matrix fitted to the point matches.
    epipolar_threshold: with known poses (``run(..., fundamentals=...)``, what
        ``plloc triangulate`` does): points are matched (mutual NN) only among pairs
        within this Sampson distance (px).
    """

    ratio: float | None = None
    min_similarity: float | None = None
    guided: bool = False
    epipolar_threshold: float | None = None
    lines: dict = field(default_factory=dict)

    @classmethod
    def from_dict(cls, options: dict) -> MatchConfig:
        conf = config_from_dict(cls, options, "matching")
        conf.lines = LineMatchConfig.from_dict(conf.lines).to_dict()
        return conf

    def to_dict(self) -> dict:
        return asdict(self)


def match_pair(
    f0: Features, f1: Features, config: MatchConfig | None = None, F: np.ndarray | None = None
) -> dict[str, np.ndarray]:
    """Point and line matches of two images' features (the matches.h5 fields).

    F: fundamental matrix of the pair from known poses (x1^T F x0 = 0, COLMAP-convention
    pixels); used when ``config.epipolar_threshold`` is set.
    """
    conf = config or MatchConfig()
    known = conf.epipolar_threshold is not None
    pcand = None
    if known:
        if F is None:
            raise ValueError("epipolar_threshold is set but no fundamental matrix was given for the pair.")
        pcand = sampson_mask(f0.keypoints, f1.keypoints, F, conf.epipolar_threshold)
    pm, ps = match_points(
        f0.descriptors, f1.descriptors, ratio=conf.ratio, min_similarity=conf.min_similarity, candidates=pcand
    )
    cand = None
    if conf.guided and len(f0.lines) and len(f1.lines):
        geometry = ("fundamental", F) if known else two_view_geometry(f0.keypoints, f1.keypoints, pm)
        cand = guided_line_mask(f0.lines, f1.lines, geometry)
    lm, ls, lf = match_lines(f0.line_descriptors, f1.line_descriptors, candidates=cand, **conf.lines)
    return {"point_matches": pm, "point_scores": ps, "line_matches": lm, "line_scores": ls, "line_flips": lf}


def check_pairs(pairs: list[tuple[str, str]], available: list[str], source) -> None:
    have = set(available)
    missing = sorted({n for p in pairs for n in p if n not in have})
    if missing:
        raise KeyError(
            f"{len(missing)} image(s) of the pairs are not in {source}: {missing[:5]}"
            f"{' ...' if len(missing) > 5 else ''}. Extract them first or fix the pairs file."
        )


def run(
    features: str | Path,
    pairs: list[tuple[str, str]],
    output: str | Path,
    config: MatchConfig | None = None,
    overwrite: bool = False,
    fundamentals: Callable[[str, str], np.ndarray] | None = None,
) -> Path:
    """Match every pair of images of ``features`` into ``output`` (layout in ``plloc.io``).

    fundamentals: ``(name0, name1) -> F`` from known poses, needed when
    ``config.epipolar_threshold`` is set (pose-guided matching).
    """
    conf = config or MatchConfig()
    if conf.epipolar_threshold is not None and fundamentals is None:
        raise ValueError("epipolar_threshold needs known poses: pass fundamentals=(name0, name1) -> F.")
    features, output = Path(features), Path(output)
    if not features.is_file():
        raise FileNotFoundError(f"Features file not found: {features}. Run `plloc extract` first.")
    output.parent.mkdir(parents=True, exist_ok=True)
    partial = output.with_name(output.name + ".partial")
    with h5py.File(features, "r") as fh:
        check_pairs(pairs, list_images(fh), features)
        out = _open_resumable(
            output, partial, {"matching": conf.to_dict(), "features": features.name}, overwrite
        )
        try:
            done = set(list_pairs(out))
            todo = [p for p in pairs if p not in done and p[::-1] not in done]
            logger.info("Matching %d pairs (%d already done) into %s", len(todo), len(done), output)
            cache: dict[str, Features] = {}

            def get(name: str) -> Features:
                if name not in cache:
                    if len(cache) > 64:
                        cache.clear()
                    cache[name] = read_features_from(fh, name)
                return cache[name]

            for a, b in tqdm(todo, desc="match", unit="pair", disable=not todo):
                f0, f1 = get(a), get(b)
                if f0.descriptors.shape[1:] != f1.descriptors.shape[1:]:
                    raise ValueError(
                        f"Descriptors of {a} ({f0.descriptors.shape[1]}-d) and {b} "
                        f"({f1.descriptors.shape[1]}-d) differ: extract all images with the same model."
                    )
                F = fundamentals(a, b) if conf.epipolar_threshold is not None else None
                write_matches(out, a, b, match_pair(f0, f1, conf, F))
                out.flush()
        finally:
            out.close()
    os.replace(partial, output)
    return output
