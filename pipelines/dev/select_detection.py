"""Pick keypoint-detection options for a model on held-out images (never the test pairs).

    python -m pipelines.dev.select_detection [--weights W] [--config pipelines/train/stage1.json]
        [--warps 8] [--size 480] [--nms 2 3 4]

The held-out images of a training config (its ``holdout`` list, images the trainer never
sees) are warped by random homographies (``plloc.train.homography``) with photometric
changes; each image gives ``--warps`` pairs. For each DKD NMS radius (which is also the
soft-argmax window) the model's mutual-NN matches give the mean matching accuracy at 3 px
and the homography AUC at 1/3/5 px (PoseLib LO-RANSAC, corner error; the protocol of
``evaluate_features.py``), next to ALIKED-n16 at its own defaults on the same pairs. This
is how the embedded model's default NMS radius was checked (docs/benchmarks.md); the real homography
pairs stay for ``evaluate_features.py``.
"""

from __future__ import annotations

import argparse

import cv2
import numpy as np

import plloc
from pipelines.common import REPO, data_path, parse
from pipelines.evaluate_features import point_metrics  # the same MNN / MMA / corner-error protocol
from plloc.evaluation import pose_auc
from plloc.geometry import shift_homography
from plloc.train.data import find_images, photometric
from plloc.train.homography import HomographyParams, random_homography
from plloc.train.trainer import TrainConfig


def make_pairs(conf: TrainConfig, warps: int, size: int, seed: int = 7) -> list[tuple]:
    names = find_images(conf.images)
    hold = sorted(n for n in names if any(h in n for h in conf.holdout))
    if not hold:
        raise SystemExit(f"The config's holdout {conf.holdout} selects no image.")
    rng = np.random.default_rng(seed)
    # "source": the image-shaped patches of the figures quoted in docs/experiments.md (an anisotropic
    # but exact homography onto the square crop)
    params = HomographyParams(
        patch_ratio=0.8, scale_std=0.15, max_rotation=0.5, perspective=0.25, aspect="source"
    )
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
            # cv2.warpPerspective's integer-centre pixels -> COLMAP's (+0.5)
            H01 = shift_homography(Hs[1] @ np.linalg.inv(Hs[0]), 0.5)
            pairs.append((ims[0], ims[1], H01))
    return pairs


def evaluate(model, pairs) -> tuple[float, list[float]]:
    mma, herr = zip(
        *(point_metrics(model.extract(i0), model.extract(i1), H) for i0, i1, H in pairs), strict=True
    )
    return float(np.mean(mma)), pose_auc(herr, [1, 3, 5])


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--weights", default=None, help="model to tune (default: embedded)")
    ap.add_argument("--config", default=str(REPO / "pipelines" / "train" / "stage1.json"))
    ap.add_argument("--reference", default=None, help="default: ALIKED-n16 (teachers/aliked-n16.pth)")
    ap.add_argument("--warps", type=int, default=8)
    ap.add_argument("--size", type=int, default=480)
    ap.add_argument("--max-keypoints", type=int, default=1024)
    ap.add_argument("--nms", type=int, nargs="+", default=[2, 3, 4])
    args = parse(ap)
    args.reference = args.reference or str(data_path("teachers", "aliked-n16.pth"))
    pairs = make_pairs(TrainConfig.from_file(args.config), args.warps, args.size)
    print(f"{len(pairs)} held-out synthetic pairs at {args.size} px, {args.max_keypoints} keypoints")
    print(f"{'':<28}{'MMA@3':>7} | {'H AUC@1/3/5':>20}")
    ref = plloc.load_model(args.reference, max_keypoints=args.max_keypoints)
    mma, auc = evaluate(ref, pairs)
    print(f"{'ALIKED-n16 (defaults)':<28}{mma:>7.3f} | " + " / ".join(f"{x:.3f}" for x in auc))
    for nms in args.nms:
        model = plloc.load_model(args.weights, max_keypoints=args.max_keypoints, nms_radius=nms)
        mma, auc = evaluate(model, pairs)
        print(f"{f'model nms {nms}':<28}{mma:>7.3f} | " + " / ".join(f"{x:.3f}" for x in auc), flush=True)


if __name__ == "__main__":
    main()
