"""Model selection on validation data only: castle-P19 (real, GT cameras) and synthetic
warps of held-out training images over the full range of rotation, scale and perspective.

    python -m pipelines.evaluate_validation [--weights A.pt B.pt ...] [--no-reference]
        [--resize 1024] [--max-keypoints 2048] [--gaps 1 2 3 4] [--nms R] [--temperature T]
        [--pose-seeds N] [--no-castle] [--no-synthetic] [--eth3d]

Nothing here is a reported test figure: checkpoints, detection and matching defaults are
chosen with it, and boat / graf / fountain stay for ``evaluate_features.py`` and the
benchmarks. ``train/castle-P30`` shows the same courtyard as castle-P19: models selected
here must be trained without it (``exclude`` in the training config).

castle-P19: every pair (i, i + g) of the 19 views for each index gap g (increasing
baseline); mutual-NN matches of the model at ``--resize`` px, in full-resolution pixels:
* epipolar precision: share of matches with Sampson distance < 1 / 3 px under the GT
  cameras;
* relative-pose AUC at 5 / 10 / 20 deg of max(rotation error, translation-direction
  error), PoseLib's essential-matrix LO-RANSAC (1 px) with the GT intrinsics (RANSAC seed
  0; ``--pose-seeds N`` pools seeds 0 .. N-1, which separates a model's AUC from RANSAC's
  own randomness);
* keypoint error: median Sampson distance of the matches under 3 px (how precisely
  keypoints are placed).
Synthetic: each held-out image of the training config (never trained on) is warped by
homographies with in-plane rotations 0-180 deg, scales 0.5-2x and random perspective;
mutual-NN MMA@3 px, homography AUC at 1 / 3 / 5 px (corner error), the median error of
the correct matches, and the line repeatability at 3 px with its localization error
(``plloc.evaluation.line_repeatability``, the protocol of ``evaluate_features.py``): a model
whose whole network was retrained changes the lines too.
``--eth3d`` adds plloc's synthetic ETH3D-style scene (exact geometry, the scene of
``tests/test_mapping.py``): known-pose triangulation with the model at 1024 keypoints, its 3D
points, line tracks of 3+ views, and the share of points within 1 / 2 cm of the scan (the
test's bar: 95 % at 2 cm); not for the ALIKED-n16 reference, which has no distance field. A
placement that makes two views agree is not always one on the true point (docs/experiments.md,
``cpu_v25``); this checks the latter.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import cv2
import numpy as np
import pycolmap

import plloc
from pipelines.common import REPO, data_path, parse
from plloc.evaluation import corner_error, estimate_homography, line_repeatability, point_errors, pose_auc
from plloc.geometry import sampson_error, shift_homography
from plloc.mapping.colmap import fundamental_from_poses, pose_matrix
from plloc.matching import match_points
from plloc.train.data import find_images
from plloc.train.trainer import TrainConfig


def castle() -> Path:
    """The validation scene castle-P19 (19 views, GT cameras) under the data folder."""
    return data_path("validation", "castle-P19")


def need_castle() -> Path:
    if not castle().is_dir():
        sys.exit(f"castle-P19 not found at {castle()}: give the data folder (--data-root or $PLLOC_DATA).")
    return castle()


ROTATIONS = (0, 45, 90, 135, 180)
SCALES = (0.5, 1.0, 2.0)


def load_or_exit(weights, flags: str, **options):
    """``plloc.load_model`` where ``weights`` may also be "embedded" (the default weights); a
    missing or unreadable file exits with load_model's own message and the flags to check."""
    try:
        return plloc.load_model(None if weights == "embedded" else weights, **options)
    except (FileNotFoundError, ValueError) as exc:
        sys.exit(f"{exc} Check {flags}.")


def relative_pose_error(R: np.ndarray, t: np.ndarray, R_gt: np.ndarray, t_gt: np.ndarray) -> float:
    """max(rotation angle, angle between translation directions), degrees."""
    cos_r = np.clip((np.trace(R.T @ R_gt) - 1) / 2, -1, 1)
    cos_t = np.clip(abs(t @ t_gt) / max(np.linalg.norm(t) * np.linalg.norm(t_gt), 1e-12), -1, 1)
    return float(max(np.degrees(np.arccos(cos_r)), np.degrees(np.arccos(cos_t))))


def castle_pairs(rec: pycolmap.Reconstruction, gaps: list[int]) -> list[tuple[int, str, str]]:
    names = sorted(im.name for im in rec.images.values())
    return [(g, names[i], names[i + g]) for g in gaps for i in range(len(names) - g)]


