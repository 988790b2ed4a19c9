"""Point triangulation with known poses: extract -> pairs -> match -> COLMAP -> 3D points + lines.

``triangulate_scene(images, reference, output)`` is the library call behind
``plloc triangulate``. Its stage files are cached in ``output`` (features.h5, pairs.txt,
matches.h5) and identified by content (``plloc.io``), so a rerun resumes and a rerun with
other weights or options is refused unless ``overwrite``; the database, the model
(``output/model``, COLMAP binary + text), the 3D lines, the exports and ``map.json`` (the
identity of the map's parts, checked by ``LocalizationMap.load``) are rebuilt only when
their inputs changed: ``map.json`` records the digest of everything the COLMAP and lifting
stages read (reference cameras and poses, the images, the features' digests, the content
of every pair's matches, the options, the depth maps' identity, the mapping code and the
versions of the libraries it runs on) and the sha256 of every file they wrote; a rerun with
the same digest whose files are all unchanged reuses them, anything else rebuilds them.

Cameras of any COLMAP model are accepted: keypoints and lines are undistorted with the
camera model (``colmap.undistort``) for the pose-based verification and the line
lifting; COLMAP's triangulation handles the distortion itself.
"""

from __future__ import annotations

import contextlib
import json
import logging
import os
import shutil
import sys
import time
from dataclasses import asdict, dataclass, field, fields, replace
from pathlib import Path

import numpy as np
from tqdm import tqdm

from .. import extract, match
from ..config import check_range, check_types, config_from_dict, option
from ..extractor import Extractor, load_model
from ..geometry import sampson_error
from ..io import FeatureFile, MatchFile, array_digest, code_identity, digest, feature_counts, file_sha256
from ..pairs import pose_pairs, write_pairs
from ..runtime import record_stage, stage
from .colmap import (
    check_image_names,
    create_database,
    fundamental_from_poses,
    model_digest,
    pose_matrix,
    read_reference,
    subset_model,
    triangulate,
    undistort,
    write_two_view,
)
from .depth import correct_points_with_depth
from .export import export_map, line_histogram
from .lines3d import LiftConfig, lift_lines, track_errors, views_from_reconstruction

logger = logging.getLogger(__name__)


@dataclass(frozen=True)
class TriangulationConfig:
    """Options of known-pose mapping (``plloc triangulate``)."""

    num_neighbors: int = option(10, "pairs: nearest cameras matched with each image (known poses)")
    max_angle: float = option(90.0, "pairs: largest viewing-direction difference of a pair (deg)")
    max_error: float = option(4.0, "verification: largest Sampson distance under the known poses (px)")
    max_reproj_error: float = option(4.0, "COLMAP: largest reprojection error of a 3D point (px)")
    adaptive_limit: bool = option(
        True,
        "triangulate again with COLMAP's observation filter at 3x the median reprojection error "
        "of the first pass, not below 2 px at the resolution the network saw, when that is below "
        "--max-reproj-error (accurate poses: more accurate points; --no-adaptive-limit: one pass "
        "at --max-reproj-error)",
    )
    min_angle: float = option(1.5, "COLMAP: smallest triangulation angle of a 3D point (deg)")
    guided: bool = option(
        False,
        "pose-guided point matching (candidates within --max-error px Sampson distance): "
        "more points, less accurate",
    )
    lines: bool = option(True, "lift 3D lines (--no-lines: points only)")

    def __post_init__(self):
        check_types(self)
        check_range(self.num_neighbors, "num_neighbors", 1)
        check_range(self.max_angle, "max_angle", 0.0, 180.0)
        if self.max_angle == 0:  # no pair would pass: an empty map
            raise ValueError("max_angle must be > 0 (degrees between viewing directions), got 0.")
        check_range(self.max_error, "max_error", 0.0)
        check_range(self.max_reproj_error, "max_reproj_error", 0.1)
        check_range(self.min_angle, "min_angle", 0.0, 90.0)

    @classmethod
    def from_dict(cls, options: dict) -> TriangulationConfig:
        return config_from_dict(cls, options, "triangulation")


