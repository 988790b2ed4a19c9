"""Matching evaluation on the real homography pairs (boat 1->2, graf 1->2 .. 1->6).

    python -m pipelines.evaluate_matching [--weights W] [--resize 800] [--max-keypoints 2048]

Default weights: plloc's embedded model, else ALIKED-n16 from the data folder (endpoint
descriptors of ALIKED + classical LSD lines). Prints, per pair:
* points: mutual-NN matches, precision at 3 px under the GT homography, homography
  corner error of a PoseLib RANSAC fit (and AUC at 1/3/5 px over the pairs);
* lines, for each matcher variant (OT = the default Sinkhorn matcher, NN = mutual NN on
  the line similarity, OT+geom = OT restricted to the candidates the point matches'
  two-view geometry allows): number of matches, correct ones (orthogonal distance of
  the GT-warped segment <= 3 px, overlapping), precision of the top-100 by score.
``--sweep`` also prints precision/count over a grid of OT temperature / dustbin values.
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

import cv2
import numpy as np

import plloc
from pipelines.common import data_path, parse
from plloc.evaluation import (
    corner_error,
    estimate_homography,
    line_match_errors,
    load_oxford_homography,
    point_errors,
    pose_auc,
)
from plloc.matching import guided_line_mask, match_lines, match_points, two_view_geometry

PAIRS = [("boat", 1, 2)] + [("graf", 1, k) for k in range(2, 7)]


def read_rgb(path: Path) -> np.ndarray:
    img = cv2.imread(str(path), cv2.IMREAD_COLOR)
    if img is None:
        raise FileNotFoundError(f"Cannot read {path}")
    return cv2.cvtColor(img, cv2.COLOR_BGR2RGB)


def default_weights() -> str | None:
    try:
        from plloc.models.weights import embedded_weights

        embedded_weights()
        return None
    except FileNotFoundError:
        return str(data_path("teachers", "aliked-n16.pth"))


def line_stats(f0, f1, m, H, top=100):
    err = line_match_errors(f0.lines, f1.lines, m, H)
    ok = err <= 3.0
    return {"n": len(m), "correct": int(ok.sum()), "prec100": float(ok[:top].mean()) if len(m) else 0.0}


def evaluate_pair(f0, f1, H, line_variants):
    pm, _ = match_points(f0.descriptors, f1.descriptors)
    perr = point_errors(f0.keypoints, f1.keypoints, pm, H)
    Hest = estimate_homography(f0.keypoints, f1.keypoints, pm)
    row = {
        "pts": len(pm),
        "pt_prec": float((perr <= 3).mean()) if len(pm) else 0.0,
        "H_err": corner_error(Hest, H, f0.image_size),
    }
    geom = two_view_geometry(f0.keypoints, f1.keypoints, pm)
    for name, kwargs, guided in line_variants:
        t = time.perf_counter()
        cand = guided_line_mask(f0.lines, f1.lines, geom) if guided else None
        lm, _, _ = match_lines(f0.line_descriptors, f1.line_descriptors, candidates=cand, **kwargs)
        row[name] = line_stats(f0, f1, lm, H) | {"ms": (time.perf_counter() - t) * 1e3}
    return row


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--weights", default=None)
    ap.add_argument("--resize", type=int, default=800)
    ap.add_argument("--max-keypoints", type=int, default=2048)
    ap.add_argument("--sweep", action="store_true")
    args = parse(ap)
    weights = args.weights or default_weights()
    model = plloc.load_model(weights, max_keypoints=args.max_keypoints, resize=args.resize)
    print(
        f"model: {weights or 'embedded'} ({model.kind}), resize {args.resize}, {args.max_keypoints} keypoints"
    )
    cache = {}

    def feats(scene, i):
        key = f"{scene}/img{i}"
        if key not in cache:  # in memory only: a file cache keyed by name could outlive the model
            cache[key] = model.extract(read_rgb(data_path("homography", scene, f"img{i}.png")))
        return cache[key]

    variants = [("OT", {}, False), ("NN", {"method": "nn"}, False), ("OT+geom", {}, True)]
    rows = {}
    for scene, a, b in PAIRS:
        f0, f1 = feats(scene, a), feats(scene, b)
        H = load_oxford_homography(data_path("homography", scene, f"H{a}to{b}p"))
        rows[f"{scene} {a}->{b}"] = evaluate_pair(f0, f1, H, variants)

    print(
        f"\n{'pair':<10} {'pts':>5} {'prec@3':>7} {'H err':>7} | "
        + " | ".join(f"{v[0]:>7}: n / ok / prec100" for v in variants)
    )
    for name, r in rows.items():
        line = f"{name:<10} {r['pts']:>5} {r['pt_prec']:>7.3f} {r['H_err']:>7.2f} | "
        line += " | ".join(
            f"{r[v[0]]['n']:>9} / {r[v[0]]['correct']:>4} / {r[v[0]]['prec100']:.3f}" for v in variants
        )
        print(line)
    auc = pose_auc([r["H_err"] for r in rows.values()], [1, 3, 5])
    print(f"homography AUC @1/3/5 px over the {len(rows)} pairs: " + " / ".join(f"{x:.3f}" for x in auc))
    print(
        "line matching time (ms, incl. geometry mask): "
        + ", ".join(f"{v[0]} {np.median([r[v[0]]['ms'] for r in rows.values()]):.0f}" for v in variants)
    )

    if args.sweep:
        print("\nOT sweep (boat 1->2 and graf 1->2): temperature, bin_similarity -> n / ok / prec100")
        for temp in (0.01, 0.02, 0.03, 0.05):
            for bins in (0.3, 0.5, 0.6, 0.7):
                out = []
                for scene, k in (("boat", 2), ("graf", 2)):
                    f0, f1 = feats(scene, 1), feats(scene, k)
                    H = load_oxford_homography(data_path("homography", scene, f"H1to{k}p"))
                    lm, _, _ = match_lines(
                        f0.line_descriptors, f1.line_descriptors, temperature=temp, bin_similarity=bins
                    )
                    s = line_stats(f0, f1, lm, H)
                    out.append(f"{s['n']:>5} / {s['correct']:>4} / {s['prec100']:.3f}")
                print(f"  T={temp:<5} bin={bins:<5} boat {out[0]}   graf {out[1]}")


if __name__ == "__main__":
    main()