def castle_metrics(feats: dict, rec: pycolmap.Reconstruction, pairs, pose_seeds: int = 1) -> dict:
    """Per gap: matches, precision, keypoint errors and the pose error of each pair. With
    ``pose_seeds`` > 1 each pair's relative pose is estimated once per RANSAC seed 0 ..
    pose_seeds - 1 and contributes every error, so that the AUC averages over RANSAC's own
    randomness (seed 0 alone = the figures of earlier runs)."""
    import poselib

    by_name = {im.name: im for im in rec.images.values()}
    out = {}
    for g, a, b in pairs:
        fa, fb = feats[a], feats[b]
        ia, ib = by_name[a], by_name[b]
        m, _ = match_points(fa.descriptors, fb.descriptors)
        F = fundamental_from_poses(rec, ia, ib)
        x0, x1 = fa.keypoints[m[:, 0]], fb.keypoints[m[:, 1]]
        err = sampson_error(F, x0, x1) if len(m) else np.zeros(0)
        P0, P1 = pose_matrix(ia), pose_matrix(ib)
        R_gt = P1[:, :3] @ P0[:, :3].T
        t_gt = P1[:, 3] - R_gt @ P0[:, 3]
        perr = [180.0] * pose_seeds
        if len(m) >= 5:
            cams = [_camera(rec.cameras[im.camera_id]) for im in (ia, ib)]
            y0, y1 = x0.astype(np.float64), x1.astype(np.float64)
            for seed in range(pose_seeds):
                pose, _ = poselib.estimate_relative_pose(
                    y0, y1, cams[0], cams[1], {"max_epipolar_error": 1.0, "seed": seed}
                )
                perr[seed] = relative_pose_error(np.asarray(pose.R), np.asarray(pose.t), R_gt, t_gt)
        row = out.setdefault(g, {"n": [], "p1": [], "p3": [], "kerr": [], "pose": []})
        row["n"].append(len(m))
        row["p1"].append(float((err < 1).mean()) if len(err) else 0.0)
        row["p3"].append(float((err < 3).mean()) if len(err) else 0.0)
        row["kerr"].extend(err[err < 3].tolist())
        row["pose"].extend(perr)
    return out


def _camera(cam: pycolmap.Camera) -> dict:
    return {
        "model": cam.model.name,
        "width": cam.width,
        "height": cam.height,
        "params": list(map(float, cam.params)),
    }


def _warp_matrix(w: int, h: int, angle: float, scale: float, rng: np.random.Generator) -> np.ndarray:
    """Rotation by ``angle`` deg and scaling about the image centre, plus a random
    perspective jitter (integer-centre pixels, as cv2.warpPerspective uses)."""
    c = np.array([[1, 0, (w - 1) / 2], [0, 1, (h - 1) / 2], [0, 0, 1]])
    a = np.radians(angle)
    A = np.array([[np.cos(a), -np.sin(a), 0], [np.sin(a), np.cos(a), 0], [0, 0, 1]])
    S = np.diag([scale, scale, 1.0])
    P = np.eye(3)
    P[2, :2] = rng.uniform(-0.25, 0.25, 2) / max(w, h)
    return c @ A @ S @ P @ np.linalg.inv(c)


def holdout_images(conf: TrainConfig) -> list[Path]:
    """The images the training config holds out of training (its ``holdout`` name substrings)."""
    names = find_images(conf.images, exclude=conf.exclude)
    hold = sorted(n for n in names if any(h in n for h in conf.holdout))
    if not hold:
        raise SystemExit(f"The config's holdout {conf.holdout} selects no image.")
    return [Path(names[n]) for n in hold]


def synthetic_pairs(conf: TrainConfig, seed: int = 11) -> list[tuple]:
    rng = np.random.default_rng(seed)
    pairs = []
    for path in holdout_images(conf):
        img = cv2.cvtColor(cv2.imread(str(path)), cv2.COLOR_BGR2RGB)
        img = cv2.resize(img, None, fx=1.6, fy=1.6, interpolation=cv2.INTER_CUBIC)  # BSDS is 481 px
        h, w = img.shape[:2]
        for angle in ROTATIONS:
            for scale in SCALES:
                H = _warp_matrix(w, h, angle, scale, rng)
                warped = cv2.warpPerspective(img, H, (w, h), flags=cv2.INTER_LINEAR)
                pairs.append((angle, scale, img, warped, shift_homography(H, 0.5)))  # -> COLMAP pixels
    return pairs