@dataclass
class TriangulationResult:
    reconstruction: object  # pycolmap.Reconstruction
    model_dir: Path
    features: Path
    matches: Path
    pairs: list[tuple[str, str]]
    unmatched: list[str]  # known poses: images without matches; SfM: images not registered
    line_tracks: list = field(default_factory=list)
    line_errors: np.ndarray = field(default_factory=lambda: np.zeros(0))
    outputs: dict = field(default_factory=dict)
    reproj_limit: float | None = None  # px, COLMAP's observation filter in the final pass
    unmatched_key: str = "images_without_matches"  # what ``unmatched`` counts, in the summary
    line_report: dict = field(default_factory=dict)  # line_report.json (``export_map``)

    def summary(self) -> dict:
        """The map in figures: images (registered / in the model), 3D points, the
        observations per point, the views per 3D line track (a histogram: every track has
        at least ``LiftConfig.min_views``), and how the lines fare in the map's images
        (``plloc.mapping.judge``: supported, or unsupported and why)."""
        from .judge import format_judgement

        rec = self.reconstruction
        errs = [p.error for p in rec.points3D.values()]
        lens = [p.track.length() for p in rec.points3D.values()]
        out = {
            "images": rec.num_images(),
            "images_registered": rec.num_reg_images(),
            "points3D": rec.num_points3D(),
            "mean_track_length": float(np.mean(lens)) if lens else 0.0,
            "median_reprojection_error": float(np.median(errs)) if errs else float("nan"),
            "line_tracks": len(self.line_tracks),
            "line_tracks_by_views": line_histogram(self.line_tracks),
            "median_line_reprojection_error": float(np.median(self.line_errors))
            if len(self.line_errors)
            else float("nan"),
        }
        if self.line_report.get("judged"):
            out["lines_in_map_images"] = format_judgement(self.line_report["judged"])
        out[self.unmatched_key] = len(self.unmatched)
        return out | ({} if self.reproj_limit is None else {"reprojection_limit": self.reproj_limit})


# The adaptive reprojection limit (``TriangulationConfig.adaptive_limit``), chosen on validation
# data only (plloc's synthetic ETH3D-style scenes with seeds 1-5, exact and perturbed reference
# poses, and castle-P19; README, *Known-pose mapping*): with exact poses a 2 px limit keeps 1-4 %
# fewer points and raises the accuracy at 2 cm by one point, while reference poses off by 0.1 deg
# lose ~40 % of their points under it; 3x the median error of a first pass tells the two apart.
ADAPTIVE_FACTOR = 3.0
ADAPTIVE_FLOOR = 2.0  # px at the resolution the network saw


@contextlib.contextmanager
def _opened(features: str | Path | FeatureFile):
    """``features`` as an open ``FeatureFile``: the caller's own (left open), or opened here."""
    if isinstance(features, FeatureFile):
        yield features
    else:
        with FeatureFile(features) as ff:
            yield ff


def network_scale(features: str | Path | FeatureFile, names) -> float:
    """Median over ``names`` of (original image long side) / (long side the network saw), from
    the extractor options in the features file's identity (1.0 for features plloc did not
    extract, e.g. converted from hloc)."""
    with _opened(features) as ff:
        ext = ff.identity.get("extractor")
        if not ext:
            return 1.0
        scales = []
        for n in names:
            if n not in ff.entries:
                continue
            long_side = int(max(ff.h5[n].attrs["image_size"]))
            seen = ext.get("resize") or min(long_side, ext.get("max_side") or long_side)
            scales.append(long_side / seen)
    # an image the network saw enlarged gets no finer limit (upscaling adds no precision)
    return max(1.0, float(np.median(scales))) if scales else 1.0


