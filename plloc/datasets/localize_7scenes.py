"""7-Scenes pipeline: reference map from the training split's GT poses, test queries.

``build_map`` writes a COLMAP reference model of the training frames (GT poses, one
camera) and runs known-pose triangulation + line lifting on it; ``run`` localizes the
test frames and evaluates (points-only and points+lines side by side).
"""

from __future__ import annotations

from pathlib import Path

from ..extractor import Extractor
from ..localization import LocalizationMap, evaluate, localize, write_results
from ..mapping.triangulation import triangulate_scene
from .sevenscenes import read_camera, read_split, reference_model, scene_dir


def build_map(root: str | Path, scene: str, output: str | Path, model: Extractor, every: int = 1) -> Path:
    d = scene_dir(root, scene)
    output = Path(output)
    train = read_split(root, scene, "Train")
    train = {n: p for k, (n, p) in enumerate(sorted(train.items())) if k % every == 0}
    ref = output / "reference"
    reference_model(train, read_camera(d), ref)
    triangulate_scene(d, ref, output / "map", model=model)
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
) -> dict:
    """Map, localize, evaluate; writes ``poses_points.txt`` / ``poses_lines.txt``."""
    d = scene_dir(root, scene)
    output = Path(output)
    map_dir = build_map(root, scene, output, model, every)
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
