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
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np
from tqdm import tqdm

from .. import extract, match
from ..config import check_choice, check_range, check_types, config_from_dict, option
from ..extractor import Extractor, load_model
from ..io import FeatureFile
from ..pairs import exhaustive_pairs, retrieval_pairs, write_pairs
from ..runtime import import_pycolmap, stage
from .colmap import model_digest, quiet_colmap
from .export import export_map
from .lines3d import LiftConfig, track_errors
from .triangulation import (
    TriangulationResult,
    lift_scene_lines,
    read_line_report,
    read_pair_matches,
    run_extraction,
    write_map_identity,
)

pycolmap = import_pycolmap()

CAMERA_MODES = ("auto", "single", "per_folder", "per_image")
# SfM recovers a model up to scale: its top view's scale bar is in model units, never metres
UNKNOWN_SCALE = "model units: scale unknown"


def auto_pairs_exhaustive(num_images: int, num_matched: int) -> bool:
    """``pairs="auto"``: exhaustive while it means at most ``num_matched`` pairs per image
    (up to 2 x num_matched + 1 images), retrieval above."""
    return num_images - 1 <= 2 * num_matched


@dataclass(frozen=True)
class ReconstructionConfig:
    """Options of unknown-pose SfM (``plloc reconstruct``)."""

    mapper: str = option("incremental", "COLMAP mapper", choices=("incremental", "global"))
    camera_mode: str = option("per_folder", "which images share a camera", choices=CAMERA_MODES)
    camera_model: str = option("SIMPLE_RADIAL", "COLMAP camera model of the new cameras")
    camera_params: tuple[float, ...] | None = option(
        None, "known intrinsics (COLMAP pixels), kept fixed", cli=False
    )
    lines: bool = option(True, "lift 3D lines (--no-lines: points only)")
    pairs: str = option(
        "auto",
        "which image pairs are matched: exhaustive, retrieval (VLAD top --num-matched), or auto "
        "(exhaustive while it means at most --num-matched pairs per image: up to 2 x num_matched + 1 images)",
        choices=("auto", "exhaustive", "retrieval"),
    )
    num_matched: int = option(20, "with retrieval: images matched with each image")
    seed: int = option(0, "seed of COLMAP's RANSAC and mapper: the same inputs give the same model")
    attempts: int = option(
        3,
        "incremental mapper runs (seeds seed, seed+1, ...; the global mapper runs once); the model "
        "with the most registered images, then the lowest mean reprojection error, is kept (a scene "
        "seen mostly as one plane can put a single run in a mirrored local minimum)",
    )

    def __post_init__(self):
        check_types(self)
        check_choice(self.mapper, ("incremental", "global"), "mapper")
        check_range(self.attempts, "attempts", 1, 1000)
        if not 0 <= self.seed <= 2**31 - self.attempts:  # the last run's seed is a C int for COLMAP
            raise ValueError(
                f"seed must be >= 0 and <= {2**31 - self.attempts} (2**31 - 1 - (attempts - 1)), "
                f"got {self.seed}."
            )
        check_choice(self.pairs, ("auto", "exhaustive", "retrieval"), "pairs")
        check_range(self.num_matched, "num_matched", 1)
        check_choice(self.camera_mode, CAMERA_MODES, "camera_mode")
        if not hasattr(pycolmap.CameraModelId, self.camera_model) or self.camera_model == "INVALID":
            valid = [m for m in pycolmap.CameraModelId.__members__ if m != "INVALID"]
            raise ValueError(f"Unknown camera model {self.camera_model!r}; valid models: {valid}.")
        if self.camera_params is not None:
            try:
                params = tuple(float(p) for p in self.camera_params)
            except (TypeError, ValueError):
                raise ValueError(
                    f"camera_params must be a sequence of numbers (COLMAP pixels, e.g. PINHOLE "
                    f"[fx, fy, cx, cy]), got {self.camera_params!r}."
                ) from None
            object.__setattr__(self, "camera_params", params)
            cam = pycolmap.Camera.create_from_model_name(1, self.camera_model, 1.0, 100, 100)
            if len(self.camera_params) != len(cam.params):
                raise ValueError(
                    f"{self.camera_model} takes {len(cam.params)} parameters ({cam.params_info}), "
                    f"got {len(self.camera_params)}."
                )
            params = np.asarray(self.camera_params)
            focal = params[list(cam.focal_length_idxs())]
            if not np.isfinite(params).all() or (focal <= 0).any():
                raise ValueError(
                    f"camera_params must be finite with focal length(s) > 0 ({cam.params_info}), "
                    f"got {list(self.camera_params)}."
                )

    @classmethod
    def from_dict(cls, options: dict) -> ReconstructionConfig:
        return config_from_dict(cls, options, "reconstruction")


