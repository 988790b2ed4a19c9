"""Matching stage: features.h5 + pairs -> matches.h5 (resumable, atomic, content-identified).

Like extraction, the output is built in ``<output>.partial`` and renamed when every pair
is done (``plloc.io.stage_file``). matches.h5 records the matcher options and the identity
of the features file; each pair records the digests of the two images' features (and of
the known geometry that guided it). A rerun skips pairs whose record is current,
recomputes pairs whose images were re-extracted, and refuses a file made with other
options or from another features file unless ``overwrite``.
"""

from __future__ import annotations

import logging
from collections.abc import Callable
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np
from tqdm import tqdm

from .config import check_range, check_types, config_from_dict, option
from .geometry import sampson_mask
from .io import (
    FeatureFile,
    array_digest,
    match_entries,
    pair_key,
    refuse_output_is_input,
    stage_file,
    write_matches,
)
from .matching import (
    LineMatchConfig,
    guided_line_mask,
    match_lines,
    match_points,
    two_view_geometry,
)
from .runtime import HeapTrimmer
from .types import Features, Matches

logger = logging.getLogger(__name__)


@dataclass(frozen=True)
class MatchConfig:
    """Options of the matching stage.

    lines: the line matcher's options (``LineMatchConfig``).
    epipolar_threshold: with known poses (``run(..., fundamentals=...)``, what
        ``plloc triangulate --guided`` does): points are matched (mutual NN) only among
        pairs within this Sampson distance (px).
    """

    ratio: float | None = option(None, "point ratio test (default: plain mutual NN)")
    min_similarity: float | None = option(None, "minimum cosine similarity of a point match")
    guided: bool = option(
        False, "restrict line matches to the two-view geometry of the point matches (or known poses)"
    )
    epipolar_threshold: float | None = option(None, "pose-guided point matching (px)", cli=False)
    lines: LineMatchConfig = field(default_factory=LineMatchConfig)

    def __post_init__(self):
        check_types(self)
        check_range(self.ratio, "ratio", 0.0, 1.0, allow_none=True)
        check_range(self.min_similarity, "min_similarity", -1.0, 1.0, allow_none=True)
        check_range(self.epipolar_threshold, "epipolar_threshold", 0.0, allow_none=True)
        if isinstance(self.lines, dict):
            object.__setattr__(self, "lines", LineMatchConfig.from_dict(self.lines))
        if not isinstance(self.lines, LineMatchConfig):
            raise ValueError(f"lines must be a LineMatchConfig or a dict, got {type(self.lines).__name__}.")

    @classmethod
    def from_dict(cls, options: dict) -> MatchConfig:
        return config_from_dict(cls, options, "matching")

    def to_dict(self) -> dict:
        return asdict(self)


def match_pair(
    f0: Features, f1: Features, config: MatchConfig | None = None, F: np.ndarray | None = None
) -> Matches:
    """Point and line matches of two images' features.

    F: fundamental matrix of the pair from known poses (x1^T F x0 = 0, COLMAP-convention
    pixels); used when ``config.epipolar_threshold`` is set or ``config.guided``.
    """
    conf = config or MatchConfig()
    if f0.descriptors.shape[1:] != f1.descriptors.shape[1:]:
        raise ValueError(
            f"Descriptors of {f0.descriptors.shape[1]} and {f1.descriptors.shape[1]} dimensions cannot be "
            "matched: extract all images with the same model."
        )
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
        geometry = ("fundamental", F) if F is not None else two_view_geometry(f0.keypoints, f1.keypoints, pm)
        cand = guided_line_mask(f0.lines, f1.lines, geometry)
    lm, ls, lf = match_lines(f0.line_descriptors, f1.line_descriptors, candidates=cand, **asdict(conf.lines))
    return Matches(pm, ps, lm, ls, lf)


def check_pairs(pairs: list[tuple[str, str]], available: list[str], source) -> None:
    have = set(available)
    missing = sorted({n for p in pairs for n in p if n not in have})
    if missing:
        raise KeyError(
            f"{len(missing)} image(s) of the pairs are not in {source}: {missing[:5]}"
            f"{' ...' if len(missing) > 5 else ''}. Extract them first or fix the pairs file."
        )
    selfpairs = [p for p in pairs if p[0] == p[1]]
    if selfpairs:
        raise ValueError(
            f"The pairs list holds {len(selfpairs)} image(s) paired with themselves: {selfpairs[:3]}."
        )