def adaptive_reproj_limit(rec, max_reproj_error: float, scale: float = 1.0) -> float:
    """The reprojection limit (px) for a second triangulation: ``ADAPTIVE_FACTOR`` x the median
    reprojection error of the points of ``rec`` (triangulated with ``max_reproj_error``), not
    below ``ADAPTIVE_FLOOR`` x ``scale`` (network pixels -> image pixels) and not above
    ``max_reproj_error``."""
    errs = [p.error for p in rec.points3D.values()]
    if not errs:
        return float(max_reproj_error)
    limit = max(ADAPTIVE_FLOOR * scale, ADAPTIVE_FACTOR * float(np.median(errs)))
    return float(min(max_reproj_error, limit))


def triangulate_adaptive(
    rec, db_path: Path, images: Path, output: Path, max_reproj_error: float, min_angle: float, scale=1.0
):
    """``colmap.triangulate`` with the adaptive second pass (``TriangulationConfig.adaptive_limit``):
    returns (model, the observation filter of its last pass in px). ``max_reproj_error`` and
    ``min_angle`` are ``TriangulationConfig``'s; ``scale``: image pixels per network pixel
    (``network_scale``); None: one pass at ``max_reproj_error``."""
    tri = triangulate(rec, db_path, images, output, max_reproj_error, min_angle)
    limit = float(max_reproj_error) if scale is None else adaptive_reproj_limit(tri, max_reproj_error, scale)
    if limit < max_reproj_error:
        shutil.rmtree(output, ignore_errors=True)
        # only the filter is tightened: completing / merging tracks at the user's limit keeps
        # a track whole where one of its views is off (castle-P19: 3.22 observations per point
        # against 3.17 with all three tightened)
        tri = triangulate(rec, db_path, images, output, max_reproj_error, min_angle, limit)
    return tri, limit


def run_extraction(model, images: Path, output: Path, names, overwrite: bool, cache) -> Path:
    """``extract.run`` timed into the stage log: the whole stage ("map features", all
    images), then how many images the network extracted and how many came from the feature
    cache (rows with a leading "  ")."""
    stats: dict = {}
    with stage("map features", len(names)):
        feats = extract.run(model, images, output, names=names, overwrite=overwrite, cache=cache, stats=stats)
    if stats:
        record_stage("  extracted", stats["extract_seconds"], stats["extracted"])
        record_stage("  from the feature cache", stats["cache_seconds"], stats["cached"])
        if stats["done"]:
            record_stage("  already in features.h5", 0.0, stats["done"])
    return feats


def read_pair_matches(
    names, features: str | Path | FeatureFile, matches: Path, pairs
) -> dict[tuple[str, str], object]:
    """Validated matches of the pairs among ``names`` (read before anything is written:
    indices out of range, or matches of other features, are refused here). ``features``: a
    path, or the ``FeatureFile`` the caller has open (so too in the helpers below)."""
    names = set(names)
    out = {}
    with _opened(features) as ff, MatchFile(matches) as mf:
        counts = {n: feature_counts(ff.read(n)) for n in names if n in ff.entries}
        for a, b in pairs:
            if a in counts and b in counts:
                out[a, b] = mf.get(a, b, counts[a], counts[b], digests=(ff.digest(a), ff.digest(b)))
    return out


def lift_scene_lines(
    rec, features: str | Path | FeatureFile, pair_matches: dict, config: LiftConfig | None = None
):
    """3D line tracks of a model from the cached features and validated line matches."""
    with _opened(features) as ff:
        lines = {im.name: ff.read(im.name).lines for im in rec.images.values() if im.name in ff.entries}
    views, names = views_from_reconstruction(rec, lines)
    idx = {n: i for i, n in enumerate(names)}
    lm = {(idx[a], idx[b]): m.line_matches for (a, b), m in pair_matches.items() if a in idx and b in idx}
    obs = {}
    by_name = {im.name: im for im in rec.images.values()}
    for k, n in enumerate(names):
        im = by_name[n]
        pts = [(p.xy, rec.points3D[p.point3D_id].xyz, p.point3D_id) for p in im.points2D if p.has_point3D()]
        if pts:
            xy = undistort(rec.cameras[im.camera_id], np.array([a for a, _, _ in pts]))
            obs[k] = (xy, np.array([b for _, b, _ in pts]), np.array([c for _, _, c in pts]))
    logger.info(
        "Lifting 3D lines: %d images, %d line matches in %d pairs ...",
        len(names),
        sum(len(m) for m in lm.values()),
        len(lm),
    )
    t = time.perf_counter()
    tracks = lift_lines(views, lm, config, point_obs=obs)
    logger.info("Lifted %d 3D line tracks in %.1f s", len(tracks), time.perf_counter() - t)
    return tracks, views, names