def synthetic_metrics(model, pairs) -> dict:
    out = {}
    cache: dict[int, object] = {}
    for angle, scale, i0, i1, H in pairs:
        key = id(i0)
        if key not in cache:
            cache = {key: model.extract(i0)}
        f0, f1 = cache[key], model.extract(i1)
        m, _ = match_points(f0.descriptors, f1.descriptors)
        err = point_errors(f0.keypoints, f1.keypoints, m, H)
        inside = _visible(f0.keypoints[m[:, 0]], H, f1.image_size) if len(m) else np.zeros(0, bool)
        herr = corner_error(estimate_homography(f0.keypoints, f1.keypoints, m), H, f0.image_size)
        lrep = line_repeatability(f0.lines, f1.lines, H, f0.image_size, f1.image_size)
        for k in ("all", f"rot {angle}", f"scale {scale:g}"):
            row = out.setdefault(k, {"mma": [], "herr": [], "kerr": [], "lrep": [], "lloc": []})
            row["mma"].append(float((err[inside] <= 3).mean()) if inside.any() else 0.0)
            row["herr"].append(herr)
            row["kerr"].extend(err[err <= 3].tolist())
            row["lrep"].append(lrep["rep@3"])
            if np.isfinite(lrep["loc_error"]):
                row["lloc"].append(lrep["loc_error"])
    return out


def _visible(pts: np.ndarray, H: np.ndarray, size: tuple[int, int]) -> np.ndarray:
    from plloc.geometry import warp_points

    q = warp_points(H, pts)
    return (q[:, 0] >= 0) & (q[:, 0] <= size[0]) & (q[:, 1] >= 0) & (q[:, 1] <= size[1])


def eth3d_metrics(model, root: Path) -> dict:
    """Known-pose triangulation of the synthetic ETH3D-style scene under ``root`` (written
    once per run) with ``model``: points, line tracks of 3+ views, accuracy at 1 / 2 cm."""
    import tempfile

    from plloc.datasets.eth3d import accuracy_completeness, scan_points, scene_paths
    from plloc.mapping.triangulation import triangulate_scene

    images, ref = scene_paths(root, "synthetic")
    with tempfile.TemporaryDirectory() as out:
        res = triangulate_scene(images, ref, Path(out), model=model)
    s = res.summary()
    pts = np.array([p.xyz for p in res.reconstruction.points3D.values()]).reshape(-1, 3)
    ac = accuracy_completeness(pts, scan_points(root, "synthetic"))
    return {
        "points": s["points3D"],
        "lines": s["line_tracks"],
        "acc@1cm": ac["accuracy@1cm"],
        "acc@2cm": ac["accuracy@2cm"],
    }


