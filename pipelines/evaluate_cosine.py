"""Descriptor cosine to a teacher: how closely a plloc model's descriptors follow ALIKED-n32's
(the distillation target) at the model's own keypoints, on validation images only.

    python pipelines/evaluate_cosine.py [--weights W.pt ...] [--teacher T.pth] [--max-keypoints 1024]

Per image: the model's top ``--max-keypoints`` keypoints (DKD on its score map, the extractor's
NMS radius), the descriptors of the model and of the teacher (each network's SDDH on its own
feature map) at those keypoints, the median cosine between the two. Printed: the mean of the
per-image medians over 5 castle-P19 views seen at ``--resize`` px on the long side, and over the
8 BSDS500 test images held out of training (``pipelines/train/*.json`` "holdout") at their own
size. fp32 throughout, so the figure does not depend on the CPU's bf16 support.

A diagnostic of the model card (the "cosine castle / BSDS" columns); it reads ../shared and
exits with a message when that is absent.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import cv2
import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parent))
import evaluate_validation as ev  # noqa: E402

from plloc.image import to_float_rgb  # noqa: E402
from plloc.models.upal import dkd  # noqa: E402

CASTLE_VIEWS = ("0000.jpg", "0004.jpg", "0008.jpg", "0012.jpg", "0016.jpg")  # every 4th
BSDS_HOLDOUT = ("100007", "100039", "100099", "10081", "101027", "101084", "102062", "103006")


def median_cosines(model, teacher, paths: list[Path], resize: int | None, max_keypoints: int) -> list[float]:
    out = []
    with torch.inference_mode():
        for p in paths:
            img = cv2.imread(str(p))
            if img is None:
                sys.exit(f"cannot read {p}; check ../shared/data.")
            _, x, _ = model._network_input(to_float_rgb(cv2.cvtColor(img, cv2.COLOR_BGR2RGB)), resize)
            d_s = model.net.forward_dense(x)
            d_t = teacher.net.forward_dense(x)
            kp = dkd(d_s.heatmap[0].float(), max_keypoints, model.nms_radius)[0].float()
            a = torch.nn.functional.normalize(model.net.descriptor_branch(d_s.features[0], kp), dim=-1)
            b = torch.nn.functional.normalize(teacher.net.descriptor_branch(d_t.features[0], kp), dim=-1)
            out.append(float((a * b).sum(-1).median()))
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--weights", nargs="+", default=["embedded"], help="plloc models, or embedded")
    ap.add_argument("--teacher", default=str(ev.SHARED / "teachers" / "aliked-n32.pth"))
    ap.add_argument("--resize", type=int, default=1024, help="long side of the castle-P19 views")
    ap.add_argument("--max-keypoints", type=int, default=1024)
    args = ap.parse_args()
    if args.max_keypoints < 1 or args.resize < 64:
        ap.error("--max-keypoints must be at least 1 and --resize at least 64 (pixels).")
    bsds = ev.SHARED / "train" / "bsds500" / "test"
    if not ev.CASTLE.is_dir() or not bsds.is_dir():
        sys.exit(f"validation images not found ({ev.CASTLE}, {bsds}); they come with ../shared/data.")
    castle = [ev.CASTLE / "images" / n for n in CASTLE_VIEWS]
    held = [bsds / f"{n}.jpg" for n in BSDS_HOLDOUT]
    teacher = ev.load_or_exit(args.teacher, "--teacher", precision="fp32")
    print(f"{'weights':<60}{'castle':>8}{'BSDS':>8}")
    for w in args.weights:
        model = ev.load_or_exit(w, "--weights", precision="fp32")
        c = median_cosines(model, teacher, castle, args.resize, args.max_keypoints)
        b = median_cosines(model, teacher, held, None, args.max_keypoints)
        print(f"{str(w)[-60:]:<60}{np.mean(c):>8.3f}{np.mean(b):>8.3f}")


if __name__ == "__main__":
    main()
