"""Extraction benchmark: plloc against OpenCV SIFT + LSD (and the official UPAL release), one run.

    python -m pipelines.benchmark_extraction [--repeats 7] [--weights upal fast] [--upal-python PATH]
        [--load] [--sizes 800x800 1536x1024 640x427]

On fountain-P11 image 0 resized to each size (INTER_AREA): plloc's full extraction with each
of ``--weights`` (default: the two embedded models, upal and fast), interleaved with OpenCV in
every repeat (2048 keypoints: network, DKD, DF-mode lines, SDDH descriptors) with its
per-stage milliseconds (``Extractor.extract(timings=...)``), OpenCV SIFT (2048 features) +
OpenCV LSD on the same image, and their ratio; lines alone (plloc's DF mode on the learned
DF, classical mode, OpenCV LSD) at 800 px; the network in fp32 and bf16; the peak memory of
an extraction at the largest size (a fresh process). ``--upal-python`` times the official
UPAL release (``upal`` + ``points-lsd``, random weights, fp32) in its own venv through
``pipelines/upal_runner.py``. ``--load`` repeats the plloc / OpenCV rows while one other
CPU-bound process runs (a busy loop) and prints each one's slowdown. Medians of
``--repeats`` after a warm-up. The process is set up as the ``plloc`` command sets it up
(``plloc.runtime``: OpenMP's passive wait policy, huge-page malloc). Run it on an idle machine.
"""

from __future__ import annotations

import argparse
import json
import statistics
import subprocess
import sys
import time
from pathlib import Path

import cv2
import numpy as np

from pipelines.common import REPO, data_path, parse, timeit


def image_path() -> Path:
    return data_path("multiview", "fountain-P11", "images", "0000.jpg")


def load_image(size: tuple[int, int]) -> np.ndarray:
    if image_path().is_file():
        img = cv2.cvtColor(cv2.imread(str(image_path())), cv2.COLOR_BGR2RGB)
    else:
        from plloc.sample import sample_image

        img = sample_image(1536, 1024)
    return cv2.resize(img, size, interpolation=cv2.INTER_AREA)


def opencv_fn(img: np.ndarray):
    grey = cv2.cvtColor(img, cv2.COLOR_RGB2GRAY)
    sift, lsd = cv2.SIFT_create(2048), cv2.createLineSegmentDetector()
    return lambda: (sift.detectAndCompute(grey, None), lsd.detect(grey))


def plloc_rows(model, sizes, repeats: int) -> dict:
    rows = {}
    for w, h in sizes:
        img = load_image((w, h))
        t_pl = timeit(lambda img=img: model.extract(img), repeats)
        stages: dict[str, list[float]] = {}
        for _ in range(repeats):
            d: dict = {}
            model.extract(img, timings=d)
            for k, v in d.items():
                stages.setdefault(k, []).append(v)
        t_cv = timeit(opencv_fn(img), repeats)
        f = model.extract(img)
        rows[f"{w}x{h}"] = {
            "plloc_ms": t_pl,
            "opencv_ms": t_cv,
            "stages": {k: statistics.median(v) for k, v in stages.items()},
            "keypoints": len(f.keypoints),
            "lines": len(f.lines),
        }
    return rows


def interleaved_rows(models: dict, sizes, repeats: int) -> dict:
    """{(model name, size): row}: each repeat times every model and then OpenCV on the same
    image, one after another, so a change in the machine's load reaches all of them alike;
    medians of ``repeats`` after one warm-up of each."""
    rows = {}
    for w, h in sizes:
        img = load_image((w, h))
        cv = opencv_fn(img)
        cv()
        for m in models.values():
            m.extract(img)
        times = {name: [] for name in models}
        stages = {name: {} for name in models}
        t_cv = []
        for _ in range(repeats):
            for name, m in models.items():
                d: dict = {}
                t = time.perf_counter()
                m.extract(img, timings=d)
                times[name].append((time.perf_counter() - t) * 1e3)
                for k, v in d.items():
                    stages[name].setdefault(k, []).append(v)
            t = time.perf_counter()
            cv()
            t_cv.append((time.perf_counter() - t) * 1e3)
        for name, m in models.items():
            f = m.extract(img)
            rows[(name, f"{w}x{h}")] = {
                "plloc_ms": statistics.median(times[name]),
                "opencv_ms": statistics.median(t_cv),
                "stages": {k: statistics.median(v) for k, v in stages[name].items()},
                "keypoints": len(f.keypoints),
                "lines": len(f.lines),
            }
    return rows