def summarise_castle(res: dict) -> dict:
    allv = {k: sum((r[k] for r in res.values()), []) for k in ("n", "p1", "p3", "kerr", "pose")}
    rows = {f"gap {g}": r for g, r in sorted(res.items())} | {"all": allv}
    return {
        k: {
            "matches": float(np.mean(r["n"])),
            "prec@1": float(np.mean(r["p1"])),
            "prec@3": float(np.mean(r["p3"])),
            "kerr": float(np.median(r["kerr"])) if r["kerr"] else float("nan"),
            "auc": pose_auc(r["pose"], [5, 10, 20]),
        }
        for k, r in rows.items()
    }


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--weights", nargs="*", default=["embedded"], help="models ('embedded' = default)")
    ap.add_argument("--reference", default=None, help="default: ALIKED-n16 (teachers/aliked-n16.pth)")
    ap.add_argument("--no-reference", action="store_true", help="skip ALIKED-n16")
    ap.add_argument("--config", default=str(REPO / "pipelines" / "train" / "stage5.json"))
    ap.add_argument("--resize", type=int, default=1024)
    ap.add_argument("--max-keypoints", type=int, default=2048)
    ap.add_argument("--gaps", type=int, nargs="+", default=[1, 2, 3, 4])
    ap.add_argument("--nms", type=int, default=None, help="DKD NMS radius of the models (not the reference)")
    ap.add_argument(
        "--temperature",
        type=float,
        default=None,
        help="DKD soft-argmax temperature of every model, the reference too (extraction: 0.1)",
    )
    ap.add_argument(
        "--pose-seeds",
        type=int,
        default=1,
        help="castle pose AUC over this many RANSAC seeds per pair (1 = seed 0, the earlier figures)",
    )
    ap.add_argument(
        "--precision",
        default="auto",
        choices=("auto", "fp32", "bf16"),
        help="arithmetic of every model, the reference too (auto: bf16 where the CPU has bf16 hardware)",
    )
    ap.add_argument("--no-synthetic", action="store_true")
    ap.add_argument("--no-castle", action="store_true")
    ap.add_argument("--eth3d", action="store_true", help="also triangulate the synthetic ETH3D-style scene")
    args = parse(ap)
    if args.pose_seeds < 1:
        sys.exit(f"--pose-seeds must be >= 1, got {args.pose_seeds}.")
    CASTLE = need_castle()
    args.reference = args.reference or str(data_path("teachers", "aliked-n16.pth"))

    if args.temperature is not None:
        if not args.temperature > 0:
            sys.exit(f"--temperature must be > 0, got {args.temperature}.")
        import functools

        from plloc import extractor

        extractor.dkd = functools.partial(extractor.dkd, temperature=args.temperature)
    models = {w: w for w in args.weights}
    if not args.no_reference:
        models["ALIKED-n16"] = args.reference
    loaded = {  # every model before any work, so that a bad file is refused at once
        label: load_or_exit(
            w,
            "--weights / --reference",
            max_keypoints=args.max_keypoints,
            nms_radius=None if label == "ALIKED-n16" else args.nms,
            precision=args.precision,
        )
        for label, w in models.items()
    }
    rec = pycolmap.Reconstruction(str(CASTLE / "sparse_gt"))
    pairs = castle_pairs(rec, args.gaps)
    syn = [] if args.no_synthetic else synthetic_pairs(TrainConfig.from_file(args.config))
    eth3d = None
    if args.eth3d:
        import atexit
        import shutil
        import tempfile

        from plloc.synthetic import write_eth3d

        eth3d = Path(tempfile.mkdtemp(prefix="plloc_val_eth3d_"))
        atexit.register(shutil.rmtree, eth3d, True)  # also after an error or Ctrl-C
        write_eth3d(eth3d, n_images=8, n_scan=500_000)
    print(
        f"castle-P19: {len(pairs)} pairs (gaps {args.gaps}) at {args.resize} px, "
        f"{args.max_keypoints} keypoints; synthetic: {len(syn)} held-out pairs"
    )
    for label, model in loaded.items():
        t0 = time.perf_counter()
        print(f"\n== {label} ({'bf16' if model.use_bf16 else 'fp32'} on {model.device.type})")
        if not args.no_castle:
            names = sorted({n for _, a, b in pairs for n in (a, b)})
            feats = {}
            for n in names:
                img = cv2.cvtColor(cv2.imread(str(CASTLE / "images" / n)), cv2.COLOR_BGR2RGB)
                feats[n] = model.extract(img, resize=args.resize)
            s = summarise_castle(castle_metrics(feats, rec, pairs, args.pose_seeds))
            print(f"  castle {'':<8}{'MNN':>7}{'prec@1':>8}{'prec@3':>8}{'kp err':>8} | pose AUC@5/10/20")
            for k, r in s.items():
                print(
                    f"  castle {k:<8}{r['matches']:>7.0f}{r['prec@1']:>8.3f}{r['prec@3']:>8.3f}"
                    f"{r['kerr']:>8.3f} | " + " / ".join(f"{x:.3f}" for x in r["auc"])
                )
        if syn:
            res = synthetic_metrics(model, syn)
            print(f"  synth  {'':<10}{'MMA@3':>7}{'kp err':>8} | H AUC@1/3/5         | line rep@3  loc")
            for k, r in res.items():
                auc = pose_auc(r["herr"], [1, 3, 5])
                kerr = float(np.median(r["kerr"])) if r["kerr"] else float("nan")
                lloc = float(np.mean(r["lloc"])) if r["lloc"] else float("nan")
                print(
                    f"  synth  {k:<10}{np.mean(r['mma']):>7.3f}{kerr:>8.3f} | "
                    + " / ".join(f"{x:.3f}" for x in auc)
                    + f" | {np.mean(r['lrep']):>10.3f}{lloc:>5.2f}"
                )
        if eth3d is not None and label != "ALIKED-n16":  # (no distance field: no plloc lines)
            e = eth3d_metrics(
                load_or_exit(
                    models[label],
                    "--weights",
                    max_keypoints=1024,
                    nms_radius=args.nms,
                    precision=args.precision,
                ),
                eth3d,
            )
            print(
                f"  eth3d  points {e['points']}, line tracks {e['lines']}, "
                f"accuracy @1 / 2 cm {e['acc@1cm']:.1f} / {e['acc@2cm']:.1f} %"
            )
        print(f"  ({time.perf_counter() - t0:.0f} s)", flush=True)


if __name__ == "__main__":
    main()
