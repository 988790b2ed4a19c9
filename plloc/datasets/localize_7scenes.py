"""7-Scenes pipeline: reference map from the training split's GT poses, test queries.

``build_map`` writes a COLMAP reference model of the training frames (GT poses, one
camera) and runs known-pose triangulation + line lifting on it; ``run`` localizes the
test frames and evaluates (points-only and points+lines side by side).
"""

from __future__ import annotations

import logging
from dataclasses import asdict
from pathlib import Path

from ..extractor import Extractor
from ..io import digest, file_sha256
from ..journal import QueryJournal, localize_journaled, pose_code_identity
from ..localization import LocalizationConfig, LocalizationMap, evaluate, write_results
from ..mapping.colmap import pose_matrix, subset_model
from ..mapping.depth import read_depth_png
from ..mapping.triangulation import triangulate_scene
from ..pose import camera_dict
from ..runtime import record_stage, stage, stage_log
from .sevenscenes import published_split, read_camera, read_split, reference_model, scene_dir

logger = logging.getLogger(__name__)


def build_map(
    root: str | Path,
    scene: str,
    output: str | Path,
    model: Extractor,
    every: int = 1,
    depth_dir: str | Path | None = None,
    overwrite: bool = False,
    reference: str | Path | None = None,
    adaptive_limit: bool = True,
) -> Path:
    """Reference model of the training frames and its point + line map.

    depth_dir: folder of depth maps registered to the colour images, laid out like the
    scene (``seq-XX/frame-XXXXXX.depth.png``, 16-bit millimetres; the scene folder itself
    for plloc's synthetic scenes): map points are depth-corrected (``mapping.depth``).
    adaptive_limit: ``TriangulationConfig.adaptive_limit`` of the map's triangulation.
    """
    d = scene_dir(root, scene)
    output = Path(output)
    ref = output / "reference"
    if reference is not None:  # the published SfM pseudo ground truth (hloc's layout)
        rec, train_names, _ = published_split(reference)
        sub = subset_model(rec, train_names[::every], reference)
        names = sorted(im.name for im in sub.images.values())
        ref.mkdir(parents=True, exist_ok=True)
        sub.write_text(str(ref))
    else:
        train = read_split(root, scene, "Train")
        train = {n: p for k, (n, p) in enumerate(sorted(train.items())) if k % every == 0}
        names = sorted(train)
        with stage("reference model", len(train)):
            reference_model(train, read_camera(d), ref)
    depth = depth_identity = None
    if depth_dir is not None:
        depth_dir = Path(depth_dir)
        if not depth_dir.is_dir():
            raise FileNotFoundError(f"Depth folder {depth_dir} does not exist.")

        def depth_path(name: str) -> Path:
            return depth_dir / name.replace(".color.png", ".depth.png")

        def depth(name: str):
            return read_depth_png(depth_path(name))

        depth_identity = digest(
            {n: file_sha256(depth_path(n)) if depth_path(n).is_file() else None for n in names}
        )
    triangulate_scene(
        d,
        ref,
        output / "map",
        model=model,
        depth=depth,
        overwrite=overwrite,
        depth_identity=depth_identity,
        adaptive_limit=adaptive_limit,
    )
    return output / "map"


def run(
    root,
    scene,
    output,
    model: Extractor,
    lines: bool = True,
    every: int = 1,
    query_every: int = 1,
    depth_dir: str | Path | None = None,
    config: LocalizationConfig | None = None,
    overwrite: bool = False,
    reference: str | Path | None = None,
    retrieval: dict[str, list[str]] | None = None,
    adaptive_limit: bool = True,
) -> dict:
    """Map, localize, evaluate; writes ``poses_points.txt`` / ``poses_points_lines.txt``.
    Each query is extracted once and localized points-only and with lines.

    reference: hloc's ``7scenes_sfm_triangulated/<scene>/triangulated`` (the published
    protocol: map poses and ground truth from that SfM model, test frames from its
    ``list_test.txt``); default: the dataset's KinectFusion poses and splits.
    retrieval: query -> database images (e.g. hloc's DenseVLAD top-10 pairs); default:
    plloc's VLAD.
    adaptive_limit: the map triangulation's adaptive observation filter (``build_map``).
    """
    d = scene_dir(root, scene)
    output = Path(output)
    conf = config or LocalizationConfig()
    output.mkdir(parents=True, exist_ok=True)
    stage_log(clear=True, file=output / "timings.json")  # rewritten after each stage
    map_dir = build_map(root, scene, output, model, every, depth_dir, overwrite, reference, adaptive_limit)
    with stage("map load + VLAD"):
        lmap = LocalizationMap.load(map_dir)
    if reference is not None:
        rec, _, test_names = published_split(reference)
        by_name = {im.name: im for im in rec.images.values()}
        test = {n: pose_matrix(by_name[n]) for n in test_names[::query_every]}
        cams = {n: camera_dict(rec.cameras[by_name[n].camera_id]) for n in test}
    else:
        test = read_split(root, scene, "Test")
        test = {n: p for k, (n, p) in enumerate(sorted(test.items())) if k % query_every == 0}
        cams = dict.fromkeys(test, read_camera(d))
    if retrieval is not None:
        missing = sorted(set(test) - set(retrieval))
        if missing:
            raise ValueError(f"{len(missing)} test frame(s) have no retrieved images: {missing[:3]}.")
    queries = {n: d / n for n in test}
    variants = {"points": False, **({"points+lines": True} if lines else {})}
    journal = QueryJournal(
        output / "queries.jsonl",
        {
            "map": file_sha256(map_dir / "map.json"),
            "model": model.describe(),
            "config": asdict(conf),
            "code": pose_code_identity(),
        },  # fmt: skip
        overwrite=overwrite,
    )
    clock: dict[str, float] = {}
    res, localized = localize_journaled(journal, model, lmap, queries, cams, variants, retrieval, conf, clock)
    for key, label in (("extract", "query features"), ("match", "query matching"), ("pose", "query poses")):
        record_stage(label, clock[key], localized)
    table = {}
    for label in variants:
        write_results(output / f"poses_{label.replace('+', '_')}.txt", res[label])
        table[label] = evaluate(res[label], test)
    return table
