"""Castle-P19 swap test: keypoints of one network, descriptors of another (each network's
SDDH on its own feature map), so the gap between two models can be split into detection and
description. Validation data only, the protocol of ``evaluate_validation.py``.

    python -m pipelines.dev.evaluate_swap [--weights A.pt] [--other B.pt] [--resize 1024]
        [--max-keypoints 2048]

Rows: S = the embedded model (or --weights), O = a second plloc model (--other, e.g. a
candidate checkpoint), T16 / T32 = ALIKED-n16 / -n32 through plloc.
"""

from __future__ import annotations

import argparse
import types

import cv2
import numpy as np
import pycolmap
import torch

import pipelines.evaluate_validation as ev
from pipelines.common import data_path, parse
from plloc.image import to_float_rgb  # noqa: E402
from plloc.models.upal import dkd  # noqa: E402

COMBOS = [("S", "S"), ("T16", "T16"), ("T32", "T32"), ("S", "T16"), ("S", "T32"), ("T16", "S"), ("T32", "S")]


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--weights", default=None, help="the model S ('embedded', the default)")
    ap.add_argument("--other", default=None, help="a second model O, swapped with S")
    ap.add_argument("--resize", type=int, default=1024)
    ap.add_argument("--max-keypoints", type=int, default=2048)
    args = parse(ap)
    CASTLE = ev.need_castle()
    weights = {
        "S": args.weights,
        "T16": data_path("teachers", "aliked-n16.pth"),
        "T32": data_path("teachers", "aliked-n32.pth"),
    }
    combos = list(COMBOS)
    if args.other is not None:
        weights["O"] = args.other
        combos += [("O", "O"), ("S", "O"), ("O", "S")]
    models = {k: ev.load_or_exit(w, "--weights / --other") for k, w in weights.items()}
    rec = pycolmap.Reconstruction(str(CASTLE / "sparse_gt"))
    pairs = ev.castle_pairs(rec, [1, 2, 3, 4])
    names = sorted({n for _, a, b in pairs for n in (a, b)})
    feats: dict = {c: {} for c in combos}
    with torch.inference_mode():
        for n in names:
            img = cv2.cvtColor(cv2.imread(str(CASTLE / "images" / n)), cv2.COLOR_BGR2RGB)
            # the extractor's own input (resize, memory format); scale: network pixels -> full-size
            # pixels (a CPU script: the keypoints are read back with .numpy())
            _, x, scale = models["S"]._network_input(to_float_rgb(img), args.resize)
            scale = np.array(scale, np.float32)
            dense = {}
            for k, m in models.items():
                with m._autocast():  # the arithmetic the extractor uses (bf16 where the CPU has it)
                    dense[k] = m.net.forward_dense(x)
            kp = {k: dkd(d.heatmap[0].float(), args.max_keypoints, m.nms_radius)[0]
                  for (k, d), m in zip(dense.items(), models.values(), strict=True)}  # fmt: skip
            for kk, dk in combos:
                d = models[dk].net.descriptor_branch(dense[dk].features[0], kp[kk].float())
                feats[(kk, dk)][n] = types.SimpleNamespace(
                    keypoints=(kp[kk].numpy() + 0.5) * scale, descriptors=d.numpy()
                )
    print(f"{'kp / desc':<11}{'MNN':>6}{'prec@1':>8}{'AUC@10':>8}{'kp err':>8} | gap 4: prec@1, kp err")
    for c in combos:
        s = ev.summarise_castle(ev.castle_metrics(feats[c], rec, pairs))
        a, g4 = s["all"], s["gap 4"]
        print(
            f"{c[0] + ' / ' + c[1]:<11}{a['matches']:>6.0f}{a['prec@1']:>8.3f}{a['auc'][1]:>8.3f}"
            f"{a['kerr']:>8.3f} | {g4['prec@1']:.3f}, {g4['kerr']:.3f}"
        )


if __name__ == "__main__":
    main()
