"""Localization benchmarks on real data: fountain-P11 (even images map, odd ones query)
and the TUM fr2_desk sequence (even frames map, odd frames query), plus per-query time.

    python -m pipelines.benchmark_localization [--weights W] [--out /tmp/plloc_loc] [--loo]
        [--query-resize 1024]

fountain-P11: plloc (map with `plloc triangulate`'s code from the GT poses of the even
images; queries localized against all map images) vs OpenCV RootSIFT (2048 features, same
map protocol, pycolmap.estimate_and_refine_absolute_pose); ``--loo`` adds the leave-one-
out over all 11 images for plloc. TUM: images undistorted with the published calibration
(cv2.undistort, same K), GT camera-to-world poses inverted; recall at (5 cm, 5 deg) for
points only and points + lines. Query time = extraction + retrieval + matching + pose.
``--query-resize N`` adds fountain rows with the queries seen by the network at N px long
side (the map stays at full resolution), as ``plloc localize --resize N`` does.
"""

from __future__ import annotations

import argparse
import shutil
import time
from pathlib import Path

import cv2
import numpy as np
import pycolmap

import plloc
from pipelines.common import data_path, localize_rootsift, parse, rootsift, triangulate_rootsift
from plloc.datasets.sevenscenes import reference_model
from plloc.localization import LocalizationMap, evaluate, localize, pose_errors
from plloc.mapping.colmap import camera_and_poses
from plloc.mapping.triangulation import triangulate_scene
from plloc.pairs import pose_pairs


def fountain_dir() -> Path:
    return data_path("multiview", "fountain-P11")


def tum_dir() -> Path:
    return data_path("sequences", "tum_fr2_desk")


def plloc_map(model, image_dir, poses, camera, map_names, out) -> LocalizationMap:
    ref = out / "reference"
    shutil.rmtree(out, ignore_errors=True)
    reference_model({n: poses[n] for n in map_names}, camera, ref)
    triangulate_scene(image_dir, ref, out / "map", model=model)
    return LocalizationMap.load(out / "map")


def plloc_map_and_localize(model, image_dir, poses, camera, map_names, query_names, out, use_lines=True):
    lmap = plloc_map(model, image_dir, poses, camera, map_names, out)
    return localize_queries(model, lmap, image_dir, camera, map_names, query_names, use_lines)


def localize_queries(model, lmap, image_dir, camera, map_names, query_names, use_lines=True):
    t = time.perf_counter()
    res = {}
    for lines in [False, True] if use_lines else [False]:
        res[lines] = localize(
            model,
            lmap,
            {n: image_dir / n for n in query_names},
            dict.fromkeys(query_names, camera),
            retrieval=dict.fromkeys(query_names, sorted(map_names)),
            use_lines=lines,
        )
    per_query = (time.perf_counter() - t) / (len(query_names) * len(res))
    return res, per_query


def result_errors(results, poses, names) -> list[tuple[float, float]]:
    """(translation m, rotation deg) per query; a failed query counts as infinite."""
    out = []
    for n in names:
        q = results[n]
        out.append(pose_errors(q.R, q.t, poses[n][:, :3], poses[n][:, 3]) if q.ok else (np.inf, np.inf))
    return out


