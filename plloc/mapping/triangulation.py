"""Point triangulation with known poses: extract -> pairs -> match -> COLMAP -> 3D points.

``triangulate(images, reference, output)`` is the library call behind
``plloc triangulate``. Everything it computes is cached in ``output`` (features.h5,
pairs.txt, matches.h5, database.db) so a rerun resumes; the model goes to
``output/model`` (COLMAP binary + text).
"""

from __future__ import annotations

import logging
import shutil
from dataclasses import dataclass, field, replace
from pathlib import Path

import h5py
import numpy as np
from tqdm import tqdm

from .. import extract, match
from ..extractor import Extractor, load_model
from ..geometry import sampson_error
from ..io import read_features_from, read_matches
from ..pairs import pose_pairs, write_pairs
from .colmap import (
    check_image_names,
    create_database,
    fundamental_from_poses,
    pose_matrix,
    read_reference,
    triangulate,
    write_two_view,
)
from .depth import correct_points_with_depth
from .export import top_view_png, write_obj, write_ply_lines, write_ply_points, write_tracks
from .lines3d import LiftConfig, lift_lines, track_errors, views_from_reconstruction

logger = logging.getLogger(__name__)


@dataclass
class TriangulationResult:
    reconstruction: object  # pycolmap.Reconstruction
    model_dir: Path
    features: Path
    matches: Path
    pairs: list[tuple[str, str]]
    unmatched: list[str]
    line_tracks: list = field(default_factory=list)
    line_errors: np.ndarray = field(default_factory=lambda: np.zeros(0))
    outputs: dict = field(default_factory=dict)

    def summary(self) -> dict:
        rec = self.reconstruction
        errs = [p.error for p in rec.points3D.values()]
        lens = [p.track.length() for p in rec.points3D.values()]
        return {
            "images": rec.num_images(),
            "points3D": rec.num_points3D(),
            "mean_track_length": float(np.mean(lens)) if lens else 0.0,
            "median_reprojection_error": float(np.median(errs)) if errs else float("nan"),
            "line_tracks": len(self.line_tracks),
            "line_tracks_3plus_views": sum(t.num_views >= 3 for t in self.line_tracks),
            "median_line_reprojection_error": float(np.median(self.line_errors))
            if len(self.line_errors)
            else float("nan"),
            "images_without_matches": len(self.unmatched),
        }


def lift_scene_lines(rec, features: Path, matches: Path, pairs, config: LiftConfig | None = None):
    """3D line tracks of a model from the cached features and line matches."""
    with h5py.File(features, "r") as fh:
        lines = {im.name: read_features_from(fh, im.name).lines for im in rec.images.values()}
    views, names = views_from_reconstruction(rec, lines)
    idx = {n: i for i, n in enumerate(names)}
    lm = {}
    for a, b in pairs:
        if a in idx and b in idx:
            lm[idx[a], idx[b]] = read_matches(matches, a, b)["line_matches"]
    obs = {}
    by_name = {im.name: im for im in rec.images.values()}
    for k, n in enumerate(names):
        pts = [(p.xy, rec.points3D[p.point3D_id].xyz) for p in by_name[n].points2D if p.has_point3D()]
        if pts:
            obs[k] = (np.array([a for a, _ in pts]), np.array([b for _, b in pts]))
    tracks = lift_lines(views, lm, config, point_obs=obs)
    return tracks, views, names


def export_map(rec, tracks, views, names, output: Path) -> dict:
    """lines.h5, lines.obj, lines.ply, points.ply and top_view.png in ``output``."""
    segs = np.array([t.segment for t in tracks]).reshape(-1, 2, 3)
    pts = np.array([p.xyz for p in rec.points3D.values()]).reshape(-1, 3)
    cols = np.array([p.color for p in rec.points3D.values()]).reshape(-1, 3)
    centers = np.array([v.center for v in views]).reshape(-1, 3)
    up = -np.mean([v.R[1] for v in views], axis=0) if views else None  # image y points down
    return {
        "lines_h5": write_tracks(output / "lines.h5", tracks, names),
        "lines_obj": write_obj(output / "lines.obj", segs),
        "lines_ply": write_ply_lines(output / "lines.ply", segs),
        "points_ply": write_ply_points(output / "points.ply", pts, cols),
        "top_view": top_view_png(output / "top_view.png", pts, segs, centers, up=up),
    }


