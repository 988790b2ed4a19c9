"""Visual localization against a plloc map: retrieval, 2D-3D points and lines, PnPL.

A *map* is the output folder of ``plloc triangulate`` (or ``plloc reconstruct``):
``model/`` (COLMAP, 3D points with their 2D observations), ``features.h5`` (database
features), ``lines.h5`` (3D line tracks). For each query: retrieve the top-k database
images (a pairs file, or plloc's VLAD), match query points and lines to each, turn
matches into 2D-3D points (database keypoint -> its 3D point) and 2D-3D lines (database
line -> its 3D track), and run ``plloc.estimate_pose``. Poses are cam_from_world; pixels
COLMAP.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass
from pathlib import Path

import h5py
import numpy as np
from tqdm import tqdm

from .extractor import Extractor
from .io import list_images, read_features_from
from .match import MatchConfig, match_pair
from .pose import PoseResult, estimate_pose
from .retrieval import VLAD
from .types import Features

logger = logging.getLogger(__name__)


@dataclass
class LocalizationMap:
    names: list[str]
    features: dict[str, Features]
    point_ids: dict[str, np.ndarray]  # per image: point3D id per keypoint (-1: none)
    xyz: dict[int, np.ndarray]
    line_segments: dict[tuple[str, int], np.ndarray]  # (image, 2D line) -> 3D segment 2 x 3
    vlad: VLAD
    global_desc: np.ndarray

    @classmethod
    def load(cls, map_dir: str | Path, vocabulary: int = 64) -> LocalizationMap:
        import pycolmap

        from .mapping.export import read_tracks

        map_dir = Path(map_dir)
        for need in ("model", "features.h5"):
            if not (map_dir / need).exists():
                raise FileNotFoundError(
                    f"{map_dir} is not a plloc map (no {need}): build one with `plloc triangulate`."
                )
        rec = pycolmap.Reconstruction(str(map_dir / "model"))
        with h5py.File(map_dir / "features.h5", "r") as h5:
            have = set(list_images(h5))
            names = sorted(im.name for im in rec.images.values() if im.name in have)
            feats = {n: read_features_from(h5, n) for n in names}
        point_ids, xyz = {}, {pid: p.xyz for pid, p in rec.points3D.items()}
        for im in rec.images.values():
            if im.name not in feats:
                continue
            ids = np.full(len(feats[im.name].keypoints), -1, np.int64)
            for k, p2 in enumerate(im.points2D):
                if k < len(ids) and p2.has_point3D():
                    ids[k] = p2.point3D_id
            point_ids[im.name] = ids
        segs = {}
        if (map_dir / "lines.h5").is_file():
            tracks, tnames = read_tracks(map_dir / "lines.h5")
            for t in tracks:
                for img, li in t.supports:
                    segs[(tnames[img], li)] = t.segment
        cache = map_dir / f"vlad{vocabulary}.npz"
        vlad = gd = None
        if cache.is_file():
            z = np.load(cache, allow_pickle=False)
            if "names" in z and list(z["names"]) == names:  # else the map was rebuilt: recompute
                vlad, gd = VLAD(z["centers"]), z["global"]
        if vlad is None:
            vlad = VLAD.fit([feats[n].descriptors for n in names], k=min(vocabulary, 8 * len(names)))
            gd = np.stack([vlad.encode(feats[n].descriptors) for n in names])
            tmp = cache.with_name(cache.stem + ".tmp.npz")
            np.savez(tmp, centers=vlad.centers, names=np.array(names), **{"global": gd})
            tmp.replace(cache)
        return cls(names, feats, point_ids, xyz, segs, vlad, gd)

    def retrieve(self, feats: Features, k: int) -> list[str]:
        return self.vlad.top_k(self.vlad.encode(feats.descriptors), self.global_desc, self.names, k)


def correspondences(
    query: Features, lmap: LocalizationMap, db_names: list[str], config: MatchConfig | None = None
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """2D-3D points (N x 2, N x 3) and lines (K x 2 x 2, K x 2 x 3) of a query."""
    p2, p3, l2, l3 = [], [], [], []
    for name in db_names:
        m = match_pair(query, lmap.features[name], config)
        pm = m["point_matches"]
        ids = lmap.point_ids[name][pm[:, 1]] if len(pm) else np.zeros(0, np.int64)
        ok = ids >= 0
        p2.append(query.keypoints[pm[ok, 0]])
        p3.append(np.array([lmap.xyz[i] for i in ids[ok]]).reshape(-1, 3))
        for i, j in m["line_matches"]:
            seg = lmap.line_segments.get((name, int(j)))
            if seg is not None:
                l2.append(query.lines[i])
                l3.append(seg)  # 3D endpoints need no order: PoseLib's line error is to the infinite line
    return (
        np.concatenate(p2) if p2 else np.zeros((0, 2)),
        np.concatenate(p3) if p3 else np.zeros((0, 3)),
        np.array(l2).reshape(-1, 2, 2),
        np.array(l3).reshape(-1, 2, 3),
    )


def localize(
    model: Extractor,
    lmap: LocalizationMap,
    queries: dict[str, np.ndarray | str | Path],
    cameras: dict[str, dict],
    retrieval: dict[str, list[str]] | None = None,
    num_retrieved: int = 10,
    use_lines: bool = True,
    **pose_options,
) -> dict[str, PoseResult]:
    """Localize query images (arrays or paths) with their cameras (COLMAP dicts)."""
    from .image import read_image

    out = {}
    for name in tqdm(sorted(queries), desc="localize", unit="query"):
        img = queries[name]
        img = read_image(img) if isinstance(img, (str, Path)) else img
        feats = model.extract(img)
        db = retrieval.get(name) if retrieval else None
        db = [n for n in (db or lmap.retrieve(feats, num_retrieved)) if n in lmap.features]
        p2, p3, l2, l3 = correspondences(feats, lmap, db)
        if use_lines and len(l2):
            out[name] = estimate_pose(p2, p3, cameras[name], l2, l3, **pose_options)
        else:
            out[name] = estimate_pose(p2, p3, cameras[name], **pose_options)
    return out


def pose_errors(R, t, R_gt, t_gt) -> tuple[float, float]:
    """Camera-centre distance (map units) and rotation angle (degrees)."""
    c, c_gt = -R.T @ t, -R_gt.T @ t_gt
    cos = np.clip((np.trace(R.T @ R_gt) - 1) / 2, -1, 1)
    return float(np.linalg.norm(c - c_gt)), float(np.degrees(np.arccos(cos)))


def evaluate(results: dict[str, PoseResult], gt: dict[str, np.ndarray]) -> dict[str, float]:
    """Median errors (cm, deg) and recall at (5 cm, 5 deg) and (2 cm, 2 deg); failed or
    missing queries count as failures (infinite error). Units: metres in the map."""
    et, er = [], []
    for name, P in gt.items():
        r = results.get(name)
        if r is None or not r.ok:
            et.append(np.inf)
            er.append(np.inf)
            continue
        a, b = pose_errors(r.R, r.t, P[:, :3], P[:, 3])
        et.append(a)
        er.append(b)
    et, er = np.array(et), np.array(er)
    return {
        "queries": len(gt),
        "failed": int(np.sum(~np.isfinite(et))),
        "median_cm": float(np.median(et) * 100),
        "median_deg": float(np.median(er)),
        "recall_5cm_5deg": float(np.mean((et <= 0.05) & (er <= 5))),
        "recall_2cm_2deg": float(np.mean((et <= 0.02) & (er <= 2))),
    }


def write_results(path: str | Path, results: dict[str, PoseResult]) -> Path:
    """``name qw qx qy qz tx ty tz`` (cam_from_world) for the localized queries and a
    ``<path>.status`` file (``name status inliers_points inliers_lines reason``)."""
    import os

    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    rows, status = [], []
    for name in sorted(results):
        r = results[name]
        if r.ok:
            q, t = r.qvec, r.t
            rows.append(f"{name} {' '.join(f'{v:.10f}' for v in q)} {' '.join(f'{v:.10f}' for v in t)}")
        status.append(f"{name} {r.status} {r.num_point_inliers} {r.num_line_inliers} {r.reason}".rstrip())
    for p, text in ((path, rows), (path.with_name(path.name + ".status"), status)):
        tmp = p.with_name(p.name + ".tmp")
        tmp.write_text("\n".join(text) + ("\n" if text else ""))
        os.replace(tmp, p)
    return path
