"""How plloc's unknown-pose pipeline grows with the number of images.

    python -m pipelines.benchmark_scale [--sizes 25 50 100 200] [--out /tmp/plloc_scale] [--fountain]
        [--skip-sfm]

For each size, a synthetic collection of that many 640 x 480 views of plloc's generated
room (``plloc.synthetic``; one camera path, so neighbouring views overlap) goes through the
stages of ``plloc reconstruct`` in a fresh process: extraction, retrieval pairs (VLAD,
``--num-matched`` per image; the default once exhaustive pairing costs more per image), matching, and COLMAP's
incremental SfM + 3D lines. Printed per size: seconds per stage, seconds per image of
extraction + matching (which must stay flat: fixed pairs per image), and the process's peak
memory after extraction, after matching and at the end. ``--fountain`` adds fountain-P11
(11 images, 1536 x 1024).
"""

from __future__ import annotations

import argparse
import json
import resource
import shutil
import subprocess
import sys
import time
from pathlib import Path

from pipelines.common import data_path, parse


def rss_mb() -> float:
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024


def write_collection(root: Path, n: int) -> Path:
    import cv2

    from plloc.synthetic import DEFAULT_K, camera_path, make_scene, render

    img_dir = root / "images"
    if img_dir.is_dir() and len(list(img_dir.glob("*.png"))) == n:
        return img_dir
    img_dir.mkdir(parents=True, exist_ok=True)
    scene = make_scene(0)
    for k, (R, t) in enumerate(camera_path(n, 0, radius=1.2)):
        img, _ = render(scene, DEFAULT_K, R, t, 640, 480)
        cv2.imwrite(str(img_dir / f"view_{k:04d}.png"), cv2.cvtColor(img, cv2.COLOR_RGB2BGR))
    return img_dir