def fountain(model, out: Path, loo: bool, query_resize: int | None = None, weights=None) -> None:
    rec = pycolmap.Reconstruction(str(fountain_dir() / "sparse_gt"))
    camera, poses = camera_and_poses(rec)
    names = sorted(poses)
    even, odd = names[::2], names[1::2]
    lmap = plloc_map(model, fountain_dir() / "images", poses, camera, even, out / "fountain")
    res, tq = localize_queries(model, lmap, fountain_dir() / "images", camera, even, odd)
    rows = {
        "plloc points+lines" if lines else "plloc points": result_errors(r, poses, odd)
        for lines, r in res.items()
    }
    if query_resize:
        small = plloc.load_model(weights, max_keypoints=model.config.max_keypoints, resize=query_resize)
        r, tq_small = localize_queries(
            small, lmap, fountain_dir() / "images", camera, even, odd, use_lines=True
        )
        rows[f"plloc p+l @{query_resize}"] = result_errors(r[True], poses, odd)
    # RootSIFT reference, same protocol
    t = time.perf_counter()
    feats = {n: rootsift(fountain_dir() / "images" / n) for n in names}
    sub = reference_model({n: poses[n] for n in even}, camera, out / "rs_ref")
    pairs = pose_pairs({n: poses[n] for n in even}, num_neighbors=10, max_angle=90)
    tri = triangulate_rootsift(sub, fountain_dir() / "images", pairs, out / "rootsift", feats)
    errs = []
    for n in odd:
        P = localize_rootsift(feats[n], tri, feats, pycolmap.Camera(**camera))
        errs.append(
            (np.inf, np.inf) if P is None else pose_errors(P[:, :3], P[:, 3], poses[n][:, :3], poses[n][:, 3])
        )
    rows["RootSIFT"] = errs
    t_rs = time.perf_counter() - t
    print(f"\nfountain-P11: map = {len(even)} even images (GT poses), queries = {len(odd)} odd images")
    print(f"{'method':<20}{'median cm':>10}{'median deg':>11}{'max cm':>8}{'failed':>7}")
    for k, e in rows.items():
        e = np.array(e)
        print(
            f"{k:<20}{np.median(e[:, 0]) * 100:>10.3f}{np.median(e[:, 1]):>11.4f}{e[:, 0].max() * 100:>8.2f}"
            f"{int(np.sum(~np.isfinite(e[:, 0]))):>7}"
        )
    print(
        f"plloc time per query (1536x1024, extraction + matching to {len(even)} images + pose): {tq:.2f} s;"
        f" RootSIFT pipeline total {t_rs:.1f} s"
    )
    if query_resize:
        print(f"plloc time per query with the network at {query_resize} px: {tq_small:.2f} s")
    if loo:
        errs = []
        for n in names:
            r, _ = plloc_map_and_localize(
                model,
                fountain_dir() / "images",
                poses,
                camera,
                [m for m in names if m != n],
                [n],
                out / "loo",
                use_lines=True,
            )
            errs += result_errors(r[True], poses, [n])
        e = np.array(errs)
        print(
            f"leave-one-out (11 maps): median {np.median(e[:, 0]) * 100:.3f} cm / "
            f"{np.median(e[:, 1]):.4f} deg,"
            f" max {e[:, 0].max() * 100:.2f} cm"
        )


def tum(model, out: Path) -> None:
    from scipy.spatial.transform import Rotation

    vals = dict(
        ln.split() for ln in (tum_dir() / "intrinsics.txt").read_text().splitlines() if not ln.startswith("#")
    )
    K = np.array(
        [[float(vals["fx"]), 0, float(vals["cx"])], [0, float(vals["fy"]), float(vals["cy"])], [0, 0, 1]]
    )
    dist = np.array([float(vals[k]) for k in ("k1", "k2", "p1", "p2", "k3")])
    img_dir = out / "tum_undistorted"
    img_dir.mkdir(parents=True, exist_ok=True)
    gt_rows = [
        ln.split()
        for ln in (tum_dir() / "groundtruth.txt").read_text().splitlines()
        if not ln.startswith("#")
    ]
    assoc = [
        ln.split()
        for ln in (tum_dir() / "associations.txt").read_text().splitlines()
        if not ln.startswith("#")
    ]
    gt_by_ts = {float(r[0]): np.array(r[1:], float) for r in gt_rows}
    poses = {}
    for _ts, file, gts, _ in assoc:
        name = Path(file).name
        img = cv2.imread(str(tum_dir() / file))
        cv2.imwrite(str(img_dir / name), cv2.undistort(img, K, dist))
        g = gt_by_ts[min(gt_by_ts, key=lambda x: abs(x - float(gts)))]
        R_c2w = Rotation.from_quat(g[3:7]).as_matrix()
        poses[name] = np.c_[R_c2w.T, -R_c2w.T @ g[:3]]
    camera = {
        "model": "PINHOLE",
        "width": 640,
        "height": 480,
        "params": [K[0, 0], K[1, 1], K[0, 2] + 0.5, K[1, 2] + 0.5],
    }  # integer centres -> COLMAP
    names = sorted(poses)
    even, odd = names[::2], names[1::2]
    res, tq = plloc_map_and_localize(model, img_dir, poses, camera, even, odd, out / "tum")
    print(f"\nTUM fr2_desk: map = {len(even)} even frames, queries = {len(odd)} odd frames (undistorted)")
    for lines, r in res.items():
        ev = evaluate(r, {n: poses[n] for n in odd})
        print(
            f"  {'points+lines' if lines else 'points':<13} recall@5cm5deg {ev['recall_5cm_5deg']:.2f}, "
            f"median {ev['median_cm']:.2f} cm / {ev['median_deg']:.2f} deg, failed {ev['failed']}"
        )
    print(f"  time per query (640x480, matching to {len(even)} images): {tq:.2f} s")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--weights", default=None)
    ap.add_argument("--max-keypoints", type=int, default=2048)
    ap.add_argument("--out", type=Path, default=Path("/tmp/plloc_loc"))
    ap.add_argument("--loo", action="store_true", help="also the leave-one-out over all fountain images")
    ap.add_argument("--query-resize", type=int, default=None, help="also fountain queries at this long side")
    args = parse(ap)
    model = plloc.load_model(args.weights, max_keypoints=args.max_keypoints)
    fountain(model, args.out, args.loo, args.query_resize, args.weights)
    tum(model, args.out)


if __name__ == "__main__":
    main()