logger = logging.getLogger(__name__)


def _database(
    db_path: Path, images: Path, names: list[str], features: Path, pair_matches, camera_mode, reader
):
    db_path.unlink(missing_ok=True)
    pycolmap.Database.open(str(db_path)).close()  # creates the tables
    pycolmap.import_images(str(db_path), str(images), camera_mode, names, reader)
    db = pycolmap.Database.open(str(db_path))
    try:
        ids = {im.name: im.image_id for im in db.read_all_images()}
        with FeatureFile(features) as ff:
            for n in names:
                db.write_keypoints(ids[n], ff.read(n).keypoints.astype(np.float32))
        for (a, b), m in pair_matches.items():
            if len(m.point_matches):
                db.write_matches(ids[a], ids[b], m.point_matches.astype(np.uint32))
    finally:
        db.close()


def _largest(recs: dict) -> pycolmap.Reconstruction | None:
    return max(recs.values(), key=lambda r: r.num_reg_images()) if recs else None


def _incremental(
    db_path: Path, images: Path, sfm: Path, conf: ReconstructionConfig, num_images: int | None = None
):
    """``conf.attempts`` incremental mapper runs with consecutive seeds; the largest model of
    each, and of those the one with the most registered images, then the lowest mean
    reprojection error. On a scene seen mostly as one plane (most pairs verified as
    planar) a run can end in a mirrored local minimum that registers every image: on the
    synthetic test scene 4 of 24 seeds did, at 0.69-0.72 px mean error against 0.27-0.28 px,
    camera centres up to 0.50 m off after a similarity alignment against 0.005 m: the worse
    fit is what tells it apart."""
    runs = []  # (seed, registered images, mean reprojection error, model)
    for k in range(conf.attempts):
        opts = pycolmap.IncrementalPipelineOptions()
        opts.random_seed = conf.seed + k
        if conf.camera_params is not None:  # known intrinsics stay fixed
            opts.ba_refine_focal_length = False
            opts.ba_refine_extra_params = False
        out = sfm / str(k)
        out.mkdir()
        run = f" (run {k + 1} of {conf.attempts}, seed {opts.random_seed})" if conf.attempts > 1 else ""
        # COLMAP calls these when it starts a model and each time it registers (or tries) an
        # image: a live count of its steps, not a fraction (a step can fail and be retried)
        with tqdm(desc=f"COLMAP mapping{run}: registration steps", unit="step") as bar:

            def first_pair(bar=bar):
                bar.update(1)

            def next_image(bar=bar):
                bar.update(1)

            recs = pycolmap.incremental_mapping(
                str(db_path),
                str(images),
                str(out),
                options=opts,
                initial_image_pair_callback=first_pair,
                next_image_callback=next_image,
            )
        rec = _largest(recs)
        if rec is not None:
            runs.append((opts.random_seed, rec.num_reg_images(), rec.compute_mean_reprojection_error(), rec))
            logger.info(
                "COLMAP mapping%s: %d of %s images registered, %.2f px mean reprojection error",
                run,
                runs[-1][1],
                num_images if num_images is not None else "?",
                runs[-1][2],
            )
    if not runs:
        return None
    # most images, then lowest error, then the first seed
    best_seed, best_n, best_err, best = min(runs, key=lambda r: (-r[1], r[2], r[0]))
    if len(runs) > 1:
        errors = ", ".join(f"{n} images / {err:.2f} px" for _, n, err, _ in runs)
        logger.info("%d mapper runs (seeds %d+): %s; kept seed %d", len(runs), conf.seed, errors, best_seed)
        if max(r[2] for r in runs) > 1.5 * best_err or any(r[1] != best_n for r in runs):
            logger.warning(
                "The mapper runs disagree (%s); kept the one with the most images, then the lowest error. "
                "More --attempts make the choice safer.",
                errors,
            )
    return best


