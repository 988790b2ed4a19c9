"""A folder shaped like your own data, generated: ``python -m plloc.example OUT``.

docs/your-data.md walks from a folder of photos to a map and localized queries; its worked
example (run by the tests) starts from this folder, rendered from plloc's synthetic room
(``plloc.synthetic``, exact geometry, metres):

* ``OUT/photos/img_XXXX.png``: the map's photos (PNG, RGB);
* ``OUT/queries/query_X.png``: photos to localize (taken between the map's);
* ``OUT/poses/``: the photos' known poses as a COLMAP text model (``cameras.txt``,
  ``images.txt``, an empty ``points3D.txt``), for the known-pose path (``plloc triangulate``);
* ``OUT/true_query_poses.txt``: the queries' true poses, ``name qw qx qy qz tx ty tz``
  (cam_from_world, the format ``plloc localize`` writes), to check the results against.

All photos come from one pinhole camera (fx = fy = 1050 * width / 1280, principal point at
the image centre).
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np


def write_example(
    root: str | Path,
    n_photos: int = 12,
    n_queries: int = 2,
    width: int = 320,
    height: int = 240,
    seed: int = 0,
) -> Path:
    """Write the example folder (see the module docstring); returns ``root``."""
    from .pose import rotmat_to_qvec
    from .synthetic import _write_png, camera_path, make_scene, render

    if n_photos < 4 or n_queries < 0:
        raise ValueError(f"Give at least 4 photos and 0 or more queries, got {n_photos} and {n_queries}.")
    root = Path(root)
    for d in ("photos", "queries", "poses"):
        (root / d).mkdir(parents=True, exist_ok=True)
    s = width / 1280
    K = np.array([[1050.0 * s, 0, width / 2], [0, 1050.0 * s, height / 2], [0, 0, 1]])
    scene = make_scene(seed, (4.0, 5.0, 2.6))
    n = n_photos + n_queries
    poses = camera_path(n, seed, radius=0.7)
    # queries spread between the photos (never the first or last view of the path)
    q_idx = (
        set(np.linspace(0, n - 1, n_queries + 2).round().astype(int)[1:-1].tolist()) if n_queries else set()
    )
    images, truths, k_photo, k_query = [], [], 0, 0
    for k, (R, t) in enumerate(poses):
        img, _ = render(scene, K, R, t, width, height)
        pose = " ".join(f"{v:.12f}" for v in (*rotmat_to_qvec(R), *t))
        if k in q_idx:
            name = f"query_{k_query}.png"
            _write_png(root / "queries" / name, img)
            truths.append(f"{name} {pose}\n")
            k_query += 1
        else:
            name = f"img_{k_photo:04d}.png"
            _write_png(root / "photos" / name, img)
            images.append(f"{k_photo + 1} {pose} 1 {name}\n\n")
            k_photo += 1
    (root / "poses" / "cameras.txt").write_text(
        f"1 PINHOLE {width} {height} {K[0, 0]} {K[1, 1]} {K[0, 2]} {K[1, 2]}\n"
    )
    (root / "poses" / "images.txt").write_text("".join(images))
    (root / "poses" / "points3D.txt").write_text("")
    (root / "true_query_poses.txt").write_text("".join(truths))
    return root


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m plloc.example", description=__doc__.split("\n")[0])
    p.add_argument("output", help="folder to write")
    p.add_argument("--photos", type=int, default=12, help="map photos")
    p.add_argument("--queries", type=int, default=2, help="query photos")
    p.add_argument("--width", type=int, default=320, help="image width (px); height is 3/4 of it")
    p.add_argument("--seed", type=int, default=0, help="seed of the room and the camera path")
    a = p.parse_args(argv)
    out = write_example(a.output, a.photos, a.queries, a.width, a.width * 3 // 4, a.seed)
    print(f"Example data written to {out} (photos/, queries/, poses/, true_query_poses.txt)")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
