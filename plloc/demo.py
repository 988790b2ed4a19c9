"""``plloc demo``: the whole pipeline on a generated scene, no download.

Renders a synthetic 7-Scenes-style room, builds the point+line map from the training
frames' poses, localizes the test frames points-only and with lines, prints the table,
and writes the map (``map/lines.obj``, ``map/points.ply``, ``map/top_view.png``) and a
picture of one query's matches (``query_matches.png``).
"""

from __future__ import annotations

import time
from pathlib import Path


def run_demo(output: str | Path, weights=None, n_train: int = 20, n_test: int = 10) -> dict:
    from .datasets import localize_7scenes
    from .extractor import load_model
    from .image import read_image
    from .localization import LocalizationConfig, LocalizationMap, format_table, localize_one
    from .match import match_pair
    from .synthetic import write_7scenes
    from .viz import draw_matches, epipolar_inliers, save_png

    output = Path(output)
    t0 = time.perf_counter()
    scene_root = output / "scenes"
    if not (scene_root / "synthetic" / "TrainSplit.txt").is_file():
        write_7scenes(scene_root / "synthetic", n_train=n_train, n_test=n_test)
    print(f"Synthetic scene in {scene_root / 'synthetic'} ({time.perf_counter() - t0:.0f} s)")
    model = load_model(weights, max_keypoints=2048)
    conf = LocalizationConfig(num_retrieved=5)
    table = localize_7scenes.run(scene_root, "synthetic", output, model, config=conf)
    lmap = LocalizationMap.load(output / "map")
    print(
        f"\nMap: {len(lmap.names)} images, {lmap.num_points} 3D points, {lmap.num_lines} 3D lines; "
        f"{table['points']['queries']} test queries, localized points-only and with lines:"
    )
    print(format_table(table))
    qname = "seq-02/frame-000000.color.png"
    q = read_image(scene_root / "synthetic" / qname)
    fq = model.extract(q)
    db = lmap.retrieve(fq, 1)[0]
    img_db = read_image(scene_root / "synthetic" / db)
    m = match_pair(fq, lmap.features[db])
    pose = localize_one(model, lmap, q, _camera(scene_root / "synthetic"), conf, feats=fq)
    inl = f"{pose.num_point_inliers} point and {pose.num_line_inliers} line inliers"
    print(f"\nQuery {qname}: {pose.status}, {inl}")
    ok, what = epipolar_inliers(fq, lmap.features[db], m)
    print(
        f"query_matches.png: {len(m.point_matches)} point matches with map image {db}, {int(ok.sum())} "
        f"{what} (green), {len(ok) - int(ok.sum())} outliers (red); the pose's inliers above are "
        "2D-3D correspondences over all retrieved map images"
    )
    pic = save_png(
        output / "query_matches.png",
        draw_matches(
            q,
            img_db,
            fq,
            lmap.features[db],
            m,
            names=(f"query {qname}", f"map {db}"),
            point_inliers=ok,
            inliers_what=what,
        ),
    )
    for f in ("lines.obj", "lines.ply", "points.ply", "top_view.png"):
        print(f"{f:>16}: {output / 'map' / f}")
    print(f"{'query matches':>16}: {pic}")
    print(f"Demo done in {time.perf_counter() - t0:.0f} s")
    return table


def _camera(scene: Path) -> dict:
    from .datasets.sevenscenes import read_camera

    return read_camera(scene)