def reconstruct(
    images: str | Path,
    output: str | Path,
    model: Extractor | None = None,
    config: ReconstructionConfig | None = None,
    lift_config: LiftConfig | None = None,
    overwrite: bool = False,
    cache: bool | str | Path = True,
    **options,
) -> TriangulationResult:
    """Recover poses and structure of a folder of images.

    Args:
        config: ``ReconstructionConfig`` (or its fields as keyword ``options``): mapper
            "incremental" (pycolmap.incremental_mapping) or "global"
            (pycolmap.global_mapping, for large collections); camera_mode "auto",
            "single", "per_folder" or "per_image"; camera_model and, when known,
            camera_params (COLMAP pixels, e.g. PINHOLE [fx, fy, cx, cy]), kept fixed.
        overwrite: recompute the cached features and matches.
        cache: the feature cache shared by output folders (``plloc.cache``; a folder, or
            False: off).

    Each stage is timed into the stage log (``plloc.runtime.stage_log``); COLMAP's mapping
    shows a progress bar of the registered images.
    """
    conf = config or ReconstructionConfig.from_dict(options)
    images, output = Path(images), Path(output)
    output.mkdir(parents=True, exist_ok=True)
    names = extract.list_image_files(images)
    if len(names) < 2:
        raise ValueError(f"Need at least two images in {images} to reconstruct, found {len(names)}.")
    model = model or load_model(max_keypoints=2048)
    feats = run_extraction(model, images, output / "features.h5", names, overwrite, cache)
    with FeatureFile(feats) as ff:
        readable = [n for n in names if n in ff.entries]  # unreadable images were skipped with a warning
    if len(readable) < 2:
        raise ValueError(
            f"Only {len(readable)} of the {len(names)} images in {images} could be read; "
            "reconstruction needs at least two (fix or remove the unreadable files)."
        )
    names = readable
    if conf.camera_mode in ("single", "per_folder"):  # one camera for images of different sizes
        with FeatureFile(feats) as ff:
            sizes = {n: tuple(int(v) for v in ff.read(n).image_size) for n in names}
        groups: dict[str, dict] = {}
        for n in names:
            key = "" if conf.camera_mode == "single" else str(Path(n).parent)
            groups.setdefault(key, {}).setdefault(sizes[n], n)
        mixed = next((g for g in groups.values() if len(g) > 1), None)
        if mixed is not None:
            shown = ", ".join(f"{n} ({w} x {h})" for (w, h), n in list(mixed.items())[:3])
            raise ValueError(
                f"camera_mode {conf.camera_mode!r} gives images of different sizes one camera: {shown}. "
                "Use --camera-mode per_image (or auto), or put images of one camera in their own folder "
                "(per_folder)."
            )
    if conf.pairs == "exhaustive" or (
        conf.pairs == "auto" and auto_pairs_exhaustive(len(names), conf.num_matched)
    ):
        pairs = exhaustive_pairs(names)
    else:
        with FeatureFile(feats) as ff:
            pairs = retrieval_pairs({n: ff.read(n).descriptors for n in names}, conf.num_matched)
        logger.info(
            "%d retrieval pairs (%d per image) for %d images", len(pairs), conf.num_matched, len(names)
        )
    write_pairs(output / "pairs.txt", pairs)
    with stage("matching", len(pairs)):
        matches = match.run(feats, pairs, output / "matches.h5", overwrite=overwrite)
    (output / "map.json").unlink(missing_ok=True)
    db_path = output / "database.db"
    reader = pycolmap.ImageReaderOptions()
    reader.camera_model = conf.camera_model
    if conf.camera_params is not None:
        reader.camera_params = ",".join(str(float(p)) for p in conf.camera_params)
    mode = getattr(pycolmap.CameraMode, conf.camera_mode.upper())
    pair_matches = read_pair_matches(names, feats, matches, pairs)
    sfm = output / "sfm.partial"
    shutil.rmtree(sfm, ignore_errors=True)
    sfm.mkdir()
    verify = pycolmap.TwoViewGeometryOptions()
    verify.ransac.random_seed = conf.seed
    with quiet_colmap():
        with stage("database + verification", len(pairs)):
            _database(db_path, images, names, feats, pair_matches, mode, reader)
            logger.info("COLMAP geometric verification of %d pairs ...", len(pairs))
            pycolmap.verify_matches(str(db_path), str(output / "pairs.txt"), options=verify)
        with stage("COLMAP mapping", len(names)):
            if conf.mapper == "global":
                gopts = pycolmap.GlobalPipelineOptions()
                gopts.random_seed = conf.seed
                logger.info("COLMAP global mapping of %d images (no progress until it ends) ...", len(names))
                rec = _largest(pycolmap.global_mapping(str(db_path), str(images), str(sfm), options=gopts))
            else:
                rec = _incremental(db_path, images, sfm, conf, len(names))
    if rec is None:
        raise RuntimeError(
            f"COLMAP registered no model from {len(names)} images: too few verified matches, or no "
            "image pair it could start from. Try more keypoints (--max-keypoints), images with more "
            "overlap, known intrinsics (--camera-params) or a simpler camera (--camera-model PINHOLE "
            "--camera-mode single: a scene seen mostly as planes cannot calibrate a radial camera)."
        )
    unreg = sorted(set(names) - {im.name for im in rec.images.values() if im.has_pose})
    if unreg:
        logger.warning("%d image(s) were not registered: %s", len(unreg), unreg[:5])
    final = output / "model"
    shutil.rmtree(final, ignore_errors=True)
    final.mkdir()
    rec.write(str(final))
    rec.write_text(str(final))
    shutil.rmtree(sfm, ignore_errors=True)
    result = TriangulationResult(
        rec, final, feats, matches, pairs, unreg, unmatched_key="images_not_registered"
    )
    for stale in ("lines.h5", "lines.obj", "lines.ply", "lines_in_view.png", "line_report.json"):
        (output / stale).unlink(missing_ok=True)
    lines_identity = None
    if conf.lines:
        lift = lift_config or LiftConfig()
        reg = {im.name for im in rec.images.values() if im.has_pose}
        pm = {k: v for k, v in pair_matches.items() if k[0] in reg and k[1] in reg}
        with stage("line lifting", len(reg)):
            tracks, views, vnames = lift_scene_lines(rec, feats, pm, lift)
        result.line_tracks, result.line_errors = tracks, track_errors(views, tracks)
        lines_identity = {"stage": "lines", "model": model_digest(rec), "lift": asdict(lift)}
        with stage("export", len(reg)):
            result.outputs = export_map(
                rec, tracks, views, vnames, output, lines_identity, images, units=UNKNOWN_SCALE
            )
        result.line_report = read_line_report(result.outputs)
    else:
        with stage("export", rec.num_reg_images()):
            result.outputs = export_map(rec, [], [], [], output, None, units=UNKNOWN_SCALE)
    result.outputs["map"] = write_map_identity(output, rec, feats, lines_identity)
    return result