def run_one(images: Path, out: Path, num_matched: int, sfm: bool = True) -> dict:
    """The stages of ``plloc reconstruct`` with their times and peak memory."""
    import plloc
    from plloc import extract, match
    from plloc.io import FeatureFile
    from plloc.mapping.reconstruction import auto_pairs_exhaustive, reconstruct
    from plloc.pairs import exhaustive_pairs, retrieval_pairs, write_pairs

    row = {}
    model = plloc.load_model(max_keypoints=2048)
    names = extract.list_image_files(images)
    t = time.perf_counter()
    feats = extract.run(model, images, out / "features.h5", names=names)
    row["extract_s"], row["rss_extract_mb"] = time.perf_counter() - t, rss_mb()
    t = time.perf_counter()
    with FeatureFile(feats) as ff:
        desc = {n: ff.read(n).descriptors for n in names}
    exhaustive = auto_pairs_exhaustive(len(names), num_matched)
    pairs = exhaustive_pairs(names) if exhaustive else retrieval_pairs(desc, num_matched)
    write_pairs(out / "pairs.txt", pairs)
    row["pairs_s"], row["pairs"] = time.perf_counter() - t, len(pairs)
    t = time.perf_counter()
    match.run(feats, pairs, out / "matches.h5")
    row["match_s"], row["rss_match_mb"] = time.perf_counter() - t, rss_mb()
    row["images"] = len(names)
    if not sfm:
        row.update(sfm_lines_s=float("nan"), rss_sfm_mb=rss_mb(), registered=-1, line_tracks=-1)
        return row
    t = time.perf_counter()
    res = reconstruct(images, out, model=model, camera_model="PINHOLE", camera_params=[525, 525, 320, 240],
                      camera_mode="single", num_matched=num_matched)  # fmt: skip
    row["sfm_lines_s"], row["rss_sfm_mb"] = time.perf_counter() - t, rss_mb()
    row["registered"] = res.reconstruction.num_reg_images()
    row["line_tracks"] = len(res.line_tracks)
    return row


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--sizes", type=int, nargs="+", default=[25, 50, 100, 200])
    ap.add_argument("--out", type=Path, default=Path("/tmp/plloc_scale"))
    ap.add_argument("--num-matched", type=int, default=20)
    ap.add_argument("--fountain", action="store_true")
    ap.add_argument("--workers", type=int, default=0, help="also time extract + match with N Ray workers")
    ap.add_argument("--skip-sfm", action="store_true", help="extraction, pairs and matching only")
    ap.add_argument("--child", nargs=2, default=None, help=argparse.SUPPRESS)  # images out
    args = parse(ap)
    if args.child:  # one size, in its own process (clean peak-memory figures)
        row = run_one(Path(args.child[0]), Path(args.child[1]), args.num_matched, not args.skip_sfm)
        print(json.dumps(row))
        return
    jobs = []
    for n in args.sizes:
        jobs.append(
            (f"synthetic {n}", write_collection(args.out / f"synthetic_{n}", n), args.out / f"run_{n}")
        )
    if args.fountain:
        jobs.append(
            ("fountain-P11", data_path("multiview", "fountain-P11", "images"), args.out / "run_fountain")
        )
    print(f"{'collection':<16}{'images':>7}{'pairs':>7}{'extract s':>10}{'match s':>9}{'(e+m)/img s':>12}"
          f"{'SfM+lines s':>12}{'registered':>11}{'peak MB e / m / all':>21}")  # fmt: skip
    for label, images, out in jobs:
        shutil.rmtree(out, ignore_errors=True)
        out.mkdir(parents=True)
        cmd = [
            sys.executable,
            __file__,
            "--child",
            str(images),
            str(out),
            "--num-matched",
            str(args.num_matched),
            *(["--skip-sfm"] if args.skip_sfm else []),
        ]
        proc = subprocess.run(cmd, capture_output=True, text=True)
        if proc.returncode != 0:
            print(f"{label}: failed\n{proc.stderr[-2000:]}")
            continue
        r = json.loads(proc.stdout.strip().splitlines()[-1])
        per = (r["extract_s"] + r["match_s"]) / r["images"]
        peaks = " / ".join(f"{r[k]:.0f}" for k in ("rss_extract_mb", "rss_match_mb", "rss_sfm_mb"))
        print(
            f"{label:<16}{r['images']:>7}{r['pairs']:>7}{r['extract_s']:>10.1f}{r['match_s']:>9.1f}{per:>12.3f}"
            f"{r['sfm_lines_s']:>12.1f}{r['registered']:>11}{peaks:>21}",
            flush=True,
        )
    if args.workers:
        workers_check(args.out, args.workers)


def workers_check(out: Path, workers: int) -> None:
    """``plloc extract`` + ``plloc match`` (retrieval pairs) on 50 views: one process vs
    ``--workers N`` (a local Ray instance; its start-up included)."""
    images = write_collection(out / "synthetic_50", 50)
    pairs = out / "w_pairs.txt"
    times = {}
    for label, extra in (("one process", []), (f"{workers} Ray workers", ["--workers", str(workers)])):
        d = out / f"w_{len(extra)}"
        shutil.rmtree(d, ignore_errors=True)
        t = time.perf_counter()
        subprocess.run([sys.executable, "-m", "plloc", "extract", str(images), "-o", str(d / "f.h5"), *extra],
                       check=True, capture_output=True)  # fmt: skip
        if not pairs.is_file():
            cmd = [sys.executable, "-m", "plloc", "pairs", "--features", str(d / "f.h5"), "--retrieval", "20"]
            subprocess.run([*cmd, "-o", str(pairs)], check=True, capture_output=True)
        subprocess.run([sys.executable, "-m", "plloc", "match", str(d / "f.h5"), "--pairs", str(pairs), "-o",
                        str(d / "m.h5"), *extra], check=True, capture_output=True)  # fmt: skip
        times[label] = time.perf_counter() - t
    base = times["one process"]
    print(
        "\nextract + match of 50 views: "
        + ", ".join(f"{k} {v:.1f} s ({v / base:.2f}x)" for k, v in times.items())
    )


if __name__ == "__main__":
    main()