def unique_pairs(pairs: list[tuple[str, str]]) -> list[tuple[str, str]]:
    """Pairs without repeats (a pair and its reverse are one pair), first order kept."""
    seen, out = set(), []
    for a, b in pairs:
        key = (a, b) if a <= b else (b, a)
        if key not in seen:
            seen.add(key)
            out.append((a, b))
    return out


def run(
    features: str | Path,
    pairs: list[tuple[str, str]] | str | Path,
    output: str | Path,
    config: MatchConfig | None = None,
    overwrite: bool = False,
    fundamentals: Callable[[str, str], np.ndarray] | None = None,
    pool=None,
) -> Path:
    """Match every pair of images of ``features`` into ``output`` (layout in ``plloc.io``).

    pairs: ``(name0, name1)`` tuples of image names as stored in ``features``, or the path of
    a pairs file (one ``name0 name1`` per line, as ``plloc pairs`` writes).

    fundamentals: ``(name0, name1) -> F`` from known poses, needed when
    ``config.epipolar_threshold`` is set (pose-guided matching); F is part of each pair's
    identity then.
    pool: a ``plloc.distributed.RayPool`` to fan the pairs out over its workers.
    """
    conf = config or MatchConfig()
    uses_f = conf.epipolar_threshold is not None or (conf.guided and fundamentals is not None)
    if conf.epipolar_threshold is not None and fundamentals is None:
        raise ValueError("epipolar_threshold needs known poses: pass fundamentals=(name0, name1) -> F.")
    output = Path(output)
    if isinstance(pairs, (str, Path)):
        from .pairs import read_pairs

        pairs = read_pairs(pairs)
    bad = [
        p
        for p in pairs
        if isinstance(p, (str, bytes)) or not (len(p) == 2 and all(isinstance(n, str) for n in p))
    ]
    if bad:
        raise ValueError(
            f"pairs must be (name0, name1) tuples of image names or a pairs file's path; got {bad[0]!r}. "
            "Read a pairs file with plloc.pairs.read_pairs or pass its path."
        )
    pairs = unique_pairs([(str(a), str(b)) for a, b in pairs])  # (numpy string rows too)
    refuse_output_is_input(output, features, action="matching")
    with FeatureFile(features) as ff:
        check_pairs(pairs, ff.names, features)
        identity = {"stage": "matches", "matching": conf.to_dict(), "features": ff.identity_digest}
        with stage_file(output, identity, "matches", overwrite) as out:
            from .shards import merge_shards

            merge_shards(out, output, identity)  # what the workers of a killed run finished
            stored = match_entries(out)

            def want(a: str, b: str) -> tuple[dict, np.ndarray | None]:
                F = fundamentals(a, b) if uses_f else None
                geo = array_digest(np.asarray(F, np.float64)) if F is not None else ""
                return {"features0": ff.digest(a), "features1": ff.digest(b), "geometry": geo}, F

            todo, stale = [], 0
            for a, b in pairs:
                key = (b, a) if (b, a) in stored and (a, b) not in stored else (a, b)
                ident, F = want(*key)
                if stored.get(key) == ident:
                    continue
                stale += key in stored
                todo.append((key, ident, F))
            if stale:
                logger.warning(
                    "%d pair(s) were matched from other features or poses; matching them again.", stale
                )
            logger.info(
                "Matching %d pairs (%d already done) into %s", len(todo), len(pairs) - len(todo), output
            )
            if pool is not None and todo:
                if uses_f:
                    raise ValueError(
                        "Pose-guided matching (known poses) runs in one process: drop --workers."
                    )
                for (a, b), _, _ in todo:
                    if pair_key(a, b) in out:
                        del out[pair_key(a, b)]
                pool.match(Path(features), [key for key, _, _ in todo], output, conf.to_dict())
                merge_shards(out, output, identity)
                todo = []
            trim = HeapTrimmer(64)
            for (a, b), ident, F in tqdm(todo, desc="match", unit="pair", disable=not todo):
                trim.step()
                write_matches(out, a, b, match_pair(ff.read(a), ff.read(b), conf, F), ident)
                out.flush()
    return output
