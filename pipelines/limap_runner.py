"""LIMAP 2.0 known-pose 3D line triangulation, as a reference for plloc's 3D lines.

This is a standalone script for LIMAP's own virtual environment (package ``pylimap``
2.0.0, imported as ``limap``, with ``pycolmap`` 4.2.0). It needs neither torch nor an
installed plloc (run from the repository root, it imports ``plloc.interop.limap`` from the
checkout), so that a benchmark can run it in a subprocess next to plloc's mapping and compare
the two sets of 3D lines on the same images and poses:

    /work/venvs/limap/bin/python -m pipelines.limap_runner \\
        --images DIR --model SPARSE_DIR --out OUT.npz \\
        [--lines-npz IN.npz] [--num-neighbors N] [--num-threads T]

``--model`` is a COLMAP model (text or binary) with the cameras and the known poses
(``cam_from_world``) of the map images; image names are relative to ``--images``. No 3D
points are needed (if the model has some, LIMAP's point-assisted triangulation uses them,
as it does by default).

Two modes, both with LIMAP's default ``GlobalLineTriangulationOptions`` and no weights
to download (everything here runs offline):

* default: LIMAP's LSD detector (``pytlsd``; at most the 3000 longest segments per image,
  as LIMAP's own detection step keeps) on every model image, then LIMAP's descriptor-free
  exhaustive pairing: each 2D line is paired with every line of the neighbouring images
  (every other image, or the ``--num-neighbors`` nearest cameras by centre distance) and
  LIMAP's global line triangulation scores and merges the proposals. pylimap 2.0.0 does
  not declare pytlsd as a dependency: install it in LIMAP's venv (``pip install pytlsd``).
* ``--lines-npz IN.npz``: 2D lines and line matches given by plloc. The npz holds
  ``names`` (image names), ``lines_{k}`` (L x 2 x 2 endpoints x, y for image index k, in
  COLMAP's pixel convention, which LIMAP 2.0 projects with too, so no shift) and
  ``matches_{i}_{j}`` (M x 2: line index in image i, line index in image j). They are
  imported into LIMAP's structure database and LIMAP triangulates from the imported
  matches only (its correspondence graph, no exhaustive pairing).

Without 3D points in the model and without LIMAP's vanishing-point groups (neither mode
computes them), LIMAP's point- and VP-assisted proposals are empty: only its epipolar
two-view proposals are made, then scored, merged and filtered as by default (a 3D line
needs 3 supporting images to pass the filters).

Output npz:
  ``segments``       T x 2 x 3 float64, the 3D segments (world frame);
  ``track_offsets``  T + 1 int64, track t is ``supports[track_offsets[t]:track_offsets[t+1]]``;
  ``supports``       S x 2 int32, (index into ``image_names``, 2D line index in that image);
                     the 2D line index is the row of ``lines_{k}`` in the second mode, and
                     the row of the image's block of ``lines2d`` (LSD output) in the first;
  ``image_names``    the image names (the npz's ``names`` in the second mode, the model's
                     images sorted by image id in the first);
  ``seconds_detect`` wall time of the 2D line detection (0 when the lines are given);
  ``seconds_triangulate`` wall time from creating LIMAP's structure database to the end of
                     the triangulation (database import included);
  ``lines2d``, ``lines2d_offsets``  the 2D lines used for each image of ``image_names``
                     (N x 2 x 2 float64 and len(image_names) + 1), so that supports of either
                     mode can be looked up.

A one-line summary (number of 3D lines, number seen in at least 3 images, times) is
printed at the end.
"""

from __future__ import annotations

import argparse
import sys
import tempfile
import time
from pathlib import Path

import limap.geometry
import limap.scene
import limap.sfm
import numpy as np
import pycolmap
from limap.image.line.register_detector import DetectorOptions, get_detector

# plloc's LIMAP glue needs only numpy, h5py and pycolmap: importable here without torch
from plloc.interop.limap import build_structure_db, collect_tracks

# ----------------------------------------------------------------------------- inputs


def load_posed_model(model_dir: Path) -> pycolmap.Reconstruction:
    """Read a COLMAP model (text or binary) and check that every image has a pose."""
    if not model_dir.is_dir():
        sys.exit(f"error: --model {model_dir} is not a folder")
    recon = pycolmap.Reconstruction(model_dir)
    if recon.num_images() == 0:
        sys.exit(f"error: the model in {model_dir} has no images")
    unposed = [im.name for im in recon.images.values() if not im.has_pose]
    if unposed:
        # LIMAP projects lines into every image that has a structure; an image without
        # a pose would make it fail, so insist on a fully posed model.
        sys.exit(f"error: {len(unposed)} model images have no pose, e.g. {unposed[0]}")
    for cam in recon.cameras.values():
        if not cam.is_undistorted():
            # LIMAP's own pipelines undistort images first; straight 2D lines only make
            # sense for undistorted cameras, so the result is approximate here.
            print(
                f"warning: camera {cam.camera_id} ({cam.model.name}) has distortion; "
                "LIMAP expects undistorted images",
                file=sys.stderr,
            )
    return recon


