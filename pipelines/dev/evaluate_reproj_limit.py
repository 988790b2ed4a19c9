"""Known-pose triangulation's reprojection limit on validation data: plloc's synthetic
ETH3D-style scene (seeds 1-5 by default; the test suite's scene is seed 0), with the exact
reference poses and with poses perturbed like real ones, for fixed limits and the adaptive
observation filter (``TriangulationConfig.adaptive_limit``).

    python -m pipelines.dev.evaluate_reproj_limit [--seeds 1 2 3 4 5] [--limits 1 2 4]
        [--noise 0:0 0.05:2 0.1:5] [--out /tmp/plloc_reproj_limit]

Per seed: 8 views of 1280 x 960, the embedded model at 1024 keypoints; features and matches
are computed once and reused for every setting. ``--noise DEG:MM`` turns each reference
rotation by about DEG degrees about a random axis and moves each camera centre by about MM
millimetres (Gaussian rotation vector and offset with an expected norm of about DEG / MM,
seeded). "L px" rows tighten all of COLMAP's limits (completion, merging, filter) to L; the
adaptive row is the default pipeline. Prints, per noise level and setting, the means over the
seeds of the points, the accuracy at 1 / 2 cm and the completeness at 2 / 5 cm (docs/benchmarks.md,
*The adaptive observation filter*).
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np
import pycolmap
from scipy.spatial.transform import Rotation

import plloc
from pipelines.common import parse
from plloc.datasets.eth3d import accuracy_completeness, scan_points, scene_paths
from plloc.datasets.sevenscenes import reference_model
from plloc.mapping.colmap import camera_and_poses
from plloc.mapping.triangulation import triangulate_scene
from plloc.synthetic import write_eth3d


def perturbed_reference(ref: Path, out: Path, deg: float, mm: float, seed: int) -> Path:
    camera, poses = camera_and_poses(pycolmap.Reconstruction(str(ref)))
    rng = np.random.default_rng(100 + seed)
    noisy = {}
    for name, P in sorted(poses.items()):
        R, centre = P[:, :3], -P[:, :3].T @ P[:, 3]
        # rotation vector and centre offset with N(0, x^2 / 3) components: about x in norm
        R2 = Rotation.from_rotvec(rng.normal(size=3) / np.sqrt(3) * np.deg2rad(deg)).as_matrix() @ R
        c2 = centre + rng.normal(size=3) / np.sqrt(3) * mm / 1000
        noisy[name] = np.c_[R2, -R2 @ c2]
    reference_model(noisy, camera, out)
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--seeds", type=int, nargs="+", default=[1, 2, 3, 4, 5])
    ap.add_argument("--limits", type=float, nargs="+", default=[1.0, 2.0, 4.0])
    ap.add_argument("--noise", nargs="+", default=["0:0", "0.05:2", "0.1:5"], help="DEG:MM per level")
    ap.add_argument("--out", type=Path, default=Path("/tmp/plloc_reproj_limit"))
    args = parse(ap)
    try:
        levels = [tuple(float(v) for v in n.split(":")) for n in args.noise]
    except ValueError:
        ap.error(f"--noise takes DEG:MM pairs such as 0.05:2, got {args.noise}")
    if any(len(lv) != 2 or min(lv) < 0 for lv in levels) or min(args.limits) <= 0:
        ap.error("--noise needs non-negative DEG:MM pairs and --limits positive pixels")
    model = plloc.load_model(max_keypoints=1024)
    settings = [(f"{lim:g} px", {"max_reproj_error": lim, "adaptive_limit": False}) for lim in args.limits]
    settings.append(("adaptive", {}))
    rows: dict = {}
    for seed in args.seeds:
        root = args.out / f"seed{seed}"
        if not (root / "synthetic" / "dslr_scan_eval" / "scan.ply").is_file():
            write_eth3d(root, seed=seed, n_images=8, n_scan=500_000)
        images, ref = scene_paths(root, "synthetic")
        scan = scan_points(root, "synthetic")
        base = triangulate_scene(images, ref, root / "base", model=model, lines=False)
        for deg, mm in levels:
            r = (
                ref
                if deg == 0 and mm == 0
                else perturbed_reference(ref, root / f"ref_{deg:g}_{mm:g}", deg, mm, seed)
            )
            for label, opts in settings:
                res = triangulate_scene(
                    images,
                    r,
                    root / f"map_{deg:g}_{mm:g}_{label.replace(' ', '')}",
                    features=base.features,
                    matches=base.matches,
                    lines=False,
                    **opts,
                )
                pts = np.array([p.xyz for p in res.reconstruction.points3D.values()]).reshape(-1, 3)
                ac = accuracy_completeness(pts, scan)
                rows.setdefault((deg, mm, label), []).append(
                    [
                        len(pts),
                        ac["accuracy@1cm"],
                        ac["accuracy@2cm"],
                        ac["completeness@2cm"],
                        ac["completeness@5cm"],
                        res.reproj_limit,
                    ]  # fmt: skip
                )
    print(f"\nsynthetic ETH3D-style scene, seeds {args.seeds}, means over the seeds")
    print(
        f"{'poses':<18}{'limit':<10}{'points':>7}{'acc@1cm':>9}{'acc@2cm':>9}"
        f"{'comp@2cm':>10}{'comp@5cm':>10}  used"
    )
    for (deg, mm, label), vals in rows.items():
        a = np.array(vals, float)
        poses = "exact" if deg == 0 and mm == 0 else f"{deg:g} deg / {mm:g} mm"
        used = f"{a[:, 5].min():.2f}-{a[:, 5].max():.2f} px"
        print(
            f"{poses:<18}{label:<10}{a[:, 0].mean():>7.0f}{a[:, 1].mean():>9.2f}{a[:, 2].mean():>9.2f}"
            f"{a[:, 3].mean():>10.2f}{a[:, 4].mean():>10.2f}  {used}"
        )


if __name__ == "__main__":
    main()