def verify_and_write(
    rec, db, features: str | Path | FeatureFile, pair_matches: dict, max_error: float = 4.0
) -> list[str]:
    """Keep the point matches consistent with the known poses (Sampson error <= max_error
    px, on undistorted keypoints) and write keypoints, matches and two-view geometries;
    returns the images left without any verified match."""
    by_name = {im.name: im for im in rec.images.values()}
    with _opened(features) as ff:
        kp = {n: ff.read(n).keypoints for n in by_name}
    und = {n: undistort(rec.cameras[by_name[n].camera_id], kp[n]) for n in by_name}
    for name, im in by_name.items():
        db.write_keypoints(im.image_id, kp[name].astype(np.float32))
    counts = dict.fromkeys(by_name, 0)
    for (a, b), m in tqdm(pair_matches.items(), desc="verify", unit="pair"):
        pm = m.point_matches.astype(np.int64)
        if len(pm) == 0:
            continue
        ia, ib = by_name[a], by_name[b]
        F = fundamental_from_poses(rec, ia, ib)
        ok = sampson_error(F, und[a][pm[:, 0]], und[b][pm[:, 1]]) <= max_error
        write_two_view(db, ia.image_id, ib.image_id, pm, ok)
        counts[a] += int(ok.sum())
        counts[b] += int(ok.sum())
    return sorted(n for n, c in counts.items() if c == 0)


_LINE_FILES = ("lines.h5", "lines.obj", "lines.ply", "lines_in_view.png", "line_report.json")


def mapping_code_identity() -> dict:
    """The code between the stage files and the map: plloc's modules on that path (sha256)
    and the versions of the libraries they run on."""
    from .. import evaluation_lines3d, geometry, image, io, viz
    from . import _lines3d_core, colmap, depth, export, lines3d

    mods = (geometry, image, io, viz, evaluation_lines3d, _lines3d_core, colmap, depth, export, lines3d)
    dists = (
        "plloc",
        "pycolmap",
        "numpy",
        "scipy",
        "numba",
        "h5py",
        "opencv-python-headless",
        "opencv-python",
    )
    return code_identity((*mods, sys.modules[__name__]), dists)


def map_inputs(
    rec,
    images: Path,
    features: str | Path | FeatureFile,
    pair_matches: dict,
    conf: TriangulationConfig,
    lift,
    depth_identity,
) -> str:
    """Digest of everything the database, COLMAP, lifting and export stages read: the
    reference model (cameras, poses), the images (COLMAP colours the points from them), the
    features' identity and per-image digests, the content of every pair's matches, the
    options, the depth maps and the code."""
    fid, feats = _feature_digests(rec, features)
    per_pair = [
        [a, b, array_digest(*(getattr(m, f.name) for f in fields(m)))]
        for (a, b), m in sorted(pair_matches.items())
    ]
    return digest(
        {
            "reference": model_digest(rec),
            "images": {n: file_sha256(images / n) for n in sorted(feats)},
            "features_identity": fid,
            "features": feats,
            "matches": digest(per_pair),
            "config": asdict(conf),
            "lift": None if lift is None else asdict(lift),
            "depth": depth_identity,
            "code": mapping_code_identity(),
        }
    )


def _feature_digests(rec, features: str | Path | FeatureFile) -> tuple[str, dict[str, str]]:
    """(identity digest of the features file, image name -> features digest) of the model's images."""
    with _opened(features) as ff:
        return ff.identity_digest, {im.name: ff.digest(im.name) for im in rec.images.values()}


