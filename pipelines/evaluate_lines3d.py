"""3D line maps judged in views they were not built from (``plloc.evaluation_lines3d``).

    python -m pipelines.evaluate_lines3d [--scenes castle fountain synthetic] [--out /tmp/plloc_l3d]
        [--lift '{"min_views": 3}'] [--perturb 0.01] [--all-views]

For each scene the map is built by plloc's known-pose pipeline (``triangulate_scene``,
embedded model, defaults) from the even-indexed views; the odd-indexed views are held out
(``--all-views`` also builds the map from every view, for the near-ray fraction and the
top view). Printed per scene: lines, visible, confirmed, precision, the near-ray fraction
and the time of the mapping run; on the synthetic ETH3D-style scene (12 views) also, for the
map of every view, the share of line length within 1 / 5 / 10 mm of the true surfaces and
the edge recall. ``castle`` is the
validation scene (options are chosen there); ``fountain`` and ``synthetic`` are reported.
``--perturb S`` adds a random S-metre offset to every segment (a sharpness check of the
protocol: 1 cm halves the confirmed count).
"""

from __future__ import annotations

import argparse
import json
import shutil
import time
from pathlib import Path

import cv2
import numpy as np
import pycolmap

import plloc
from pipelines.common import data_path, parse
from plloc.datasets.sevenscenes import reference_model
from plloc.evaluation_lines3d import (
    HeldOutView,
    evaluate_held_out,
    near_ray_fraction,
    opencv_lsd,
    synthetic_line_metrics,
)
from plloc.mapping.colmap import pose_matrix
from plloc.mapping.export import read_tracks
from plloc.mapping.lines3d import LiftConfig
from plloc.mapping.triangulation import triangulate_scene

SCENES = {"castle": ("validation", "castle-P19"), "fountain": ("multiview", "fountain-P11")}


def scene_root(name: str) -> Path:
    """The folder of a real scene (``SCENES``) under the data folder."""
    return data_path(*SCENES[name])


def scene_data(name: str, out: Path):
    """(image folder, reference model folder) of a scene."""
    if name == "synthetic":
        from plloc.synthetic import write_eth3d

        root = out / "synthetic_eth3d"
        if not (root / "synthetic").is_dir():
            write_eth3d(root, n_images=12, n_scan=1000)
        base = root / "synthetic"
        return base / "images", base / "dslr_calibration_undistorted"
    return scene_root(name) / "images", scene_root(name) / "sparse_gt"


def held_out_views(rec: pycolmap.Reconstruction, images: Path, names: list[str]) -> list[HeldOutView]:
    by_name = {im.name: im for im in rec.images.values()}
    views = []
    for n in names:
        im = by_name[n]
        cam = rec.cameras[im.camera_id]
        P = pose_matrix(im)
        img = cv2.cvtColor(cv2.imread(str(images / n)), cv2.COLOR_BGR2RGB)
        views.append(
            HeldOutView(cam.calibration_matrix(), P[:, :3], P[:, 3], cam.width, cam.height, opencv_lsd(img))
        )
    return views


def plloc_map(images: Path, rec, names, out: Path, model, lift: LiftConfig):
    """Build the map from ``names``; returns (segments, support camera centres, seconds)."""
    ref = out / "reference"
    shutil.rmtree(ref, ignore_errors=True)  # the map's cached features are reused only when still valid
    by_name = {im.name: im for im in rec.images.values()}
    cam = rec.cameras[by_name[names[0]].camera_id]
    camera = {"model": cam.model.name, "width": cam.width, "height": cam.height, "params": list(cam.params)}
    reference_model({n: pose_matrix(by_name[n]) for n in names}, camera, ref)
    t0 = time.perf_counter()
    triangulate_scene(images, ref, out / "map", model=model, lift_config=lift)
    secs = time.perf_counter() - t0
    tracks, tnames, _ = read_tracks(out / "map" / "lines.h5")
    centers = {n: by_name[n].projection_center() for n in names}
    segs = np.array([t.segment for t in tracks]).reshape(-1, 2, 3)
    cams = [np.array([centers[tnames[i]] for i, _ in t.supports]) for t in tracks]
    return segs, cams, secs


def evaluate_scene(name: str, args, model, lift: LiftConfig) -> dict:
    images, ref = scene_data(name, args.out)
    rec = pycolmap.Reconstruction(str(ref))
    names = sorted(im.name for im in rec.images.values())
    even, odd = names[::2], names[1::2]
    segs, cams, secs = plloc_map(images, rec, even, args.out / name, model, lift)
    if args.perturb:
        rng = np.random.default_rng(0)
        off = rng.normal(size=(len(segs), 1, 3))
        segs = segs + args.perturb * off / np.linalg.norm(off, axis=2, keepdims=True)
    ev = evaluate_held_out(segs, held_out_views(rec, images, odd))
    row = {k: ev[k] for k in ("lines", "visible", "confirmed", "precision")}
    row["near_ray"] = near_ray_fraction(segs, cams)
    row["seconds"] = secs
    if args.all_views or name == "synthetic":
        segs_all, cams_all, secs_all = plloc_map(images, rec, names, args.out / f"{name}_all", model, lift)
        row["all_views_lines"] = len(segs_all)
        row["all_views_near_ray"] = near_ray_fraction(segs_all, cams_all)
        row["all_views_seconds"] = secs_all
        if name == "synthetic":  # exact geometry: LIMAP's metrics on the map of every view
            from plloc.synthetic import make_scene

            row.update(synthetic_line_metrics(segs_all, make_scene(0, (4.0, 5.0, 2.6))))
    return row


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--scenes", nargs="+", default=["castle", "fountain", "synthetic"])
    ap.add_argument("--out", type=Path, default=Path("/tmp/plloc_l3d"))
    ap.add_argument("--weights", default=None)
    ap.add_argument("--lift", default="{}", help="LiftConfig fields as JSON (option selection on castle)")
    ap.add_argument("--perturb", type=float, default=0.0)
    ap.add_argument("--all-views", action="store_true")
    args = parse(ap)
    model = plloc.load_model(args.weights, max_keypoints=2048)
    lift = LiftConfig(**json.loads(args.lift))
    print(f"lift options: {lift}")
    for name in args.scenes:
        row = evaluate_scene(name, args, model, lift)
        text = (
            f"{name:<10} lines {row['lines']:>5}  visible {row['visible']:>5}  "
            f"confirmed {row['confirmed']:>5}  precision {row['precision']:.3f}  "
            f"near-ray {row['near_ray']:.3f}  map {row['seconds']:.1f} s"
        )
        if "precision@5mm" in row:
            text += (
                f"\n{'':<10} all views: length within 1/5/10 mm of the surfaces {row['precision@1mm']:.3f} / "
                f"{row['precision@5mm']:.3f} / {row['precision@10mm']:.3f}  "
                f"({row['length_m']:.1f} m of lines), "
                f"edge recall {row['recall']:.3f} ({row['recall_m']:.1f} m)"
            )
        if "all_views_lines" in row:
            text += (
                f"\n{'':<10} all views: {row['all_views_lines']} lines, "
                f"near-ray {row['all_views_near_ray']:.3f}, {row['all_views_seconds']:.1f} s"
            )
        print(text, flush=True)


if __name__ == "__main__":
    main()
