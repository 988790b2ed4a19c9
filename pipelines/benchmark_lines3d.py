"""plloc's 3D lines against LIMAP 2.0's on the same split, in one run.

    python -m pipelines.benchmark_lines3d [--scenes fountain castle] [--out /tmp/plloc_bl3d]
        [--limap-python PATH] [--all-views]

Per scene (GT cameras, map from the even-indexed views, the odd ones held out and judged
by ``plloc.evaluation_lines3d``):
* plloc: ``triangulate_scene`` from scratch (extraction included), embedded model;
* LIMAP 2.0, LSD + exhaustive pairing (its descriptor-free line matching), default options
  (``python -m pipelines.limap_runner`` in LIMAP's own venv);
* LIMAP 2.0 on plloc's 2D lines and line matches (LIMAP's scoring and filters on plloc's inputs).
``--all-views`` also times plloc and LIMAP (LSD + exhaustive) on every view of the scene.

LIMAP needs its own venv (pylimap pins pycolmap 4.2.0): ``--limap-python`` points at its
interpreter; without it the script creates one in ``~/.cache/plloc/venvs/limap``
(``pip install pylimap pytlsd``, from the package index). This is a benchmark, not a test.
"""

from __future__ import annotations

import argparse
import shutil
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pycolmap

import plloc
from pipelines.common import REPO, parse
from pipelines.evaluate_lines3d import held_out_views, scene_root
from plloc.datasets.sevenscenes import reference_model
from plloc.evaluation_lines3d import evaluate_held_out, near_ray_fraction
from plloc.io import FeatureFile, MatchFile
from plloc.mapping.colmap import pose_matrix
from plloc.mapping.export import read_tracks
from plloc.mapping.triangulation import triangulate_scene
from plloc.pairs import read_pairs
from plloc.runtime import cache_dir


def limap_python(given: str | None) -> Path:
    if given:
        return Path(given)
    venv = cache_dir() / "venvs" / "limap"
    py = venv / "bin" / "python"
    if not py.is_file():
        print(f"Creating LIMAP's venv in {venv} (pip install pylimap pytlsd) ...", flush=True)
        subprocess.run([sys.executable, "-m", "venv", str(venv)], check=True)
        subprocess.run([str(py), "-m", "pip", "install", "-q", "pylimap", "pytlsd"], check=True)
    return py


def run_limap(py: Path, images: Path, model: Path, out: Path, lines_npz: Path | None = None) -> dict:
    cmd = [
        str(py),
        "-m",
        "pipelines.limap_runner",
        "--images",
        str(images),
        "--model",
        str(model),
        "--out",
        str(out),
    ]
    if lines_npz is not None:
        cmd += ["--lines-npz", str(lines_npz)]
    t0 = time.perf_counter()
    proc = subprocess.run(cmd, capture_output=True, text=True, cwd=REPO)
    secs = time.perf_counter() - t0
    if proc.returncode != 0:
        raise RuntimeError(f"LIMAP runner failed:\n{proc.stdout[-2000:]}\n{proc.stderr[-2000:]}")
    z = np.load(out, allow_pickle=False)
    names = [str(n) for n in z["image_names"]]
    off, sup = z["track_offsets"], z["supports"]
    tracks = [[names[i] for i, _ in sup[off[k] : off[k + 1]]] for k in range(len(off) - 1)]
    return {"segments": z["segments"].reshape(-1, 2, 3), "track_images": tracks, "seconds": secs}


def plloc_inputs_npz(map_dir: Path, names: list[str], out: Path) -> Path:
    """plloc's 2D lines and line matches of a map, in the runner's npz layout."""
    arrays = {"names": np.array(names)}
    idx = {n: k for k, n in enumerate(names)}
    with FeatureFile(map_dir / "features.h5") as ff, MatchFile(map_dir / "matches.h5") as mf:
        for n in names:
            arrays[f"lines_{idx[n]}"] = ff.read(n).lines.astype(np.float64)
        for a, b in read_pairs(map_dir / "pairs.txt"):
            m = mf.get(a, b)
            arrays[f"matches_{idx[a]}_{idx[b]}"] = m.line_matches.astype(np.int64)
    np.savez(out, **arrays)
    return out


def evaluate(segs, track_images, centers, views) -> dict:
    ev = evaluate_held_out(segs, views)
    ev["near_ray"] = near_ray_fraction(segs, [np.array([centers[n] for n in t]) for t in track_images])
    return ev