def _output_digests(output: Path, files: list[Path]) -> dict[str, str]:
    return {p.relative_to(output).as_posix(): file_sha256(p) for p in sorted(files)}


def _reusable_map(output: Path, inputs: str) -> dict | None:
    """``map.json``'s record when it was built from ``inputs`` and every file it lists is
    unchanged (sha256); None (with the reason at INFO) otherwise."""
    try:
        record = json.loads((output / "map.json").read_text())
    except (OSError, ValueError):
        return None
    from ..localization import map_record_problem

    problem = map_record_problem(record)
    if problem:  # a damaged or hand-edited map.json is rebuilt, never reused
        logger.warning("Map in %s: map.json is damaged (%s); rebuilding the map.", output, problem)
        return None
    if record.get("inputs") != inputs:
        logger.info("Map in %s: built from other inputs or by older code; rebuilding it.", output)
        return None
    outputs, exports = record.get("outputs"), record.get("exports")
    if not (isinstance(outputs, dict) and outputs and isinstance(exports, dict)) or any(
        not isinstance(rel, str) or Path(rel).is_absolute() or ".." in Path(rel).parts
        for rel in (*outputs, *exports.values())
    ):
        return None
    if record.get("lines") is None and any((output / n).exists() for n in _LINE_FILES):
        return None  # a points-only map with line files beside it (a fresh build deletes them)
    for rel, sha in outputs.items():
        p = output / rel
        if not p.is_file() or file_sha256(p) != sha:
            logger.info(
                "Map in %s: %s is missing or changed since it was written; rebuilding the map.", output, rel
            )
            return None
    return record


def write_map_identity(
    output: Path,
    rec,
    features: str | Path | FeatureFile,
    lines_identity: dict | None,
    inputs: str | None = None,
    outputs: dict[str, Path] | None = None,
    unmatched: list[str] | None = None,
    reproj_limit: float | None = None,
) -> Path:
    """``map.json``: which features (digests), model and lines make this map; with
    ``inputs``, also the digest of what built it and the sha256 of the files written (the
    model, database, lines and exports), so an unchanged rerun can reuse them."""
    fid, feats = _feature_digests(rec, features)
    record = {
        "plloc_map": 1,
        "features_identity": fid,
        "features": dict(sorted(feats.items())),
        "model": model_digest(rec),
        "lines": None if lines_identity is None else digest(lines_identity),
    }
    if inputs is not None:
        files = sorted((output / "model").iterdir()) + [output / "database.db"]
        files += [Path(p) for p in (outputs or {}).values()]
        record["inputs"] = inputs
        record["outputs"] = _output_digests(output, files)
        record["exports"] = {k: Path(p).relative_to(output).as_posix() for k, p in (outputs or {}).items()}
        record["unmatched"] = list(unmatched or [])
        record["reproj_limit"] = reproj_limit
    tmp = output / "map.json.tmp"
    tmp.write_text(json.dumps(record, indent=1, sort_keys=True))
    os.replace(tmp, output / "map.json")
    return output / "map.json"