def detect_lsd_lines(
    recon: pycolmap.Reconstruction, image_dir: Path, image_ids: list[int]
) -> dict[int, np.ndarray]:
    """LIMAP's LSD detector on every image: {image_id: L x 2 x 2 float64 endpoints}."""
    try:
        detector = get_detector("lsd", DetectorOptions())
    except ImportError as exc:  # LIMAP's LSD wraps pytlsd, which pylimap does not require
        sys.exit(f"error: LIMAP's LSD detector needs pytlsd ({exc}); pip install pytlsd in LIMAP's venv")
    max_segs = DetectorOptions().base_options.max_num_2d_segs  # 3000, LIMAP's default
    lines = {}
    for image_id in image_ids:
        path = image_dir / recon.images[image_id].name
        if not path.is_file():
            sys.exit(f"error: image {path} not found")
        segs = detector.detect(path)  # N x 5: x1, y1, x2, y2, score
        # LIMAP's detection step keeps the longest max_num_2d_segs segments.
        segs, _ = detector.take_longest_k(segs, max_num_2d_segs=max_segs)
        lines[image_id] = np.asarray(segs[:, :4], dtype=np.float64).reshape(-1, 2, 2)
    return lines


def read_plloc_lines(
    npz_path: Path, recon: pycolmap.Reconstruction
) -> tuple[list[str], dict[int, np.ndarray], dict[tuple[int, int], np.ndarray]]:
    """Read plloc's 2D lines and line matches and map them onto the model's image ids.

    Returns the npz's image names (in its order), {image_id: L x 2 x 2 lines} for every
    model image (empty for model images the npz does not list) and
    {(image_id_a, image_id_b): M x 2 uint32} with image_id_a < image_id_b.
    """
    data = np.load(npz_path, allow_pickle=False)
    names = [str(n) for n in data["names"]]
    id_of_name = {im.name: image_id for image_id, im in recon.images.items()}
    missing = [n for n in names if n not in id_of_name]
    if missing:
        sys.exit(f"error: {len(missing)} npz images are not in the model, e.g. {missing[0]}")
    if len(set(names)) != len(names):
        sys.exit("error: the npz lists an image name twice")
    ids = [id_of_name[n] for n in names]

    lines = {image_id: np.zeros((0, 2, 2)) for image_id in recon.images}
    for k, image_id in enumerate(ids):
        key = f"lines_{k}"
        if key in data:
            arr = np.asarray(data[key], dtype=np.float64).reshape(-1, 2, 2)
            if not np.all(np.isfinite(arr)):
                sys.exit(f"error: {key} has non-finite endpoints")
            lines[image_id] = arr

    matches: dict[tuple[int, int], list[np.ndarray]] = {}
    for key in data.files:
        if not key.startswith("matches_"):
            continue
        try:
            i, j = (int(s) for s in key[len("matches_") :].split("_"))
        except ValueError:
            sys.exit(f"error: cannot read the image indices of {key}")
        if not (0 <= i < len(ids) and 0 <= j < len(ids)) or i == j:
            sys.exit(f"error: {key} names a bad image pair")
        m = np.asarray(data[key]).reshape(-1, 2).astype(np.int64)
        if m.size == 0:
            continue
        n_i, n_j = len(lines[ids[i]]), len(lines[ids[j]])
        if m.min() < 0 or m[:, 0].max() >= n_i or m[:, 1].max() >= n_j:
            sys.exit(f"error: {key} has line indices out of range ({n_i}, {n_j} lines)")
        # One entry per unordered pair, stored with the smaller image id first (the
        # database keeps one row per pair and would refuse a second write).
        a, b = ids[i], ids[j]
        if a > b:
            a, b, m = b, a, m[:, ::-1]
        matches.setdefault((a, b), []).append(m)
    merged = {pair: np.unique(np.concatenate(ms), axis=0).astype(np.uint32) for pair, ms in matches.items()}
    return names, lines, merged


def exhaustive_neighbors(
    recon: pycolmap.Reconstruction, image_ids: list[int], num_neighbors: int | None
) -> dict[int, list[int]]:
    """Images each image is exhaustively paired with (LIMAP's descriptor-free mode).

    Every other image, or the ``num_neighbors`` nearest cameras by centre distance. The
    nearest-camera lists are made symmetric: LIMAP builds the clustering edge of two
    lines only from the image with the smaller id, looking in that image's own list, so
    a pair listed on one side only would give proposals but lose its merging edges.
    """
    if num_neighbors is None or num_neighbors >= len(image_ids) - 1:
        return {i: [j for j in image_ids if j != i] for i in image_ids}
    if num_neighbors < 1:
        sys.exit("error: --num-neighbors must be at least 1")
    centers = np.array([recon.images[i].projection_center() for i in image_ids])
    dist = np.linalg.norm(centers[:, None, :] - centers[None, :, :], axis=-1)
    np.fill_diagonal(dist, np.inf)
    sets: dict[int, set[int]] = {i: set() for i in image_ids}
    for r, i in enumerate(image_ids):
        for c in np.argsort(dist[r], kind="stable")[:num_neighbors]:
            j = image_ids[int(c)]
            sets[i].add(j)
            sets[j].add(i)
    return {i: sorted(s) for i, s in sets.items()}


