"""7-Scenes pipeline: reference map from the training split's GT poses, test queries.

``build_map`` writes a COLMAP reference model of the training frames (GT poses, one
camera) and runs known-pose triangulation + line lifting on it; ``run`` localizes the
test frames and evaluates (points-only and points+lines side by side).
"""

from __future__ import annotations

from dataclasses import replace
from pathlib import Path

from tqdm import tqdm

from ..extractor import Extractor
from ..image import read_image
from ..localization import LocalizationConfig, LocalizationMap, evaluate, localize, write_results
from ..mapping.depth import read_depth_png
from ..mapping.triangulation import triangulate_scene
from .sevenscenes import read_camera, read_split, reference_model, scene_dir


def build_map(
    root: str | Path,
    scene: str,
    output: str | Path,
    model: Extractor,
    every: int = 1,
    depth_dir: str | Path | None = None,
    overwrite: bool = False,
) -> Path:
    """Reference model of the training frames and its point + line map.

    depth_dir: folder of depth maps registered to the colour images, laid out like the
    scene (``seq-XX/frame-XXXXXX.depth.png``, 16-bit millimetres; the scene folder itself
    for plloc's synthetic scenes): map points are depth-corrected (``mapping.depth``).
    """
    d = scene_dir(root, scene)
    output = Path(output)
    train = read_split(root, scene, "Train")
    train = {n: p for k, (n, p) in enumerate(sorted(train.items())) if k % every == 0}
    ref = output / "reference"
    reference_model(train, read_camera(d), ref)
    depth = None
    if depth_dir is not None:
        depth_dir = Path(depth_dir)
        if not depth_dir.is_dir():
            raise FileNotFoundError(f"Depth folder {depth_dir} does not exist.")

        def depth(name: str):
            return read_depth_png(depth_dir / name.replace(".color.png", ".depth.png"))

    triangulate_scene(d, ref, output / "map", model=model, depth=depth, overwrite=overwrite)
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
) -> dict:
    """Map, localize, evaluate; writes ``poses_points.txt`` / ``poses_points_lines.txt``.
    Each query is extracted once and localized points-only and with lines."""
    d = scene_dir(root, scene)
    output = Path(output)
    conf = config or LocalizationConfig()
    map_dir = build_map(root, scene, output, model, every, depth_dir, overwrite)
    lmap = LocalizationMap.load(map_dir)
    test = read_split(root, scene, "Test")
    test = {n: p for k, (n, p) in enumerate(sorted(test.items())) if k % query_every == 0}
    cam = read_camera(d)
    queries = {n: d / n for n in test}
    feats = {}
    for n in tqdm(sorted(queries), desc="query features", unit="img"):
        try:
            feats[n] = model.extract(read_image(queries[n]))
        except (FileNotFoundError, ValueError):
            pass  # reported as a failed query by localize
    cams = dict.fromkeys(test, cam)
    table = {}
    variants = [("points", False)] + ([("points+lines", True)] if lines else [])
    for label, use_lines in variants:
        res = localize(model, lmap, queries, cams, config=replace(conf, use_lines=use_lines), features=feats)
        write_results(output / f"poses_{label.replace('+', '_')}.txt", res)
        table[label] = evaluate(res, test)
    return table
