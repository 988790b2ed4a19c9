"""Time the official UPAL release (PyPI ``upal`` 0.1.0 + ``points-lsd`` 0.1.0) on the CPU.

A script for the release's own virtual environment: of this repository it imports only
``pipelines.common``'s timing helper (not plloc), and it needs neither internet nor weights.
plloc's extraction benchmark runs it in a subprocess so that both extractors are timed in one
run on the same machine:

    python -m pipelines.benchmark_extraction --upal-python /work/venvs/upal/bin/python

which calls, from the repository root,

    /work/venvs/upal/bin/python -m pipelines.upal_runner --image IMG.jpg --repeats N \\
        --sizes 800x800 1536x1024 640x427

For each ``WxH`` the image is read with OpenCV, converted to RGB and resized to exactly
``WxH`` (``cv2.INTER_AREA``); this preparation is not timed. The timed call is the
release's documented one-image path (its README's quick start), fp32, torch on the CPU:

* ``torch.from_numpy(rgb).permute(2, 0, 1).float() / 255`` (the ``C x H x W`` [0, 1]
  tensor that ``upal.demo_utils.load_image`` builds), then
* ``upal.UPAL.extract(image)`` with its defaults (``lines=True, max_lines=200,
  min_line_length=25, max_line_distance=2``), on a ``upal.UPAL(max_num_keypoints=2048)``
  in eval mode. ``extract`` runs under ``torch.inference_mode``: ``UPAL.forward`` (ALIKED-
  style encoder with deformable convolutions, score head, ``KeypointDetector`` NMS and
  sub-pixel refinement of 2048 keypoints, ``DescriptorHead`` SDDH descriptors, line
  distance field), then ``upal.postprocess.detect_lines``: torch LSD gradients, keypoint
  seeds, ``points_lsd.lsd_from_points`` (the C++ point-seeded LSD) and the distance-field
  filter of the proposals.

Weights are RANDOM: the network class is built directly (``UPAL.from_pretrained`` would
download ``rkreft/upal`` from the Hugging Face Hub) and left at torch's initialisation
(seeded). The network's cost does not depend on the weights; the line stage's does a
little: the random keypoints are the LSD seeds, and the random distance field saturates at
the release's ``line_neighborhood`` (5 px), above ``max_line_distance``, so the filter
drops every LSD proposal and 0 lines come out (the LSD itself still runs on all seeds; the
filter and sort it skips are tiny next to the network).

One warm-up call per size, then the median of ``--repeats`` timings in milliseconds.
Logs go to stderr; the LAST line of stdout is one JSON object ``{"WxH": ms, ...}``.
"""

from __future__ import annotations

import argparse
import json
import sys

import cv2
import numpy as np
import torch
from upal import UPAL

from pipelines.common import timeit  # (numpy only: plloc is not imported)


def log(msg: str) -> None:
    print(msg, file=sys.stderr, flush=True)


def parse_size(text: str) -> tuple[int, int]:
    w, h = (int(v) for v in text.lower().split("x"))
    return w, h


def load_rgb(path: str, size: tuple[int, int]) -> np.ndarray:
    bgr = cv2.imread(path, cv2.IMREAD_COLOR)
    if bgr is None:
        raise FileNotFoundError(f"could not read image: {path}")
    return cv2.resize(cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB), size, interpolation=cv2.INTER_AREA)


def extract(model: UPAL, rgb: np.ndarray) -> dict[str, torch.Tensor]:
    """The timed call: image array to tensor, then the release's points + lines extraction."""
    image = torch.from_numpy(rgb).permute(2, 0, 1).float().div_(255.0)
    return model.extract(image)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--image", required=True, help="input image (any size; resized per --sizes)")
    ap.add_argument("--repeats", type=int, default=5, help="timed calls per size (median)")
    ap.add_argument("--sizes", nargs="+", default=["800x800", "1536x1024", "640x427"])
    ap.add_argument("--max-keypoints", type=int, default=2048)
    ap.add_argument("--seed", type=int, default=0, help="seed of the random initialisation")
    args = ap.parse_args()

    torch.manual_seed(args.seed)
    # Built directly: random weights, nothing downloaded. eval() makes BatchNorm use its
    # (initial) running statistics, as with a loaded checkpoint.
    model = UPAL(max_num_keypoints=args.max_keypoints).eval()
    log(
        f"upal {__import__('upal').__version__}, torch {torch.__version__}, "
        f"{torch.get_num_threads()} threads, device cpu, fp32, random weights"
    )

    results: dict[str, float] = {}
    for text in args.sizes:
        w, h = parse_size(text)
        rgb = np.ascontiguousarray(load_rgb(args.image, (w, h)))
        ms = timeit(lambda rgb=rgb: extract(model, rgb), args.repeats)
        out = extract(model, rgb)  # one more call, only for the log below
        log(
            f"{w}x{h}: {ms:.1f} ms (median of {args.repeats}), "
            f"{len(out['keypoints'])} keypoints, {len(out['lines'])} lines"
        )
        results[f"{w}x{h}"] = round(ms, 2)

    print(json.dumps(results))


if __name__ == "__main__":
    main()