# ----------------------------------------------------------------------- triangulation


def triangulate(
    recon: pycolmap.Reconstruction,
    db_path: Path,
    neighbors: dict[int, list[int]] | None,
    num_threads: int | None,
):
    """LIMAP's global line triangulation (default options); returns its 3D lines.

    ``neighbors`` selects the exhaustive pairing; ``None`` uses the imported matches.
    """
    options = limap.sfm.GlobalLineTriangulationOptions()
    if num_threads is not None:
        options.num_threads = num_threads
    holistic = limap.sfm.pipelines.global_line_triangulation(recon, db_path, options, neighbors)
    # In LIMAP 2.0 ``lines3D`` is a read-only property: {line3D_id: Line3d}.
    return holistic.structure_recon.lines3D


# ---------------------------------------------------------------------------- main


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--images", type=Path, required=True, help="image folder")
    parser.add_argument("--model", type=Path, required=True, help="COLMAP model with poses")
    parser.add_argument("--out", type=Path, required=True, help="output .npz")
    parser.add_argument("--lines-npz", type=Path, help="plloc's 2D lines and line matches")
    parser.add_argument(
        "--num-neighbors",
        type=int,
        help="exhaustive pairing with the N nearest cameras (default: all other images)",
    )
    parser.add_argument(
        "--num-threads",
        type=int,
        help="LIMAP's triangulation threads (default: LIMAP's, all cores)",
    )
    args = parser.parse_args(argv)

    recon = load_posed_model(args.model)
    image_ids = sorted(recon.images)

    if args.lines_npz is None:
        # Mode 1: LIMAP's LSD + exhaustive pairing among neighbouring images.
        names = [recon.images[i].name for i in image_ids]
        t0 = time.perf_counter()
        lines = detect_lsd_lines(recon, args.images, image_ids)
        seconds_detect = time.perf_counter() - t0
        matches = None
        neighbors = exhaustive_neighbors(recon, image_ids, args.num_neighbors)
    else:
        # Mode 2: plloc's lines and matches, triangulated from the matches only.
        names, lines, matches = read_plloc_lines(args.lines_npz, recon)
        seconds_detect = 0.0
        neighbors = None
        if args.num_neighbors is not None:
            print("warning: --num-neighbors is ignored with --lines-npz", file=sys.stderr)

    id_of_name = {im.name: i for i, im in recon.images.items()}
    index_of_id = {id_of_name[n]: k for k, n in enumerate(names)}

    with tempfile.TemporaryDirectory(prefix="limap_runner_") as tmp:
        db_path = Path(tmp) / "structure_database.db"
        t0 = time.perf_counter()
        build_structure_db(db_path, recon, lines, matches)
        lines3d = triangulate(recon, db_path, neighbors, args.num_threads)
        seconds_triangulate = time.perf_counter() - t0
        segments, offsets, supports = collect_tracks(lines3d, index_of_id)

    # The 2D lines of the output's images, in image_names order.
    per_image = [lines[id_of_name[n]].reshape(-1, 2, 2) for n in names]
    lines2d_offsets = np.cumsum([0] + [len(p) for p in per_image]).astype(np.int64)

    args.out.parent.mkdir(parents=True, exist_ok=True)
    np.savez(
        args.out,
        segments=segments,
        track_offsets=offsets,
        supports=supports,
        image_names=np.asarray(names),
        seconds_detect=np.float64(seconds_detect),
        seconds_triangulate=np.float64(seconds_triangulate),
        lines2d=np.concatenate(per_image).astype(np.float64) if per_image else np.zeros((0, 2, 2)),
        lines2d_offsets=lines2d_offsets,
    )

    num_views = [len(np.unique(supports[offsets[t] : offsets[t + 1], 0])) for t in range(len(segments))]
    num_3plus = int(sum(v >= 3 for v in num_views))
    mode = "lsd+exhaustive" if args.lines_npz is None else "given lines+matches"
    print(
        f"limap_runner ({mode}): {len(segments)} 3D lines, {num_3plus} seen in >= 3 images, "
        f"{int(lines2d_offsets[-1])} 2D lines in {len(names)} images, "
        f"detect {seconds_detect:.2f} s, triangulate {seconds_triangulate:.2f} s -> {args.out}"
    )


if __name__ == "__main__":
    main()