def verify_and_write(
    rec,
    db,
    features: Path,
    matches: Path,
    pairs: list[tuple[str, str]],
    max_error: float = 4.0,
) -> list[str]:
    """Keep the point matches consistent with the known poses (Sampson error <= max_error
    px) and write matches + two-view geometries; returns the images left without any."""
    by_name = {im.name: im for im in rec.images.values()}
    with h5py.File(features, "r") as fh:
        kp = {n: read_features_from(fh, n).keypoints for n in by_name}
    for name, im in by_name.items():
        db.write_keypoints(im.image_id, kp[name].astype(np.float32))
    counts = dict.fromkeys(by_name, 0)
    for a, b in tqdm(pairs, desc="verify", unit="pair"):
        m = read_matches(matches, a, b)["point_matches"].astype(np.int64)
        if len(m) == 0:
            continue
        ia, ib = by_name[a], by_name[b]
        F = fundamental_from_poses(rec, ia, ib)
        ok = sampson_error(F, kp[a][m[:, 0]], kp[b][m[:, 1]]) <= max_error
        write_two_view(db, ia.image_id, ib.image_id, m, ok)
        counts[a] += int(ok.sum())
        counts[b] += int(ok.sum())
    return sorted(n for n, c in counts.items() if c == 0)


def triangulate_scene(
    images: str | Path,
    reference: str | Path,
    output: str | Path,
    model: Extractor | None = None,
    num_neighbors: int = 10,
    max_angle: float = 90.0,
    max_error: float = 4.0,
    max_reproj_error: float = 4.0,
    min_angle: float = 1.5,
    match_config: match.MatchConfig | None = None,
    lines: bool = True,
    lift_config: LiftConfig | None = None,
    guided: bool = False,
    depth=None,
) -> TriangulationResult:
    """Triangulate the points of ``images`` with the cameras and poses of ``reference``.

    Args:
        images: folder the reference model's image names are relative to.
        reference: COLMAP model folder (text or binary), poses ``cam_from_world``.
        output: working folder (caches and ``model/``).
        model: extractor (default: the embedded model, 2048 keypoints).
        num_neighbors, max_angle: pairs from the known poses (``plloc.pairs.pose_pairs``).
        max_error: Sampson error (px) of the pose-based verification.
        max_reproj_error, min_angle: COLMAP triangulation filters (px, degrees).
        lines: also lift 3D lines (``lines3d.lift_lines``) and export them.
        guided: pose-guided point matching: with the known poses, points are matched
            (mutual NN) only among candidates within ``max_error`` px Sampson distance
            (``MatchConfig.epipolar_threshold``). More 3D points (fountain-P11: 1.3x)
            but also more wrong 2-view points (synthetic scene: accuracy@2cm 96.9 % ->
            89.2 %; README, *Benchmarks*), so it is off by default. Lines stay unguided unless
            ``match_config.guided`` is set (fewer 3D line tracks, 3x slower there).
        depth: optional ``name -> H x W depth (m) or None`` of depth maps registered to
            the images: points are moved onto the measured depth before line lifting
            (``plloc.mapping.depth.correct_points_with_depth``).
    """
    images, output = Path(images), Path(output)
    output.mkdir(parents=True, exist_ok=True)
    rec = read_reference(reference)
    names = check_image_names(rec, images)
    model = model or load_model(max_keypoints=2048)
    feats = extract.run(model, images, output / "features.h5", names=names)
    poses = {im.name: pose_matrix(im) for im in rec.images.values()}
    pairs = pose_pairs(poses, num_neighbors=num_neighbors, max_angle=max_angle)
    write_pairs(output / "pairs.txt", pairs)
    match_config = match_config or match.MatchConfig()
    if guided and match_config.epipolar_threshold is None:
        match_config = replace(match_config, epipolar_threshold=max_error)
    by_name = {im.name: im for im in rec.images.values()}
    matches = match.run(
        feats,
        pairs,
        output / "matches.h5",
        match_config,
        fundamentals=lambda a, b: fundamental_from_poses(rec, by_name[a], by_name[b]),
    )
    db_path = output / "database.db"
    db = create_database(db_path, rec)
    try:
        unmatched = verify_and_write(rec, db, feats, matches, pairs, max_error)
    finally:
        db.close()
    if unmatched:
        logger.warning("%d image(s) have no verified matches: %s", len(unmatched), unmatched[:5])
    tmp = output / "model.partial"
    shutil.rmtree(tmp, ignore_errors=True)
    tri = triangulate(rec, db_path, images, tmp, max_reproj_error, min_angle)
    if depth is not None:
        stats = correct_points_with_depth(tri, depth)
        logger.info("Depth correction: %s", stats)
        tri.write(str(tmp))  # pycolmap wrote the binary model before the correction
    tri.write_text(str(tmp))
    final = output / "model"
    shutil.rmtree(final, ignore_errors=True)
    tmp.rename(final)
    result = TriangulationResult(tri, final, feats, matches, pairs, unmatched)
    if lines:
        tracks, views, vnames = lift_scene_lines(tri, feats, matches, pairs, lift_config)
        result.line_tracks, result.line_errors = tracks, track_errors(views, tracks)
        result.outputs = export_map(tri, tracks, views, vnames, output)
    return result