def scene(name: str, args, py: Path, model) -> None:
    root = scene_root(name)
    images = root / "images"
    rec = pycolmap.Reconstruction(str(root / "sparse_gt"))
    by_name = {im.name: im for im in rec.images.values()}
    names = sorted(by_name)
    even, odd = names[::2], names[1::2]
    cam = rec.cameras[by_name[names[0]].camera_id]
    camera = {"model": cam.model.name, "width": cam.width, "height": cam.height, "params": list(cam.params)}
    centers = {n: by_name[n].projection_center() for n in names}
    out = args.out / name
    shutil.rmtree(out, ignore_errors=True)
    ref = out / "reference_even"
    reference_model({n: pose_matrix(by_name[n]) for n in even}, camera, ref)
    views = held_out_views(rec, images, odd)
    rows = {}

    t0 = time.perf_counter()
    triangulate_scene(images, ref, out / "plloc", model=model)
    secs = time.perf_counter() - t0
    tracks, tnames, _ = read_tracks(out / "plloc" / "lines.h5")
    segs = np.array([t.segment for t in tracks]).reshape(-1, 2, 3)
    rows["plloc (default)"] = evaluate(
        segs, [[tnames[i] for i, _ in t.supports] for t in tracks], centers, views
    )
    rows["plloc (default)"]["seconds"] = secs

    r = run_limap(py, images, ref, out / "limap_lsd.npz")
    rows["LIMAP 2.0 (LSD + exhaustive)"] = evaluate(r["segments"], r["track_images"], centers, views)
    rows["LIMAP 2.0 (LSD + exhaustive)"]["seconds"] = r["seconds"]

    npz = plloc_inputs_npz(out / "plloc", even, out / "plloc_lines.npz")
    r = run_limap(py, images, ref, out / "limap_plloc.npz", lines_npz=npz)
    rows["LIMAP 2.0 on plloc's lines"] = evaluate(r["segments"], r["track_images"], centers, views)
    rows["LIMAP 2.0 on plloc's lines"]["seconds"] = r["seconds"]

    print(f"\n{name}: map = {len(even)} even views, judged in the {len(odd)} odd views")
    print(
        f"{'method':<32}{'lines':>7}{'visible':>9}{'confirmed':>11}{'precision':>11}"
        f"{'near-ray':>10}{'time s':>9}"
    )
    for k, v in rows.items():
        print(
            f"{k:<32}{v['lines']:>7}{v['visible']:>9}{v['confirmed']:>11}{v['precision']:>11.3f}"
            f"{v['near_ray']:>10.3f}{v['seconds']:>9.1f}"
        )
    lim = rows["LIMAP 2.0 (LSD + exhaustive)"]["confirmed"]
    print(f"plloc confirmed / LIMAP confirmed: {rows['plloc (default)']['confirmed'] / max(lim, 1):.2f}x")

    if args.all_views:
        ref_all = out / "reference_all"
        reference_model({n: pose_matrix(by_name[n]) for n in names}, camera, ref_all)
        t0 = time.perf_counter()
        triangulate_scene(images, ref_all, out / "plloc_all", model=model)
        t_plloc = time.perf_counter() - t0
        r = run_limap(py, images, ref_all, out / "limap_all.npz")
        n_plloc = len(read_tracks(out / "plloc_all" / "lines.h5")[0])
        print(
            f"all {len(names)} views: plloc triangulate {t_plloc:.1f} s "
            f"({n_plloc} lines, extraction included), "
            f"LIMAP LSD + exhaustive {r['seconds']:.1f} s ({len(r['segments'])} lines); "
            f"ratio {t_plloc / r['seconds']:.2f}"
        )


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--scenes", nargs="+", default=["fountain", "castle"])
    ap.add_argument("--out", type=Path, default=Path("/tmp/plloc_bl3d"))
    ap.add_argument("--limap-python", default=None, help="python of a venv with pylimap and pytlsd")
    ap.add_argument("--all-views", action="store_true")
    ap.add_argument("--weights", default=None)
    args = parse(ap)
    py = limap_python(args.limap_python)
    model = plloc.load_model(args.weights, max_keypoints=2048)
    for name in args.scenes:
        scene(name, args, py, model)


if __name__ == "__main__":
    main()