def peak_memory(size: str, weights) -> float:
    """Max RSS (MB) of a fresh process that extracts one image of ``size``."""
    code = (
        "import resource, cv2; import pipelines.benchmark_extraction as b, plloc;"
        f"m = plloc.load_model({weights!r}); w, h = map(int, {size!r}.split('x'));"
        "m.extract(b.load_image((w, h)));"
        "print(resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024)"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True, cwd=REPO)
    return float(out.stdout.strip().splitlines()[-1])


def upal_rows(python: str, sizes, repeats: int) -> dict:
    out = subprocess.run(
        [
            python,
            "-m",
            "pipelines.upal_runner",
            "--image",
            str(image_path()),
            "--repeats",
            str(repeats),
            "--sizes",
            *[f"{w}x{h}" for w, h in sizes],
        ],
        capture_output=True,
        text=True,
        cwd=REPO,
    )
    if out.returncode != 0:
        print(f"official UPAL timing failed:\n{out.stderr[-1500:]}")
        return {}
    return json.loads(out.stdout.strip().splitlines()[-1])


def main() -> None:
    # the process as the CLI sets it up: plloc first (OpenMP threads sleep when they wait;
    # this must happen before torch loads), then huge-page malloc (a re-exec, as the CLI does)
    import plloc.runtime

    plloc.runtime.reexec_with_hugepages()
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--repeats", type=int, default=7)
    ap.add_argument(
        "--weights", nargs="+", default=["upal", "fast"],
        help="models timed side by side (embedded names or checkpoint files); the first one is the "
        "model of the lines-alone, network-alone and memory rows",
    )  # fmt: skip
    ap.add_argument("--sizes", nargs="+", default=["800x800", "1536x1024", "640x427"])
    ap.add_argument("--upal-python", default=None, help="python of a venv with upal + points-lsd")
    ap.add_argument("--load", action="store_true", help="also under one competing CPU-bound process")
    args = parse(ap)
    import torch

    from plloc.extractor import cpu_has_native_bf16, cpu_supports_bf16, load_model
    from plloc.lines import detect_lines
    from plloc.models import upal as U
    from plloc.models.upal import UPAL

    sizes = [tuple(int(v) for v in s.split("x")) for s in args.sizes]
    models = {str(w): load_model(w, max_keypoints=2048) for w in args.weights}
    model = next(iter(models.values()))
    rows = interleaved_rows(models, sizes, args.repeats)
    upal = upal_rows(args.upal_python, sizes, max(3, args.repeats // 2)) if args.upal_python else {}

    print(f"\nplloc extraction benchmark: fountain-P11 image 0, {torch.get_num_threads()} threads, "
          f"bf16={model.use_bf16}, interleaved medians of {args.repeats}\n")  # fmt: skip
    head = f"| {'model':<8} | {'image':<10} | {'plloc ms':>9} | {'SIFT-2048 + LSD ms':>18} | {'ratio':>6} |"
    if upal:
        head += f" {'official UPAL ms':>16} | {'UPAL / plloc':>12} |"
    print(head)
    for (name, key), r in rows.items():
        ratio = r["plloc_ms"] / r["opencv_ms"]
        line = f"| {name:<8} | {key:<10} | {r['plloc_ms']:9.0f} | {r['opencv_ms']:18.0f} | {ratio:6.2f} |"
        if upal and key in upal:
            line += f" {upal[key]:16.0f} | {upal[key] / r['plloc_ms']:12.2f} |"
        print(line)
    print("\nper stage (ms): " + ", ".join(f"{n} {k}" for n, k in rows))
    stage_names = list(next(iter(rows.values()))["stages"])
    for s in stage_names:
        print(f"  {s:<12}" + "".join(f"{r['stages'].get(s, 0.0):>14.1f}" for r in rows.values()))
    print("  keypoints / lines: " + ", ".join(f"{r['keypoints']} / {r['lines']}" for r in rows.values()))

    # lines alone at 800 px, and the network alone
    img = load_image((800, 532))
    grey = cv2.cvtColor(img, cv2.COLOR_RGB2GRAY)
    lsd = cv2.createLineSegmentDetector()
    t_cv = timeit(lambda: lsd.detect(grey), args.repeats)
    t_cl = timeit(lambda: detect_lines(grey), args.repeats)
    learned = torch.from_numpy(model.extract(img, max_lines=0).distance_field)
    grey_t = torch.from_numpy(grey).float() / 255.0
    t_df = timeit(lambda: detect_lines(grey_t, learned), args.repeats)
    print(f"\nlines at 800x532: OpenCV LSD {t_cv:.1f} ms; plloc DF mode {t_df:.1f} ms ({t_df / t_cv:.2f}x); "
          f"plloc classical {t_cl:.1f} ms ({t_cl / t_cv:.2f}x)")  # fmt: skip
    net = UPAL().eval()
    x = torch.rand(1, 3, 800, 800)
    with torch.inference_mode():
        U.FUSED_NORMALIZE = False  # the plain path: torch's upsampling, concatenation, division
        try:
            t32 = timeit(lambda: net.forward_dense(x), max(3, args.repeats // 2))
        finally:
            U.FUSED_NORMALIZE = True
        msg = f"network forward 800x800 (random init): fp32 unfused NCHW {t32:.0f} ms"
        fused = net.fused().to(memory_format=torch.channels_last)
        xc = x.contiguous(memory_format=torch.channels_last)
        tf = timeit(lambda: fused.forward_dense(xc), max(3, args.repeats // 2))
        msg += f"; fp32 channels_last + BN folding {tf:.0f} ms ({t32 / tf:.1f}x faster)"
        if cpu_supports_bf16():
            with torch.autocast("cpu", dtype=torch.bfloat16):
                t16 = timeit(lambda: fused.forward_dense(xc), args.repeats)
            kind = "native" if cpu_has_native_bf16() else "emulated: no BF16 hardware"
            msg += f"; bf16 ({kind}) {t16:.0f} ms ({t32 / t16:.1f}x faster)"
    print(msg)
    # the fp32 floor: the distance-field head against this CPU's measured GEMM peak
    with torch.inference_mode():
        a, b = torch.randn(4096, 4096), torch.randn(4096, 4096)
        peak = 2 * 4096**3 / (timeit(lambda: a @ b, 3) / 1000) / 1e9
        fn = fused.forward_dense(xc).features
        t_head = timeit(lambda: fused.distance_field_branch(fn), max(3, args.repeats // 2))
    macs = 800 * 800 * sum(m.weight[0].numel() * m.out_channels for m in fused.distance_field_branch
                           if isinstance(m, torch.nn.Conv2d))  # fmt: skip
    print(
        f"fp32 floor at 800x800: distance-field head {macs / 1e9:.1f} GMAC in {t_head:.0f} ms = "
        f"{2 * macs / t_head / 1e6:.0f} GFLOP/s; fp32 GEMM peak {peak:.0f} GFLOP/s "
        f"(the head alone needs >= {2 * macs / peak / 1e6:.0f} ms at that peak)"
    )
    big = max(args.sizes, key=lambda s: np.prod([int(v) for v in s.split("x")]))
    for w in args.weights:
        mb = peak_memory(big, w)
        print(f"peak memory of one extraction at {big} with {w} (fresh process): {mb:.0f} MB")

    if args.load:
        hog = subprocess.Popen([sys.executable, "-c", "while True: pass"])
        try:
            time.sleep(1.0)
            loaded = plloc_rows(model, sizes[:1], args.repeats)
            rows = {k: r for (_, k), r in list(rows.items())[:1]}
        finally:
            hog.kill()
        key = next(iter(loaded))
        sp = loaded[key]["plloc_ms"] / rows[key]["plloc_ms"]
        so = loaded[key]["opencv_ms"] / rows[key]["opencv_ms"]
        print(f"\nunder one competing CPU-bound process at {key}: plloc {loaded[key]['plloc_ms']:.0f} ms "
              f"({sp:.2f}x slower), OpenCV {loaded[key]['opencv_ms']:.0f} ms ({so:.2f}x); "
              f"bar <= OpenCV's + 0.5: {'met' if sp <= so + 0.5 else 'not met'}")  # fmt: skip


if __name__ == "__main__":
    main()
