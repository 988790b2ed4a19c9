"""``plloc demo``: the whole pipeline on a generated scene, no download.

Renders a synthetic 7-Scenes-style room, builds the point+line map from the training
frames' poses, localizes the test frames points-only and with lines, prints the table,
and writes the map (``map/lines.obj``, ``map/points.ply``, ``map/top_view.png``) and a
picture of one query's matches (``query_matches.png``).
"""

from __future__ import annotations

import time
from pathlib import Path

from .cli import _print_table


def run_demo(output: str | Path, weights=None, n_train: int = 20, n_test: int = 10) -> dict:
    from .datasets import localize_7scenes
    from .extractor import load_model
    from .image import read_image
    from .localization import LocalizationMap
    from .match import match_pair
    from .synthetic import write_7scenes
    from .viz import draw_matches, save_png

    output = Path(output)
    t0 = time.perf_counter()
    scene_root = output / "scenes"
    if not (scene_root / "synthetic" / "TrainSplit.txt").is_file():
        write_7scenes(scene_root / "synthetic", n_train=n_train, n_test=n_test)
    print(f"Synthetic scene in {scene_root / 'synthetic'} ({time.perf_counter() - t0:.0f} s)")
    model = load_model(weights, max_keypoints=2048)
    table = localize_7scenes.run(scene_root, "synthetic", output, model, num_retrieved=5)
    _print_table(table)
    lmap = LocalizationMap.load(output / "map")
    q = scene_root / "synthetic" / "seq-02" / "frame-000000.color.png"
    fq = model.extract(read_image(q))
    db = lmap.retrieve(fq, 1)[0]
    img_db = read_image(scene_root / "synthetic" / db)
    pic = save_png(
        output / "query_matches.png",
        draw_matches(read_image(q), img_db, fq, lmap.features[db], match_pair(fq, lmap.features[db])),
    )
    for f in ("lines.obj", "lines.ply", "points.ply", "top_view.png"):
        print(f"{f:>16}: {output / 'map' / f}")
    print(f"{'query matches':>16}: {pic}")
    print(f"Demo done in {time.perf_counter() - t0:.0f} s")
    return table
