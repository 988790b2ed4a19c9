"""Descriptor cosine to a teacher: how closely a plloc model's descriptors follow ALIKED-n32's
(the distillation target) at the model's own keypoints, on validation images only.

    python -m pipelines.dev.evaluate_cosine [--weights W.pt ...] [--teacher T.pth] [--config C.json]

Per image: the model's top ``--max-keypoints`` keypoints (DKD on its score map, the extractor's
NMS radius), the descriptors of the model and of the teacher (each network's SDDH on its own
feature map) at those keypoints, the median cosine between the two. Printed: the mean of the
per-image medians over 5 castle-P19 views seen at ``--resize`` px on the long side, and over the
images the training config holds out (``--config``, its "holdout": 8 BSDS500 test images in
``pipelines/train/stage5.json``) at their own size. fp32 throughout, so the
figure does not depend on the CPU's bf16 support.

A diagnostic of docs/experiments.md (the descriptor-cosine reads); it reads the data folder
(--data-root / $PLLOC_DATA) and exits with a message when that is absent.
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np
import torch

import pipelines.evaluate_validation as ev
from pipelines.common import REPO, data_path, parse
from plloc.image import read_image, to_float_rgb  # noqa: E402
from plloc.models.upal import dkd  # noqa: E402
from plloc.train.trainer import TrainConfig  # noqa: E402

CASTLE_VIEWS = ("0000.jpg", "0004.jpg", "0008.jpg", "0012.jpg", "0016.jpg")  # every 4th


def median_cosines(
    models: list, teacher, paths: list[Path], resize: int | None, max_keypoints: int
) -> np.ndarray:
    """(len(models), len(paths)): per model and image, the median cosine to ``teacher``'s
    descriptors at the model's keypoints. The teacher runs once per image."""
    out = np.zeros((len(models), len(paths)))
    with torch.inference_mode():
        for j, p in enumerate(paths):
            _, x, _ = teacher._network_input(to_float_rgb(read_image(p)), resize)
            d_t = teacher.net.forward_dense(x)
            for i, model in enumerate(models):
                d_s = model.net.forward_dense(x)
                kp = dkd(d_s.heatmap[0].float(), max_keypoints, model.nms_radius)[0].float()
                a = torch.nn.functional.normalize(model.net.descriptor_branch(d_s.features[0], kp), dim=-1)
                b = torch.nn.functional.normalize(teacher.net.descriptor_branch(d_t.features[0], kp), dim=-1)
                out[i, j] = float((a * b).sum(-1).median())
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--weights", nargs="+", default=["embedded"], help="plloc models, or embedded")
    ap.add_argument("--teacher", default=None, help="default: ALIKED-n32 (teachers/aliked-n32.pth)")
    ap.add_argument(
        "--config",
        default=str(REPO / "pipelines" / "train" / "stage5.json"),
        help="training config whose held-out images are used",
    )
    ap.add_argument("--resize", type=int, default=1024, help="long side of the castle-P19 views")
    ap.add_argument("--max-keypoints", type=int, default=1024)
    args = parse(ap)
    if args.max_keypoints < 1 or args.resize < 64:
        ap.error("--max-keypoints must be at least 1 and --resize at least 64 (pixels).")
    castle = [ev.need_castle() / "images" / n for n in CASTLE_VIEWS]
    args.teacher = args.teacher or str(data_path("teachers", "aliked-n32.pth"))
    held = ev.holdout_images(TrainConfig.from_file(args.config))
    teacher = ev.load_or_exit(args.teacher, "--teacher", precision="fp32")
    # every model before any work, so that a bad file is refused at once
    models = [ev.load_or_exit(w, "--weights", precision="fp32") for w in args.weights]
    c = median_cosines(models, teacher, castle, args.resize, args.max_keypoints).mean(1)
    b = median_cosines(models, teacher, held, None, args.max_keypoints).mean(1)
    print(f"{'weights':<60}{'castle':>8}{'held-out':>9}")
    for w, cw, bw in zip(args.weights, c, b, strict=True):
        print(f"{str(w)[-60:]:<60}{cw:>8.3f}{bw:>9.3f}")


if __name__ == "__main__":
    main()
