"""Pick keypoint-detection options for a model on held-out images (never the test pairs).

    python pipelines/select_detection.py [--weights W] [--config pipelines/train/cpu.json]
        [--warps 8] [--size 480] [--nms 2 3 4] [--temperature 0.1]

The held-out images of a training config (its ``holdout`` list, images the trainer never
sees) are warped by random homographies (``plloc.train.homography``) with photometric
changes; each image gives ``--warps`` pairs. For each DKD setting (NMS radius, which is
also the soft-argmax window, and the soft-argmax temperature) the model's mutual-NN
matches give the mean matching accuracy at 3 px and the homography AUC at 1/3/5 px
(PoseLib LO-RANSAC, corner error), next to ALIKED-n16 at its own defaults on the same
pairs. This is how the embedded model's default NMS radius was chosen (README, model
card); the real homography pairs stay for ``evaluate_features.py``.
"""

from __future__ import annotations

import argparse
import itertools
from pathlib import Path

import cv2
import numpy as np

import plloc
import plloc.extractor as extractor_module
from plloc.evaluation import corner_error, estimate_homography, point_errors, pose_auc
from plloc.matching import match_points
from plloc.models.upal import dkd
from plloc.train.data import find_images, photometric
from plloc.train.homography import HomographyParams, random_homography
from plloc.train.trainer import TrainConfig

ROOT = Path(__file__).resolve().parents[1]
SHARED = ROOT.parent / "shared" / "data"
# integer-centre pixel coordinates (cv2.warpPerspective) -> COLMAP's (+0.5)
T_HALF = np.array([[1, 0, 0.5], [0, 1, 0.5], [0, 0, 1.0]])


def make_pairs(conf: TrainConfig, warps: int, size: int, seed: int = 7) -> list[tuple]:
    names = find_images(conf.images)
    hold = sorted(n for n in names if any(h in n for h in conf.holdout))
    if not hold:
        raise SystemExit(f"The config's holdout {conf.holdout} selects no image.")
    rng = np.random.default_rng(seed)
    params = HomographyParams(patch_ratio=0.8, scale_std=0.15, max_rotation=0.5, perspective=0.25)
    pairs = []
    for name in hold:
        img = cv2.cvtColor(cv2.imread(str(names[name])), cv2.COLOR_BGR2RGB)
        img = cv2.resize(img, None, fx=1.6, fy=1.6, interpolation=cv2.INTER_CUBIC)  # BSDS is 481 px
        for _ in range(warps):
            Hs = [random_homography(rng, img.shape[:2], (size, size), params) for _ in range(2)]
            ims = [
                (photometric(cv2.warpPerspective(img, H, (size, size), flags=cv2.INTER_LINEAR), rng) * 255)
                .clip(0, 255)
                .astype(np.uint8)
                for H in Hs
            ]
            H01 = T_HALF @ Hs[1] @ np.linalg.inv(Hs[0]) @ np.linalg.inv(T_HALF)
            pairs.append((ims[0], ims[1], H01))
    return pairs


def evaluate(model, pairs) -> tuple[float, list[float]]:
    mma, herr = [], []
    for i0, i1, H in pairs:
        f0, f1 = model.extract(i0), model.extract(i1)
        m, _ = match_points(f0.descriptors, f1.descriptors)
        err = point_errors(f0.keypoints, f1.keypoints, m, H)
        mma.append(float((err <= 3).mean()) if len(m) else 0.0)
        herr.append(corner_error(estimate_homography(f0.keypoints, f1.keypoints, m), H, f0.image_size))
    return float(np.mean(mma)), pose_auc(herr, [1, 3, 5])


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--weights", default=None, help="model to tune (default: embedded)")
    ap.add_argument("--config", default=str(ROOT / "pipelines" / "train" / "cpu.json"))
    ap.add_argument("--reference", default=str(SHARED / "teachers" / "aliked-n16.pth"))
    ap.add_argument("--warps", type=int, default=8)
    ap.add_argument("--size", type=int, default=480)
    ap.add_argument("--max-keypoints", type=int, default=1024)
    ap.add_argument("--nms", type=int, nargs="+", default=[2, 3, 4])
    ap.add_argument("--temperature", type=float, nargs="+", default=[0.1])
    args = ap.parse_args()

    pairs = make_pairs(TrainConfig.from_file(args.config), args.warps, args.size)
    print(f"{len(pairs)} held-out synthetic pairs at {args.size} px, {args.max_keypoints} keypoints")
    print(f"{'':<28}{'MMA@3':>7} | {'H AUC@1/3/5':>20}")
    ref = plloc.load_model(args.reference, max_keypoints=args.max_keypoints)
    mma, auc = evaluate(ref, pairs)
    print(f"{'ALIKED-n16 (defaults)':<28}{mma:>7.3f} | " + " / ".join(f"{x:.3f}" for x in auc))
    original = extractor_module.dkd
    try:
        for nms, temp in itertools.product(args.nms, args.temperature):
            extractor_module.dkd = lambda *a, _t=temp, **k: dkd(*a, temperature=_t, **k)
            model = plloc.load_model(args.weights, max_keypoints=args.max_keypoints, nms_radius=nms)
            mma, auc = evaluate(model, pairs)
            tag = f"model nms {nms}, T {temp:g}"
            print(f"{tag:<28}{mma:>7.3f} | " + " / ".join(f"{x:.3f}" for x in auc), flush=True)
    finally:
        extractor_module.dkd = original


if __name__ == "__main__":
    main()