def triangulate_scene(
    images: str | Path,
    reference: str | Path,
    output: str | Path,
    model: Extractor | None = None,
    config: TriangulationConfig | None = None,
    match_config: match.MatchConfig | None = None,
    lift_config: LiftConfig | None = None,
    depth=None,
    overwrite: bool = False,
    image_names: list[str] | None = None,
    features: str | Path | None = None,
    matches: str | Path | None = None,
    depth_identity: str | None = None,
    cache: bool | str | Path = True,
    **options,
) -> TriangulationResult:
    """Triangulate the points of ``images`` with the cameras and poses of ``reference``.

    Args:
        images: folder the reference model's image names are relative to.
        reference: COLMAP model folder (text or binary), poses ``cam_from_world``.
        output: working folder (caches, ``model/``, lines, exports, ``map.json``).
        model: extractor (default: the embedded model, 2048 keypoints).
        config: ``TriangulationConfig`` (or its fields as keyword ``options``). With
            ``adaptive_limit`` (default) COLMAP triangulates twice when the first pass says
            the poses allow it: again with its observation filter lowered to 3x the median
            point error, not below 2 px at the network's resolution (tracks are still
            completed and merged at ``max_reproj_error``; the filter used is
            ``result.reproj_limit``; README, *Known-pose mapping*). Pose-guided
            matching (``guided``) gives more 3D points (fountain-P11: 1.2x) but also more
            wrong 2-view points (synthetic scene, with COLMAP's fixed 4 px: accuracy@2cm
            96.9 % -> 89.2 %; README,
            *Benchmarks*), so it is off by default.
        match_config, lift_config: matcher and line-lifting options.
        depth: optional ``name -> H x W depth (m) or None`` of depth maps registered to
            the images: points are moved onto the measured depth before line lifting
            (``plloc.mapping.depth.correct_points_with_depth``).
        depth_identity: a digest of the depth maps' content; without it, a map built with
            ``depth`` is never reused (its inputs cannot be identified).
        overwrite: recompute the cached features and matches, and the map.
        image_names: map only these images of the reference model.
        features, matches: use these stage files (e.g. converted from hloc with
            ``plloc convert --from hloc``) instead of extracting and matching; with
            ``matches``, the pairs are the ones it holds.
        cache: the feature cache shared by output folders (``plloc.cache``; a folder, or
            False: off). An image extracted before with the same weights and options is
            not extracted again; the stage log says how many were.
    """
    conf = config or TriangulationConfig.from_dict(options)
    if config is not None and options:
        conf = replace(config, **options)
    images, output = Path(images), Path(output)
    output.mkdir(parents=True, exist_ok=True)
    rec = read_reference(reference)
    if image_names is not None:
        rec = subset_model(rec, image_names, reference)
    names = check_image_names(rec, images)
    if features is None:
        model = model or load_model(max_keypoints=2048)
        feats = run_extraction(model, images, output / "features.h5", names, overwrite, cache)
    else:
        feats = Path(features)
    with FeatureFile(feats) as ff:  # opened once, read by every step below
        unreadable = sorted(set(names) - set(ff.entries))
        ff.verify(names)  # the map is reused by the recorded digests: the data must match them
        if features is not None:  # given by the caller: made from these images?
            extract.check_features_match_images(ff.entries, images, names, feats)
        if unreadable:
            raise ValueError(
                f"{len(unreadable)} image(s) of the model could not be read: {unreadable[:5]}. "
                "Fix or remove them (see the warnings above)."
            )
        by_name = {im.name: im for im in rec.images.values()}
        if matches is None:
            poses = {im.name: pose_matrix(im) for im in rec.images.values()}
            pairs = pose_pairs(poses, num_neighbors=conf.num_neighbors, max_angle=conf.max_angle)
            match_config = match_config or match.MatchConfig()
            if conf.guided and match_config.epipolar_threshold is None:
                match_config = replace(match_config, epipolar_threshold=conf.max_error)
            with stage("map matching", len(pairs)):
                matches = match.run(
                    feats,
                    pairs,
                    output / "matches.h5",
                    match_config,
                    overwrite=overwrite,
                    fundamentals=lambda a, b: fundamental_from_poses(rec, by_name[a], by_name[b]),
                )
        else:
            from ..io import match_entries

            matches = Path(matches)
            with MatchFile(matches) as mf:
                pairs = sorted(p for p in match_entries(mf.h5) if p[0] in by_name and p[1] in by_name)
            if not pairs:
                raise ValueError(f"{matches} holds no pair of the reference model's images.")
        write_pairs(output / "pairs.txt", pairs)
        t = time.perf_counter()
        pair_matches = read_pair_matches(by_name, ff, matches, pairs)  # validated before any write
        lift = (lift_config or LiftConfig()) if conf.lines else None
        inputs = None
        if depth is None or depth_identity is not None:
            inputs = map_inputs(rec, images, ff, pair_matches, conf, lift, depth_identity)
            record = None if overwrite else _reusable_map(output, inputs)
            if record is not None:
                logger.info(
                    "Map in %s: built from the same inputs; reusing it (--overwrite rebuilds it).", output
                )
                return _load_result(output, record, ff, matches, pairs)
        (output / "map.json").unlink(missing_ok=True)  # the map is inconsistent until rewritten
        db_path = output / "database.db"
        db = create_database(db_path, rec)
        try:
            unmatched = verify_and_write(rec, db, ff, pair_matches, conf.max_error)
        finally:
            db.close()
        record_stage("verify + database", time.perf_counter() - t, len(pairs))
        if unmatched:
            logger.warning("%d image(s) have no verified matches: %s", len(unmatched), unmatched[:5])
        tmp = output / "model.partial"
        shutil.rmtree(tmp, ignore_errors=True)
        with stage("COLMAP triangulation", len(names)):
            scale = network_scale(ff, names) if conf.adaptive_limit else None
            tri, limit = triangulate_adaptive(
                rec, db_path, images, tmp, conf.max_reproj_error, conf.min_angle, scale
            )
            logger.info("Reprojection limit %.2f px (--max-reproj-error %.2f)", limit, conf.max_reproj_error)
        if depth is not None:
            stats = correct_points_with_depth(tri, depth)
            logger.info("Depth correction: %s", stats)
            tri.write(str(tmp))  # pycolmap wrote the binary model before the correction
        tri.write_text(str(tmp))
        final = output / "model"
        shutil.rmtree(final, ignore_errors=True)
        tmp.rename(final)
        result = TriangulationResult(tri, final, feats, matches, pairs, unmatched, reproj_limit=limit)
        lines_identity = None
        for stale in _LINE_FILES:
            (output / stale).unlink(missing_ok=True)
        tracks, views, vnames = [], [], []
        if lift is not None:
            with stage("line lifting", len(names)):
                tracks, views, vnames = lift_scene_lines(tri, ff, pair_matches, lift)
            result.line_tracks, result.line_errors = tracks, track_errors(views, tracks)
            lines_identity = {"stage": "lines", "model": model_digest(tri), "lift": asdict(lift)}
        with stage("export", len(names)):
            result.outputs = export_map(
                tri, tracks, views, vnames, output, lines_identity, images if conf.lines else None
            )
            result.line_report = read_line_report(result.outputs)
        result.outputs["map"] = write_map_identity(
            output, tri, ff, lines_identity, inputs, result.outputs, unmatched, limit
        )
        return result


