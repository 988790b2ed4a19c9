"""Feature quality of a model vs ALIKED-n16 (points) and OpenCV's LSD (lines).

    python -m pipelines.evaluate_features [--weights W] [--side 800] [--max-keypoints 1024]

On the real homography pairs boat 1->2, graf 1->2 and graf 1->3, images resized to
``--side`` px on the long side (INTER_AREA), GT homographies scaled to match:
* points (model and ALIKED-n16 loaded through plloc, same run): mutual-NN mean matching
  accuracy at 3 px, homography AUC at 1/3/5 px (PoseLib LO-RANSAC, corner error);
* lines (model's lines, DF mode when it has a DF head, and cv2 LSD at its defaults):
  repeatability at 1/3/5 px and localization error (orthogonal distance, one-to-one
  mutual matching, ``plloc.evaluation.line_repeatability``).
Default --weights: the embedded model. Prints a table and the model / reference ratios.
"""

from __future__ import annotations

import argparse

import cv2
import numpy as np

import plloc
from pipelines.common import data_path, parse
from plloc.evaluation import (
    corner_error,
    estimate_homography,
    line_repeatability,
    load_oxford_homography,
    point_errors,
    pose_auc,
)
from plloc.matching import match_points

PAIRS = [("boat", 1, 2), ("graf", 1, 2), ("graf", 1, 3)]


def load(scene: str, i: int, side: int) -> tuple[np.ndarray, float]:
    img = cv2.cvtColor(cv2.imread(str(data_path("homography", scene, f"img{i}.png"))), cv2.COLOR_BGR2RGB)
    s = side / max(img.shape[:2])
    if s != 1:
        img = cv2.resize(
            img, (round(img.shape[1] * s), round(img.shape[0] * s)), interpolation=cv2.INTER_AREA
        )
    return img, s


def opencv_lines(img: np.ndarray) -> np.ndarray:
    grey = cv2.cvtColor(img, cv2.COLOR_RGB2GRAY)
    segs = cv2.createLineSegmentDetector().detect(grey)[0]
    return np.zeros((0, 2, 2)) if segs is None else segs.reshape(-1, 2, 2).astype(np.float64) + 0.5


def point_metrics(f0, f1, H):
    m, _ = match_points(f0.descriptors, f1.descriptors)
    err = point_errors(f0.keypoints, f1.keypoints, m, H)
    return float((err <= 3).mean()) if len(m) else 0.0, corner_error(
        estimate_homography(f0.keypoints, f1.keypoints, m), H, f0.image_size
    )


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--weights", default=None, help="model to evaluate (default: embedded)")
    ap.add_argument("--reference", default=None, help="default: ALIKED-n16 (teachers/aliked-n16.pth)")
    ap.add_argument("--side", type=int, default=800)
    ap.add_argument("--max-keypoints", type=int, default=1024)
    ap.add_argument("--precision", default="auto", choices=["auto", "fp32", "bf16"])
    ap.add_argument("--nms", type=int, default=None, help="DKD NMS radius of the model (default: plloc's)")
    args = parse(ap)
    args.reference = args.reference or str(data_path("teachers", "aliked-n16.pth"))
    models = {
        "model": plloc.load_model(
            args.weights, max_keypoints=args.max_keypoints, precision=args.precision, nms_radius=args.nms
        ),
        "ALIKED-n16": plloc.load_model(
            args.reference, max_keypoints=args.max_keypoints, precision=args.precision
        ),
    }
    print(f"model: {args.weights or 'embedded'}; DF head: {models['model'].has_distance_field}")
    pts = {k: {"mma": [], "herr": []} for k in models}
    lines = {k: [] for k in ("model", "OpenCV LSD")}
    for scene, a, b in PAIRS:
        (i0, s0), (i1, s1) = load(scene, a, args.side), load(scene, b, args.side)
        H = load_oxford_homography(data_path("homography", scene, f"H{a}to{b}p"), s0, s1)
        size0, size1 = (i0.shape[1], i0.shape[0]), (i1.shape[1], i1.shape[0])
        for name, model in models.items():
            f0, f1 = model.extract(i0), model.extract(i1)
            mma, herr = point_metrics(f0, f1, H)
            pts[name]["mma"].append(mma)
            pts[name]["herr"].append(herr)
            if name == "model":
                lines["model"].append(line_repeatability(f0.lines, f1.lines, H, size0, size1))
        lines["OpenCV LSD"].append(line_repeatability(opencv_lines(i0), opencv_lines(i1), H, size0, size1))

    names = [f"{s} {a}->{b}" for s, a, b in PAIRS]
    print(f"\nPoints ({args.max_keypoints} keypoints, {args.side} px, mutual NN)")
    print(f"{'':<12}" + "".join(f"{n:>13}" for n in names) + f"{'mean':>8} | {'H AUC@1/3/5':>18}")
    summary = {}
    for name, r in pts.items():
        auc = pose_auc(r["herr"], [1, 3, 5])
        summary[name] = (float(np.mean(r["mma"])), auc)
        print(
            f"{name:<12}"
            + "".join(f"{x:>13.3f}" for x in r["mma"])
            + f"{np.mean(r['mma']):>8.3f} | "
            + " / ".join(f"{x:.3f}" for x in auc)
        )
    for name, r in pts.items():
        print(f"  {name} homography corner error (px): " + ", ".join(f"{e:.2f}" for e in r["herr"]))
    (m_mma, m_auc), (r_mma, r_auc) = summary["model"], summary["ALIKED-n16"]
    ratios = [m_mma / max(r_mma, 1e-9)] + [m / max(r, 1e-9) for m, r in zip(m_auc, r_auc, strict=True)]
    print(
        "ratio model / ALIKED-n16: MMA {:.3f}, AUC@1 {:.3f}, AUC@3 {:.3f}, AUC@5 {:.3f} (bar >= 0.9)".format(
            *ratios
        )
    )

    print("\nLines (mean over the pairs; repeatability share, localization error px)")
    print(f"{'':<12}{'rep@1':>8}{'rep@3':>8}{'rep@5':>8}{'loc err':>9}{'n lines':>9}")
    for name, rs in lines.items():
        mean = {k: float(np.mean([r[k] for r in rs])) for k in ("rep@1", "rep@3", "rep@5", "loc_error", "n0")}
        print(
            f"{name:<12}{mean['rep@1']:>8.3f}{mean['rep@3']:>8.3f}{mean['rep@5']:>8.3f}"
            f"{mean['loc_error']:>9.3f}{mean['n0']:>9.0f}"
        )
    for name, rs in lines.items():
        print(
            f"  {name}: "
            + ", ".join(
                f"{n} rep@3 {r['rep@3']:.3f} loc {r['loc_error']:.2f}" for n, r in zip(names, rs, strict=True)
            )
        )


if __name__ == "__main__":
    main()
