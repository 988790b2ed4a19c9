"""Known-pose mapping on fountain-P11: plloc (points + 3D lines) vs OpenCV RootSIFT, one run.

    python -m pipelines.benchmark_mapping [--weights W] [--max-keypoints 2048] [--out /tmp/plloc_fountain]

Both pipelines use the 11 images (1536 x 1024), the GT cameras of ``sparse_gt``, pairs
from the known poses (10 nearest cameras), verification against the known poses
(Sampson error < 4 px) and ``pycolmap.triangulate_points``.
* RootSIFT: cv2.SIFT_create(2048), RootSIFT descriptors, mutual NN + ratio test 0.8
  (the issue's reference), and the same with pose-guided matching;
* plloc: the default model (or --weights), 2048 keypoints, ``plloc triangulate``'s
  defaults: mutual NN points, lines matched with the Sinkhorn matcher and lifted to 3D
  (``plloc.mapping.lines3d``); and the same with pose-guided point matching (``--guided``:
  candidates within 4 px Sampson distance of the known poses).
Prints points, mean track length, median reprojection error, 3D line tracks with >= 3
views and their median reprojection error, and wall time (extraction + matching +
triangulation; plloc's includes line lifting and exports).
"""

from __future__ import annotations

import argparse
import shutil
import time
from pathlib import Path

import numpy as np

import plloc
from pipelines.common import data_path, parse, rootsift, triangulate_rootsift
from plloc.mapping.colmap import pose_matrix, read_reference
from plloc.mapping.triangulation import triangulate_scene
from plloc.pairs import pose_pairs


def scene_dir() -> Path:
    return data_path("multiview", "fountain-P11")


def rootsift_baseline(out: Path, n: int = 2048, guided: bool = False) -> dict:
    t0 = time.perf_counter()
    rec = read_reference(scene_dir() / "sparse_gt")
    feats = {im.name: rootsift(scene_dir() / "images" / im.name, n) for im in rec.images.values()}
    pairs = pose_pairs(
        {im.name: pose_matrix(im) for im in rec.images.values()}, num_neighbors=10, max_angle=90
    )
    shutil.rmtree(out, ignore_errors=True)
    tri = triangulate_rootsift(rec, scene_dir() / "images", pairs, out, feats, guided=guided)
    errs = [p.error for p in tri.points3D.values()]
    return {
        "points3D": tri.num_points3D(),
        "track": float(np.mean([p.track.length() for p in tri.points3D.values()])),
        "reproj": float(np.median(errs)),
        "lines": "-",
        "line_reproj": "-",
        "seconds": time.perf_counter() - t0,
    }


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--weights", default=None)
    ap.add_argument("--max-keypoints", type=int, default=2048)
    ap.add_argument("--out", type=Path, default=Path("/tmp/plloc_fountain"))
    args = parse(ap)
    rows = {
        "OpenCV RootSIFT": rootsift_baseline(args.out / "rootsift", args.max_keypoints),
        "RootSIFT guided": rootsift_baseline(args.out / "rootsift_guided", args.max_keypoints, guided=True),
    }
    model = plloc.load_model(args.weights, max_keypoints=args.max_keypoints)
    for name, guided in (("plloc", False), ("plloc --guided", True)):
        out = args.out / name.replace(" --", "_")
        shutil.rmtree(out, ignore_errors=True)
        t0 = time.perf_counter()
        res = triangulate_scene(
            scene_dir() / "images", scene_dir() / "sparse_gt", out, model=model, guided=guided
        )
        s = res.summary()
        rows[name] = {
            "points3D": s["points3D"],
            "track": s["mean_track_length"],
            "reproj": s["median_reprojection_error"],
            "lines": s["line_tracks"],
            "line_reproj": s["median_line_reprojection_error"],
            "seconds": time.perf_counter() - t0,
        }
        if not guided:
            obj = res.outputs.get("lines_obj")
    print(f"\nfountain-P11, 11 images 1536x1024, known poses, {args.max_keypoints} keypoints")
    print(
        f"{'pipeline':<18}{'points':>8}{'track':>7}{'reproj px':>10}"
        f"{'3D lines':>9}{'line px':>8}{'time s':>8}"
    )
    for name, r in rows.items():
        lr = r["line_reproj"] if isinstance(r["line_reproj"], str) else f"{r['line_reproj']:.2f}"
        print(
            f"{name:<18}{r['points3D']:>8}{r['track']:>7.2f}{r['reproj']:>10.2f}{r['lines']!s:>9}{lr:>8}"
            f"{r['seconds']:>8.1f}"
        )
    b, p = rows["OpenCV RootSIFT"], rows["plloc"]
    print(f"plloc / RootSIFT points: {p['points3D'] / max(b['points3D'], 1):.2f}x; obj: {obj}")


if __name__ == "__main__":
    main()
