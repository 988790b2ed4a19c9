"""Measure when a localization result should be refused: inlier counts and inlier ratios
of right queries and of queries from another scene (validation data only).

    python -m pipelines.dev.calibrate_rejection [--out /tmp/plloc_reject] [--wrong 40]

Maps: castle-P19 (validation scene: even views map from the GT poses, odd views are the
right queries) and a synthetic 7-Scenes-style room (plloc's generator: training frames
map, test frames query). Wrong-scene queries: BSDS500 test images (a guessed camera,
focal 1.2 x the long side, as COLMAP guesses) against both maps, and castle-P19 views
resized to 640 x 480 against the room. Every query is localized with the rejection
turned off; the table gives, per group, the inlier counts and ratios (quantiles), and how
many of each group ``LocalizationConfig``'s defaults keep. This is how the defaults
``min_inliers`` and ``min_inlier_ratio`` were set (docs/benchmarks.md).
"""

from __future__ import annotations

import argparse
import shutil
from pathlib import Path

import cv2
import numpy as np
import pycolmap

import plloc
from pipelines.common import data_path, parse
from pipelines.evaluate_validation import need_castle
from plloc.datasets.sevenscenes import read_camera, read_split, reference_model
from plloc.localization import LocalizationConfig, LocalizationMap, localize_one, pose_errors
from plloc.mapping.colmap import camera_and_poses
from plloc.mapping.triangulation import triangulate_scene
from plloc.synthetic import write_7scenes

OFF = LocalizationConfig(min_inliers=3, min_inlier_ratio=0.0)


def rgb(path: Path, size: tuple[int, int] | None = None) -> np.ndarray:
    img = cv2.cvtColor(cv2.imread(str(path)), cv2.COLOR_BGR2RGB)
    return img if size is None else cv2.resize(img, size, interpolation=cv2.INTER_AREA)


def guessed_camera(img: np.ndarray) -> dict:
    h, w = img.shape[:2]
    f = 1.2 * max(w, h)
    return {"model": "SIMPLE_PINHOLE", "width": w, "height": h, "params": [f, w / 2, h / 2]}


def run_group(model, lmap, items, poses=None) -> list[dict]:
    rows = []
    for name, img, cam in items:
        r = localize_one(model, lmap, img, cam, OFF)
        n = r.num_point_inliers + r.num_line_inliers
        total = r.point_inliers.size + r.line_inliers.size
        row = {"name": name, "ok": r.ok, "inliers": n, "ratio": n / max(total, 1), "err_m": np.inf}
        if poses is not None and r.ok:
            row["err_m"] = pose_errors(r.R, r.t, poses[name][:, :3], poses[name][:, 3])[0]
        rows.append(row)
    return rows


def summary(label: str, rows: list[dict], conf: LocalizationConfig) -> None:
    n = np.array([r["inliers"] for r in rows])
    q = np.array([r["ratio"] for r in rows])
    kept = (n >= conf.min_inliers) & (q >= conf.min_inlier_ratio)
    qn = np.percentile(n, [0, 10, 50, 90, 100]).astype(int)
    qq = np.percentile(q, [0, 10, 50, 90, 100])
    extra = ""
    if np.isfinite([r["err_m"] for r in rows]).any():
        e = np.array([r["err_m"] for r in rows])
        good = e < 0.25
        extra = f"  correct (< 0.25 m): {int(good.sum())}, correct and kept: {int((good & kept).sum())}"
    print(
        f"{label:<34}{len(rows):>4}  inliers min/10/50/90/max {'/'.join(map(str, qn)):<22}"
        f" ratio {'/'.join(f'{v:.2f}' for v in qq):<28} kept {int(kept.sum())}{extra}"
    )


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--out", type=Path, default=Path("/tmp/plloc_reject"))
    ap.add_argument("--wrong", type=int, default=40, help="BSDS500 test images used as wrong-scene queries")
    ap.add_argument("--weights", default=None)
    args = parse(ap)
    CASTLE = need_castle()
    shutil.rmtree(args.out, ignore_errors=True)
    model = plloc.load_model(args.weights, max_keypoints=2048)
    bsds = sorted(data_path("train", "bsds500", "test").glob("*.jpg"))[: args.wrong]
    wrong = [(p.name, img, guessed_camera(img)) for p in bsds for img in [rgb(p)]]

    rec = pycolmap.Reconstruction(str(CASTLE / "sparse_gt"))
    camera, poses = camera_and_poses(rec)
    names = sorted(poses)
    even, odd = names[::2], names[1::2]
    reference_model({n: poses[n] for n in even}, camera, args.out / "castle_ref")
    triangulate_scene(CASTLE / "images", args.out / "castle_ref", args.out / "castle", model=model)
    lmap = LocalizationMap.load(args.out / "castle")
    groups = {
        "castle-P19 map: odd views (right)": run_group(
            model, lmap, [(n, rgb(CASTLE / "images" / n), camera) for n in odd], poses
        ),
        "castle-P19 map: BSDS500 (wrong)": run_group(model, lmap, wrong),
    }

    room = args.out / "room"
    write_7scenes(room / "synth", n_train=20, n_test=10)
    rcam = read_camera(room / "synth")
    train, test = read_split(room, "synth", "Train"), read_split(room, "synth", "Test")
    reference_model(train, rcam, args.out / "room_ref")
    triangulate_scene(room / "synth", args.out / "room_ref", args.out / "room_map", model=model)
    rmap = LocalizationMap.load(args.out / "room_map")
    size = (rcam["width"], rcam["height"])
    groups["room map: test frames (right)"] = run_group(
        model, rmap, [(n, rgb(room / "synth" / n), rcam) for n in sorted(test)], test
    )
    groups["room map: castle-P19 views (wrong)"] = run_group(
        model, rmap, [(n, rgb(CASTLE / "images" / n, size), rcam) for n in names]
    )
    groups["room map: BSDS500 (wrong)"] = run_group(model, rmap, wrong)

    conf = LocalizationConfig()
    print(f"\ndefaults: min_inliers {conf.min_inliers}, min_inlier_ratio {conf.min_inlier_ratio}")
    for label, rows in groups.items():
        summary(label, rows, conf)


if __name__ == "__main__":
    main()