def _load_result(output: Path, record: dict, ff: FeatureFile, matches: Path, pairs) -> TriangulationResult:
    """The result of an earlier run whose inputs and files are unchanged (``_reusable_map``)."""
    from ..runtime import import_pycolmap

    pycolmap = import_pycolmap()

    from .export import read_tracks

    tri = pycolmap.Reconstruction(str(output / "model"))
    result = TriangulationResult(
        tri,
        output / "model",
        ff.path,
        matches,
        pairs,
        list(record.get("unmatched", [])),
        reproj_limit=record.get("reproj_limit"),
    )
    if result.unmatched:
        logger.warning(
            "%d image(s) have no verified matches: %s", len(result.unmatched), result.unmatched[:5]
        )
    if record.get("lines") is not None:
        tracks, tnames, _ = read_tracks(output / "lines.h5")
        lines = {n: ff.read(n).lines for n in tnames}
        views, names = views_from_reconstruction(tri, lines)
        if names != tnames:  # the files were checked by content, so only a plloc bug gets here
            raise ValueError(f"{output}/lines.h5 does not index the model's images; rerun with --overwrite.")
        result.line_tracks, result.line_errors = tracks, track_errors(views, tracks)
    result.outputs = {k: output / rel for k, rel in record.get("exports", {}).items()}
    result.outputs["map"] = output / "map.json"
    result.line_report = read_line_report(result.outputs)
    return result


def read_line_report(outputs: dict) -> dict:
    """The map's line_report.json ({} when it has none)."""
    path = outputs.get("line_report")
    if path is None:
        return {}
    try:
        return json.loads(Path(path).read_text())
    except (OSError, ValueError):
        return {}
