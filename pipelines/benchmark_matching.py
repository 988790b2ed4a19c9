"""Matching speed: point mutual NN and the Sinkhorn line matcher, one run.

    python -m pipelines.benchmark_matching [--repeats 7]

Random L2-normalised 128-d descriptors (timing does not depend on content): points
2048 x 2048; lines 1000 x 1000 and 3000 x 3000 (endpoint descriptors L x 2 x 128) with
the default Sinkhorn matcher and the NN variant; the geometry mask for 1000 x 1000 lines.
Prints median milliseconds and the torch thread count.
"""

from __future__ import annotations

import argparse

import numpy as np
import torch

from pipelines.common import parse, timeit
from plloc.matching import LineMatchConfig, homography_line_mask, match_lines, match_points


def unit(x):
    return (x / np.linalg.norm(x, axis=-1, keepdims=True)).astype(np.float32)


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--repeats", type=int, default=7)
    args = parse(ap)
    rng = np.random.default_rng(0)
    conf = LineMatchConfig()
    print(f"torch {torch.__version__}, {torch.get_num_threads()} threads; OT {conf.iterations} iterations")
    rows = []
    d0, d1 = unit(rng.standard_normal((2048, 128))), unit(rng.standard_normal((2048, 128)))
    rows.append(("points MNN 2048 x 2048", timeit(lambda: match_points(d0, d1), args.repeats)))
    for n in (1000, 3000):
        l0, l1 = unit(rng.standard_normal((n, 2, 128))), unit(rng.standard_normal((n, 2, 128)))
        for method in ("sinkhorn", "nn"):
            ms = timeit(lambda a=l0, b=l1, m=method: match_lines(a, b, method=m), args.repeats)
            rows.append((f"lines {'OT' if method == 'sinkhorn' else 'NN'} {n} x {n}", ms))
    s0, s1 = rng.uniform(0, 800, (1000, 2, 2)), rng.uniform(0, 800, (1000, 2, 2))
    H = np.eye(3)
    rows.append(
        ("geometry mask (H) 1000 x 1000", timeit(lambda: homography_line_mask(s0, s1, H, 5.0), args.repeats))
    )
    print(f"\n{'step':<32} {'ms':>8}")
    for name, ms in rows:
        print(f"{name:<32} {ms:>8.1f}")


if __name__ == "__main__":
    main()
