"""7-Scenes pipeline: reference map from the training split's GT poses, test queries.

``build_map`` writes a COLMAP reference model of the training frames (GT poses, one
camera) and runs known-pose triangulation + line lifting on it; ``run`` localizes the
test frames and evaluates (points-only and points+lines side by side).
"""

from __future__ import annotations

from pathlib import Path

from ..extractor import Extractor
from ..localization import LocalizationMap, evaluate, localize, write_results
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

    triangulate_scene(d, ref, output / "map", model=model, depth=depth)
    return output / "map"


def run(
    root,
    scene,
    output,
    model: Extractor,
    lines: bool = True,
    every: int = 1,
    query_every: int = 1,
    num_retrieved: int = 10,
    depth_dir: str | Path | None = None,
) -> dict:
    """Map, localize, evaluate; writes ``poses_points.txt`` / ``poses_lines.txt``."""
    d = scene_dir(root, scene)
    output = Path(output)
    map_dir = build_map(root, scene, output, model, every, depth_dir)
    lmap = LocalizationMap.load(map_dir)
    test = read_split(root, scene, "Test")
    test = {n: p for k, (n, p) in enumerate(sorted(test.items())) if k % query_every == 0}
    cam = read_camera(d)
    queries = {n: d / n for n in test}
    cams = dict.fromkeys(test, cam)
    table = {}
    variants = [("points", False)] + ([("points+lines", True)] if lines else [])
    for label, use_lines in variants:
        res = localize(model, lmap, queries, cams, num_retrieved=num_retrieved, use_lines=use_lines)
        write_results(output / f"poses_{label.replace('+', '_')}.txt", res)
        table[label] = evaluate(res, test)
    return table
