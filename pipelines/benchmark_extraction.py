"""Extraction benchmark: network, fast LSD, classical LSD and OpenCV LSD, one run.

    python pipelines/benchmark_extraction.py [--image PATH] [--repeats 7] [--weights W]

Times on the boat image resized to 800 px long side (default image:
../shared/data/homography/boat/img1.png, falling back to plloc's generated sample):
network forward (fp32, bf16), lines in DF mode (preprocessing + growing) on a distance
field rasterised from OpenCV's segments and on the trained model's own DF (embedded
weights, or --weights), lines in classical mode, OpenCV's LSD, and the full extraction
(network + DKD + SDDH + DF-mode lines + endpoint descriptors) at 800x800 with the trained
model. Prints a table of medians, the ratios
against OpenCV measured in the same run, and the process's peak memory.
"""

from __future__ import annotations

import argparse
import resource
import statistics
import time
from pathlib import Path

import cv2
import torch

from plloc.extractor import Extractor, cpu_supports_bf16, load_model
from plloc.lines import detect_lines, distance_field_from_segments
from plloc.models.upal import UPAL
from plloc.sample import sample_image

DEFAULT_IMAGE = Path(__file__).resolve().parents[2] / "shared/data/homography/boat/img1.png"


def timeit(fn, repeats: int) -> float:
    fn()  # warm-up (numba compilation, oneDNN kernels)
    times = []
    for _ in range(repeats):
        t = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t)
    return statistics.median(times) * 1e3


class SyntheticDFNet(UPAL):
    """UPAL whose DF output is replaced by a given field after the real forward pass."""

    df: torch.Tensor

    def forward_dense(self, image):
        out = super().forward_dense(image)
        out.distance_field = self.df.to(out.heatmap)[None, None]
        return out


def main() -> None:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--image", type=Path, default=DEFAULT_IMAGE)
    parser.add_argument("--repeats", type=int, default=7)
    parser.add_argument("--weights", default=None, help="model for the learned-DF rows (default: embedded)")
    args = parser.parse_args()
    torch.manual_seed(0)
    if args.image.is_file():
        rgb = cv2.cvtColor(cv2.imread(str(args.image)), cv2.COLOR_BGR2RGB)
        source = args.image.name
    else:
        rgb, source = sample_image(850, 680), "generated sample"
    h, w = rgb.shape[:2]
    s = 800 / max(h, w)
    rgb = cv2.resize(rgb, (round(w * s), round(h * s)), interpolation=cv2.INTER_AREA)
    grey = cv2.cvtColor(rgb, cv2.COLOR_RGB2GRAY)
    h, w = grey.shape
    lsd = cv2.createLineSegmentDetector()
    cv_segments = lsd.detect(grey)[0].reshape(-1, 2, 2)
    df = distance_field_from_segments(grey.shape, cv_segments)
    grey_t, df_t = torch.from_numpy(grey).float() / 255.0, torch.from_numpy(df)

    rows = []
    t_cv = timeit(lambda: lsd.detect(grey), args.repeats)
    rows.append(("OpenCV LSD", t_cv, f"{len(cv_segments)} segments"))
    t_cl = timeit(lambda: detect_lines(grey), args.repeats)
    rows.append(("plloc classical LSD", t_cl, f"{len(detect_lines(grey)[0])} segments"))
    t_df = timeit(lambda: detect_lines(grey_t, df_t), args.repeats)
    rows.append(("plloc fast LSD, rasterised DF", t_df, f"{len(detect_lines(grey_t, df_t)[0])} segments"))
    trained = None
    try:
        trained = load_model(args.weights, device="cpu")
    except FileNotFoundError:
        print("No trained weights: learned-DF rows skipped (pass --weights).")
    if trained is not None and trained.has_distance_field:
        learned = torch.from_numpy(trained.extract(rgb, max_lines=0).distance_field)
        t_df = timeit(lambda: detect_lines(grey_t, learned), args.repeats)
        rows.append(("plloc fast LSD, learned DF", t_df, f"{len(detect_lines(grey_t, learned)[0])} segments"))

    net = UPAL().eval()
    x = torch.from_numpy(rgb).permute(2, 0, 1)[None].float() / 255
    with torch.inference_mode():
        t32 = timeit(lambda: net.forward_dense(x), max(3, args.repeats // 2))
        rows.append((f"network forward fp32 {w}x{h}", t32, "random init (same cost)"))
        if cpu_supports_bf16():
            netc = UPAL().eval().to(memory_format=torch.channels_last)
            xc = x.contiguous(memory_format=torch.channels_last)
            with torch.autocast("cpu", dtype=torch.bfloat16):
                t16 = timeit(lambda: netc.forward_dense(xc), args.repeats)
            rows.append((f"network forward bf16 {w}x{h}", t16, "autocast + channels_last"))

    sq = cv2.resize(rgb, (800, 800), interpolation=cv2.INTER_AREA)
    sq_grey = cv2.cvtColor(sq, cv2.COLOR_RGB2GRAY)
    full_net = SyntheticDFNet().eval()
    full_net.df = torch.from_numpy(
        distance_field_from_segments(sq_grey.shape, lsd.detect(sq_grey)[0].reshape(-1, 2, 2))
    )
    model = (
        trained if trained is not None and trained.has_distance_field else Extractor(full_net, device="cpu")
    )
    t_full = timeit(lambda: model.extract(sq), args.repeats)
    f = model.extract(sq)
    rows.append(
        (
            f"full extraction 800x800 ({'trained' if model is trained else 'rasterised DF'})",
            t_full,
            f"{len(f.keypoints)} kpts, {len(f.lines)} lines, bf16={model.use_bf16}",
        )
    )

    peak_mb = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
    print(
        f"\nplloc extraction benchmark: {source} at {w}x{h}, "
        f"{torch.get_num_threads()} threads, median of {args.repeats}\n"
    )
    print(f"| {'step':<34} | {'ms':>8} | {'x OpenCV LSD':>12} | notes")
    print(f"|{'-' * 36}|{'-' * 10}|{'-' * 14}|------")
    for name, ms, note in rows:
        print(f"| {name:<34} | {ms:8.1f} | {ms / t_cv:12.2f} | {note}")
    print(f"\npeak memory (process max RSS): {peak_mb:.0f} MB")
    print(
        f"bars: DF-mode lines <= 0.5x OpenCV: {t_df / t_cv:.2f}x; classical <= 1.5x: {t_cl / t_cv:.2f}x; "
        f"full extraction <= 1000 ms: {t_full:.0f} ms"
    )


if __name__ == "__main__":
    main()
