"""Structure-from-motion with unknown poses: plloc features -> COLMAP -> 3D points + lines.

``reconstruct(images, output)`` is the library call behind ``plloc reconstruct``:
extract, exhaustive pairs, match, import into a COLMAP database (intrinsics guessed from
EXIF or 1.2 x the image size, one camera per folder by default), COLMAP's geometric
verification, ``pycolmap.incremental_mapping`` (or ``global_mapping``), then the same 3D
line lifting as the known-pose pipeline on the largest recovered model. Cached in
``output`` like ``triangulation``; the model goes to ``output/model``.
"""

from __future__ import annotations

import logging
import shutil
from pathlib import Path

import h5py
import numpy as np
import pycolmap

from .. import extract, match
from ..extractor import Extractor, load_model
from ..io import read_features_from, read_matches
from ..pairs import exhaustive_pairs, write_pairs
from .lines3d import track_errors
from .triangulation import TriangulationResult, export_map, lift_scene_lines

logger = logging.getLogger(__name__)


def _database(
    db_path: Path, images: Path, names: list[str], features: Path, matches: Path, pairs, camera_mode, reader
):
    db_path.unlink(missing_ok=True)
    pycolmap.Database.open(str(db_path)).close()  # creates the tables
    pycolmap.import_images(str(db_path), str(images), camera_mode, names, reader)
    db = pycolmap.Database.open(str(db_path))
    try:
        ids = {im.name: im.image_id for im in db.read_all_images()}
        with h5py.File(features, "r") as fh:
            for n in names:
                db.write_keypoints(ids[n], read_features_from(fh, n).keypoints.astype(np.float32))
        for a, b in pairs:
            m = read_matches(matches, a, b)["point_matches"]
            if len(m):
                db.write_matches(ids[a], ids[b], m.astype(np.uint32))
    finally:
        db.close()


def reconstruct(
    images: str | Path,
    output: str | Path,
    model: Extractor | None = None,
    mapper: str = "incremental",
    camera_mode: str = "per_folder",
    camera_model: str = "SIMPLE_RADIAL",
    camera_params: list[float] | None = None,
    lines: bool = True,
) -> TriangulationResult:
    """Recover poses and structure of a folder of images.

    Args:
        mapper: "incremental" (pycolmap.incremental_mapping) or "global"
            (pycolmap.global_mapping, for large collections).
        camera_mode: "auto", "single", "per_folder" or "per_image" (COLMAP's modes).
        camera_model, camera_params: COLMAP camera model and, when known, its parameters
            (COLMAP pixels, e.g. PINHOLE [fx, fy, cx, cy]); refined by bundle adjustment.
    """
    images, output = Path(images), Path(output)
    output.mkdir(parents=True, exist_ok=True)
    names = extract.list_image_files(images)
    if len(names) < 2:
        raise ValueError(f"Need at least two images in {images} to reconstruct, found {len(names)}.")
    modes = {"auto": "AUTO", "single": "SINGLE", "per_folder": "PER_FOLDER", "per_image": "PER_IMAGE"}
    if camera_mode not in modes or mapper not in ("incremental", "global"):
        raise ValueError("camera_mode: auto|single|per_folder|per_image; mapper: incremental|global.")
    model = model or load_model(max_keypoints=2048)
    feats = extract.run(model, images, output / "features.h5", names=names)
    pairs = exhaustive_pairs(names)
    write_pairs(output / "pairs.txt", pairs)
    matches = match.run(feats, pairs, output / "matches.h5")
    db_path = output / "database.db"
    reader = pycolmap.ImageReaderOptions()
    reader.camera_model = camera_model
    if camera_params is not None:
        reader.camera_params = ",".join(str(float(p)) for p in camera_params)
    mode = getattr(pycolmap.CameraMode, modes[camera_mode])
    _database(db_path, images, names, feats, matches, pairs, mode, reader)
    pycolmap.verify_matches(str(db_path), str(output / "pairs.txt"))
    sfm = output / "sfm.partial"
    shutil.rmtree(sfm, ignore_errors=True)
    sfm.mkdir()
    if mapper == "global":
        recs = pycolmap.global_mapping(str(db_path), str(images), str(sfm))
    else:
        opts = pycolmap.IncrementalPipelineOptions()
        if camera_params is not None:  # known intrinsics stay fixed
            opts.ba_refine_focal_length = False
            opts.ba_refine_extra_params = False
        recs = pycolmap.incremental_mapping(str(db_path), str(images), str(sfm), options=opts)
    if not recs:
        raise RuntimeError(
            f"COLMAP registered no model from {len(names)} images: too few verified matches. "
            "Try more keypoints (--max-keypoints) or images with more overlap."
        )
    rec = max(recs.values(), key=lambda r: r.num_reg_images())
    unreg = sorted(set(names) - {im.name for im in rec.images.values() if im.has_pose})
    if unreg:
        logger.warning("%d image(s) were not registered: %s", len(unreg), unreg[:5])
    final = output / "model"
    shutil.rmtree(final, ignore_errors=True)
    final.mkdir()
    rec.write(str(final))
    rec.write_text(str(final))
    shutil.rmtree(sfm, ignore_errors=True)
    result = TriangulationResult(rec, final, feats, matches, pairs, unreg)
    if lines:
        tracks, views, vnames = lift_scene_lines(rec, feats, matches, pairs)
        result.line_tracks, result.line_errors = tracks, track_errors(views, tracks)
        result.outputs = export_map(rec, tracks, views, vnames, output)
    return result
