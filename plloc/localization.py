"""Visual localization against a plloc map: retrieval, 2D-3D points and lines, PnPL.

A *map* is the output folder of ``plloc triangulate`` (or ``plloc reconstruct``):
``model/`` (COLMAP, 3D points with their 2D observations), ``features.h5`` (database
features), ``lines.h5`` (3D line tracks) and ``map.json`` (which features, model and lines
belong together). ``LocalizationMap.load`` refuses a map whose parts disagree. For each
query: retrieve the top-k database images (a pairs file, or plloc's VLAD), match query
points and lines to each, turn matches into 2D-3D points (database keypoint -> its 3D
point; each query keypoint / 3D point pair counted once) and 2D-3D lines (database line ->
its 3D track), and run ``plloc.estimate_pose``. Poses are cam_from_world; pixels COLMAP.
"""

from __future__ import annotations

import json
import logging
import os
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from tqdm import tqdm

from .config import check_range, check_types, config_from_dict, option
from .extractor import Extractor
from .io import FeatureFile, digest
from .match import MatchConfig, match_pair
from .pose import PoseResult, check_camera, estimate_pose
from .retrieval import VLAD
from .runtime import HeapTrimmer
from .types import Features

logger = logging.getLogger(__name__)


@dataclass(frozen=True)
class LocalizationConfig:
    """Options of ``plloc localize`` (and ``localize``)."""

    num_retrieved: int = option(10, "database images retrieved (and matched) per query")
    use_lines: bool = option(True, "use 2D-3D line matches (--no-lines: points only)", flag="--lines")
    max_point_error: float = option(5.0, "RANSAC threshold on point reprojection errors (px)")
    max_line_error: float = option(5.0, "RANSAC threshold on line errors (px)")
    min_inliers: int = option(
        30, "fewer point + line inliers than this is a failure (set on wrong-scene queries, README)"
    )
    min_inlier_ratio: float = option(0.05, "fewer inliers than this share of the 2D-3D matches is a failure")
    mapped_only: bool = option(
        True,
        "match queries only to the database keypoints and lines that have a 3D point or line "
        "(--no-mapped-only: to all of them, then keep those)",
    )
    max_focal_error: float = option(
        0.05,
        "a query's intrinsics are flagged when its inliers fit a focal more than this share (and 3 "
        "standard errors) from the given one (chosen on castle-P19)",
    )
    max_principal_offset: float = option(
        0.1, "... or when the principal point lies more than this share of the image size from its centre"
    )
    strict_intrinsics: bool = option(
        False, "a query whose intrinsics are flagged fails (default: ok, with a warning in the status)"
    )
    refine_intrinsics: bool = option(
        False, "localize a query whose focal is flagged again with the focal its inliers fit"
    )

    def __post_init__(self):
        check_types(self)
        check_range(self.num_retrieved, "num_retrieved", 1)
        check_range(self.max_point_error, "max_point_error", 0.0)
        check_range(self.max_line_error, "max_line_error", 0.0)
        check_range(self.min_inliers, "min_inliers", 3)
        check_range(self.min_inlier_ratio, "min_inlier_ratio", 0.0, 1.0)
        check_range(self.max_focal_error, "max_focal_error", 0.0)
        check_range(self.max_principal_offset, "max_principal_offset", 0.0, 0.5)

    @classmethod
    def from_dict(cls, options: dict) -> LocalizationConfig:
        return config_from_dict(cls, options, "localization")


def _map_error(map_dir: Path, what: str) -> ValueError:
    return ValueError(
        f"The map {map_dir} is inconsistent: {what}. Rebuild it with `plloc triangulate ... --overwrite`."
    )


def map_record_problem(record) -> str:
    """What is wrong with a ``map.json`` record ("" when its fields have the types
    ``plloc triangulate`` writes), so a hand-edited or damaged file is refused, not used."""
    if not isinstance(record, dict):
        return f"it holds a {type(record).__name__}, not an object"

    def str_map(v) -> bool:
        return isinstance(v, dict) and all(isinstance(a, str) and isinstance(b, str) for a, b in v.items())

    checks = {
        "plloc_map": lambda v: v == 1,
        "features": str_map,
        "features_identity": lambda v: isinstance(v, str),
        "model": lambda v: isinstance(v, str),
        "lines": lambda v: v is None or isinstance(v, str),
    }
    optional = {
        "inputs": lambda v: isinstance(v, str),
        "outputs": str_map,
        "exports": str_map,
        "unmatched": lambda v: isinstance(v, list) and all(isinstance(n, str) for n in v),
        "reproj_limit": lambda v: v is None or (isinstance(v, (int, float)) and not isinstance(v, bool)),
    }
    for key, ok in checks.items():
        if key not in record:
            return f"it lacks {key!r}"
        if not ok(record[key]):
            return f"its {key!r} is {str(record[key])[:60]!r}, not what plloc writes"
    for key, ok in optional.items():
        if key in record and not ok(record[key]):
            return f"its {key!r} is {str(record[key])[:60]!r}, not what plloc writes"
    return ""


def read_map_record(map_dir: Path) -> dict:
    """``map.json`` of a map folder, validated (ValueError naming the file and the fix)."""
    path = Path(map_dir) / "map.json"
    try:
        record = json.loads(path.read_text(encoding="utf-8"))
    except (UnicodeDecodeError, ValueError) as e:
        raise _map_error(map_dir, f"{path} is not valid JSON ({str(e)[:80]})") from None
    problem = map_record_problem(record)
    if problem:
        raise _map_error(map_dir, f"{path}: {problem}")
    return record


@dataclass
class LocalizationMap:
    names: list[str]
    features: dict[str, Features]
    point_ids: dict[str, np.ndarray]  # per image: point3D id per keypoint (-1: none)
    xyz: dict[int, np.ndarray]
    line_segments: dict[tuple[str, int], np.ndarray]  # (image, 2D line) -> 3D segment 2 x 3
    vlad: VLAD
    global_desc: np.ndarray
    num_points: int = 0
    num_lines: int = 0
    features_identity: dict | None = None  # what extracted the map's features (features.h5)
    weights_file: str = ""  # the name of the weights they were extracted with
    map_dir: Path | None = None

    @classmethod
    def load(cls, map_dir: str | Path, vocabulary: int = 64) -> LocalizationMap:
        """Load a map and check that its parts belong together (``map.json``, the model's
        2D points against the features' keypoints, the lines' source model)."""
        from .mapping.colmap import model_digest, read_reference
        from .mapping.export import read_tracks

        map_dir = Path(map_dir)
        for need in ("model", "features.h5", "map.json"):
            if not (map_dir / need).exists():
                raise FileNotFoundError(
                    f"{map_dir} is not a complete plloc map (no {need}): build one with `plloc triangulate`."
                )
        record = read_map_record(map_dir)
        rec = read_reference(map_dir / "model")
        if model_digest(rec) != record.get("model"):
            raise _map_error(map_dir, "model/ is not the model the map was built with")
        with FeatureFile(map_dir / "features.h5") as ff:
            names = sorted(im.name for im in rec.images.values())
            bad = [n for n in names if n not in ff.entries or ff.digest(n) != record["features"].get(n)]
            if bad:
                raise _map_error(
                    map_dir, f"features.h5 does not hold the features of {bad[:3]} the model used"
                )
            feats = {n: ff.read(n) for n in names}
            fid = ff.identity_digest
            extractor_identity = ff.identity
            weights_file = str(ff.h5.attrs.get("weights_file", ""))
        point_ids, xyz = {}, {pid: p.xyz for pid, p in rec.points3D.items()}
        for im in rec.images.values():
            kp = feats[im.name].keypoints
            if len(im.points2D) != len(kp) or (
                len(kp) and np.abs(np.array([p.xy for p in im.points2D]) - kp).max() > 1e-3
            ):
                raise _map_error(map_dir, f"the 2D points of {im.name} in model/ are not its keypoints")
            ids = np.full(len(kp), -1, np.int64)
            for k, p2 in enumerate(im.points2D):
                if p2.has_point3D():
                    ids[k] = p2.point3D_id
            point_ids[im.name] = ids
        segs = {}
        ntracks = 0
        if (map_dir / "lines.h5").is_file():
            tracks, tnames, identity = read_tracks(map_dir / "lines.h5")
            if (
                identity is None
                or digest(identity) != record.get("lines")
                or identity.get("model") != record["model"]
            ):
                raise _map_error(map_dir, "lines.h5 was lifted from another model")
            for t in tracks:
                for img, li in t.supports:
                    if tnames[img] not in feats or li >= len(feats[tnames[img]].lines):
                        raise _map_error(
                            map_dir, f"lines.h5 refers to a line {li} of {tnames[img]} that does not exist"
                        )
                    segs[(tnames[img], li)] = t.segment
            ntracks = len(tracks)
        elif record.get("lines") is not None:
            raise _map_error(map_dir, "lines.h5 is missing")
        digests = {n: record["features"][n] for n in names}
        vlad, gd = _load_vlad(map_dir, names, feats, fid, digests, vocabulary)
        return cls(
            names,
            feats,
            point_ids,
            xyz,
            segs,
            vlad,
            gd,
            len(xyz),
            ntracks,
            extractor_identity,
            weights_file,
            map_dir,
        )

    def check_extractor(self, model: Extractor) -> None:
        """Refuse (ValueError with the flags to use) a query extractor other than the one that
        made the map's features: other weights, or options that change what a feature is.
        The working size (resize, max_side), the counts (max_keypoints, max_lines), precision
        and device may differ: query and map features still match."""
        stored = self.features_identity or {}
        if "weights_sha256" not in stored:
            logger.warning(
                "%s records no extractor (features converted from another tool?): the query "
                "extractor cannot be checked against it.", self.map_dir,
            )  # fmt: skip
            return
        mine = model.describe()
        problems = []
        if stored.get("weights_sha256") != mine["weights_sha256"] or stored.get("kind") != mine["kind"]:
            w = self.weights_file
            if w == "embedded":
                fix = "omit --weights (the map used the default embedded weights)"
            elif w.startswith("embedded:"):  # another embedded model, e.g. embedded:fast
                fix = f"--weights {w.split(':', 1)[1]}"
            else:
                fix = f"--weights {w}"
            problems.append(
                f"other weights (sha256 {str(stored.get('weights_sha256'))[:12]}... in the map, "
                f"{mine['weights_sha256'][:12]}... here): pass {fix}"
            )
        free = {"resize", "max_side", "max_keypoints", "max_lines", "precision"}
        s_ext, m_ext = stored.get("extractor", {}), mine["extractor"]
        for k in sorted(set(s_ext) | set(m_ext)):
            if k not in free and s_ext.get(k) != m_ext.get(k):
                flag = "--" + k.replace("_", "-")
                fix = f"omit {flag}" if s_ext.get(k) is None else f"pass {flag} {s_ext.get(k)}"
                problems.append(f"{k} {m_ext.get(k)} here, {s_ext.get(k)} in the map: {fix}")
        r_map, r_mine = stored.get("nms_radius"), mine["nms_radius"]
        if r_map != r_mine and s_ext.get("nms_radius") == m_ext.get("nms_radius"):
            problems.append(f"nms radius {r_mine} here, {r_map} in the map: pass --nms-radius {r_map}")
        for k in ("lines", "distance_field"):
            if stored.get(k) != mine[k]:
                problems.append(f"other {k.replace('_', ' ')} options ({stored.get(k)} in the map)")
        if problems:
            raise ValueError(
                f"The query extractor is not the one that made the map's features "
                f"({self.map_dir}/features.h5): {'; '.join(problems)}. Query and map features must come "
                "from the same weights and options."
            )

    def mapped(self, name: str) -> tuple[Features, np.ndarray, np.ndarray]:
        """The database image's features that have a 3D point (keypoints) or a 3D line
        (lines), and the indices they have in the image's full features."""
        cache = self.__dict__.setdefault("_mapped", {})
        if name not in cache:
            f = self.features[name]
            kp = np.flatnonzero(self.point_ids[name] >= 0)
            ln = np.array(sorted(self._lines_by_image().get(name, ())), np.int64)
            sub = Features(
                f.keypoints[kp], f.keypoint_scores[kp], f.descriptors[kp],
                f.lines[ln], f.line_scores[ln], f.line_descriptors[ln],  # L x 2 x 2, L x 2 x D
                f.image_size,
            )  # fmt: skip
            cache[name] = (sub, kp, ln)
        return cache[name]

    def _lines_by_image(self) -> dict[str, list[int]]:
        """Image -> indices of its 2D lines that have a 3D line (built once: scanning every
        segment per database image was quadratic in the map's size)."""
        index = self.__dict__.get("_by_image")
        if index is None:
            index = {}
            for n, li in self.line_segments:
                index.setdefault(n, []).append(li)
            self.__dict__["_by_image"] = index
        return index

    def retrieve(self, feats: Features, k: int) -> list[str]:
        return self.vlad.top_k(self.vlad.encode(feats.descriptors), self.global_desc, self.names, k)


def _load_vlad(map_dir: Path, names, feats, features_identity: str, digests: dict, vocabulary: int):
    """The map's VLAD vocabulary and global descriptors, cached in ``vlad<k>.npz`` and
    reused only when it was computed from these exact features."""
    key = digest({"names": names, "features": features_identity, "digests": digests, "k": vocabulary})
    cache = map_dir / f"vlad{vocabulary}.npz"
    if cache.is_file():
        try:
            z = np.load(cache, allow_pickle=False)
            if "key" in z and str(z["key"]) == key:
                return VLAD(z["centers"]), z["global"]
        except (OSError, ValueError, KeyError):
            pass  # unreadable cache: recomputed
    vlad = VLAD.fit([feats[n].descriptors for n in names], k=min(vocabulary, 8 * len(names)))
    gd = np.stack([vlad.encode(feats[n].descriptors) for n in names])
    if not os.access(map_dir, os.W_OK):  # a read-only map: nothing is written into it
        logger.info("%s is not writable: the VLAD vocabulary is not cached (computed each run).", map_dir)
        return vlad, gd
    tmp = cache.with_name(cache.stem + ".tmp.npz")
    try:
        np.savez(tmp, centers=vlad.centers, key=np.array(key), **{"global": gd})
        os.replace(tmp, cache)
    except OSError as e:  # full disk, permissions: the cache is an optimisation only
        logger.warning(
            "Cannot cache the VLAD vocabulary in %s (%s); going on without.", cache, e.strerror or e
        )
        tmp.unlink(missing_ok=True)
    return vlad, gd


def correspondences(
    query: Features,
    lmap: LocalizationMap,
    db_names: list[str],
    config: MatchConfig | None = None,
    mapped_only: bool = True,
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """2D-3D points (N x 2, N x 3) and lines (K x 2 x 2, K x 2 x 3) of a query. A query
    keypoint matched to the same 3D point through several database images is counted
    once (likewise a query line and a 3D line), so inlier counts are counts of distinct
    correspondences. ``mapped_only``: the query is matched to the database features that
    have 3D counterparts only (fewer candidates: faster, and no match is spent on features
    the pose cannot use)."""
    pairs_p: set[tuple[int, int]] = set()
    pairs_l: dict[tuple[int, int], np.ndarray] = {}
    for name in db_names:
        if mapped_only:
            sub, kp_idx, ln_idx = lmap.mapped(name)
            m = match_pair(query, sub, config)
            m.point_matches = np.c_[m.point_matches[:, 0], kp_idx[m.point_matches[:, 1]]].astype(np.int32)
            m.line_matches = np.c_[m.line_matches[:, 0], ln_idx[m.line_matches[:, 1]]].astype(np.int32)
        else:
            m = match_pair(query, lmap.features[name], config)
        pm = m.point_matches
        ids = lmap.point_ids[name][pm[:, 1]] if len(pm) else np.zeros(0, np.int64)
        for qi, pid in zip(pm[ids >= 0, 0], ids[ids >= 0], strict=True):
            pairs_p.add((int(qi), int(pid)))
        for i, j in m.line_matches:
            seg = lmap.line_segments.get((name, int(j)))
            if seg is not None:
                pairs_l.setdefault((int(i), id(seg)), seg)
    pp = sorted(pairs_p)
    ll = sorted(pairs_l)
    return (
        query.keypoints[[q for q, _ in pp]].reshape(-1, 2).astype(np.float64),
        np.array([lmap.xyz[p] for _, p in pp]).reshape(-1, 3),
        query.lines[[i for i, _ in ll]].reshape(-1, 2, 2).astype(np.float64),
        np.array([pairs_l[k] for k in ll]).reshape(-1, 2, 3),
    )


def localize_one(
    model: Extractor,
    lmap: LocalizationMap,
    image: np.ndarray,
    camera: dict,
    config: LocalizationConfig | None = None,
    db_names: list[str] | None = None,
    feats: Features | None = None,
) -> PoseResult:
    """Pose of one query image (RGB array) with its camera (COLMAP dict)."""
    conf = config or LocalizationConfig()
    feats = feats if feats is not None else model.extract(image)
    corr = _query_correspondences(lmap, feats, conf, db_names)
    return corr if isinstance(corr, PoseResult) else _pose(corr, camera, conf, conf.use_lines)


def _query_correspondences(lmap, feats, conf, db_names):
    """The 2D-3D correspondences of a query, or a failed result when no retrieved image is
    in the map."""
    db = db_names if db_names is not None else lmap.retrieve(feats, conf.num_retrieved)
    db = [n for n in db if n in lmap.features]
    if not db:
        return PoseResult("failed", "no retrieved image is in the map")
    return correspondences(feats, lmap, db, mapped_only=conf.mapped_only)


def _pose(corr, camera: dict, conf: LocalizationConfig, use_lines: bool) -> PoseResult:
    p2, p3, l2, l3 = corr
    opts = {
        "max_point_error": conf.max_point_error,
        "max_line_error": conf.max_line_error,
        "min_inliers": conf.min_inliers,
        "min_inlier_ratio": conf.min_inlier_ratio,
    }
    lines = (l2, l3) if use_lines and len(l2) else ()
    res = estimate_pose(p2, p3, camera, *lines, **opts)
    if not res.ok:
        return res
    return _judge_intrinsics(res, p2, p3, lines, camera, conf, opts)


def _judge_intrinsics(res: PoseResult, p2, p3, lines, camera, conf: LocalizationConfig, opts) -> PoseResult:
    """The pose's intrinsics check (``plloc.intrinsics``): figures in ``res.intrinsics``, a
    warning when flagged; with ``refine_intrinsics`` a flagged focal is replaced by the one
    the inliers fit and the query localized again; with ``strict_intrinsics`` a query still
    flagged fails."""
    from .intrinsics import check_intrinsics, focal_flagged, intrinsics_warning, refined_camera

    inl = res.point_inliers
    figures = check_intrinsics(p2[inl], p3[inl], camera, res.R, res.t)
    warning = intrinsics_warning(figures, conf.max_focal_error, conf.max_principal_offset)
    focal_off = focal_flagged(figures, conf.max_focal_error)
    if warning and conf.refine_intrinsics and focal_off:
        cam2 = refined_camera(camera, figures)
        again = estimate_pose(p2, p3, cam2, *lines, **opts)
        if again.ok:
            f2 = check_intrinsics(p2[again.point_inliers], p3[again.point_inliers], cam2, again.R, again.t)
            f2["refined_params"] = [float(v) for v in cam2["params"]]
            f2["given_focal_ratio"] = figures["focal_ratio"]
            res, figures = again, f2
            warning = intrinsics_warning(figures, conf.max_focal_error, conf.max_principal_offset)
    res.intrinsics = figures
    if warning and conf.strict_intrinsics:
        return PoseResult(
            "failed", f"{warning} (--strict-intrinsics)", None, None, res.num_point_inliers,
            res.num_line_inliers, intrinsics=figures,
        )  # fmt: skip
    res.warning = warning
    return res


def localize(
    model: Extractor,
    lmap: LocalizationMap,
    queries: dict[str, np.ndarray | str | Path],
    cameras: dict[str, dict],
    retrieval: dict[str, list[str]] | None = None,
    config: LocalizationConfig | None = None,
    features: dict[str, Features] | None = None,
    **options,
) -> dict[str, PoseResult]:
    """Localize query images (arrays or paths) with their cameras (COLMAP dicts).

    A query whose image cannot be read, or whose camera does not fit its image, is
    reported as failed (with the reason) and the others go on. ``features``: query
    features already extracted (name -> Features), reused instead of extracting again.
    """
    conf = config or LocalizationConfig.from_dict(options)
    res = localize_variants(model, lmap, queries, cameras, {"": conf.use_lines}, retrieval, conf, features)
    return res[""]


def localize_variants(
    model: Extractor,
    lmap: LocalizationMap,
    queries: dict[str, np.ndarray | str | Path],
    cameras: dict[str, dict],
    variants: dict[str, bool],
    retrieval: dict[str, list[str]] | None = None,
    config: LocalizationConfig | None = None,
    features: dict[str, Features] | None = None,
    timings: dict[str, float] | None = None,
    on_result=None,
) -> dict[str, dict[str, PoseResult]]:
    """``localize`` with several pose solvers per query (``variants``: label -> use lines),
    from one extraction and one matching of each query: label -> query -> result.
    ``timings`` (optional) accumulates the seconds spent in ``extract``, ``match`` and
    ``pose``; ``on_result(name, {label: result})`` is called after each query (e.g. to
    journal it). Queries are extracted one at a time (memory stays flat with their number);
    one whose image cannot be read or extracted (ValueError) fails with the reason."""
    from .image import read_image

    conf = config or LocalizationConfig()
    missing = sorted(set(queries) - set(cameras))
    if missing:
        raise ValueError(f"{len(missing)} query image(s) have no camera: {missing[:5]}.")
    out: dict[str, dict[str, PoseResult]] = {label: {} for label in variants}
    clock = timings if timings is not None else {}
    for key in ("extract", "match", "pose"):
        clock.setdefault(key, 0.0)
    trim = HeapTrimmer(8)
    for name in tqdm(sorted(queries), desc="localize", unit="query"):
        trim.step()
        feats = (features or {}).get(name)
        t = time.perf_counter()
        try:
            if feats is None:
                img = queries[name]
                img = read_image(img) if isinstance(img, (str, Path)) else img
                h, w = img.shape[:2]
                check_camera(cameras[name], (w, h), where=f"query {name}")
                feats = model.extract(img)
            else:
                check_camera(cameras[name], tuple(feats.image_size), where=f"query {name}")
        except (FileNotFoundError, ValueError) as e:
            logger.warning("Query %s failed: %s", name, e)
            results = dict.fromkeys(variants, PoseResult("failed", str(e).replace("\n", " ")))
        else:
            clock["extract"] += time.perf_counter() - t
            t = time.perf_counter()
            corr = _query_correspondences(lmap, feats, conf, retrieval.get(name) if retrieval else None)
            clock["match"] += time.perf_counter() - t
            t = time.perf_counter()
            if isinstance(corr, PoseResult):  # failed before any pose
                results = dict.fromkeys(variants, corr)
            else:
                cam = cameras[name]
                results = {label: _pose(corr, cam, conf, lines) for label, lines in variants.items()}
            clock["pose"] += time.perf_counter() - t
        for label, r in results.items():
            out[label][name] = r
        if on_result is not None:
            on_result(name, results)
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


TABLE_COLUMNS = {
    "queries": "query images",
    "failed": "queries without a pose",
    "median_cm": "median camera-centre error (cm)",
    "median_deg": "median rotation error (deg)",
    "recall_5cm_5deg": "share within 5 cm and 5 deg",
    "recall_2cm_2deg": "share within 2 cm and 2 deg",
}


def format_table(table: dict) -> str:
    """The evaluation table (rows: variants, columns ``TABLE_COLUMNS``) with a legend."""
    keys = list(TABLE_COLUMNS)
    rows = [f"{'':<14}" + "".join(f"{k:>16}" for k in keys)]
    for label, row in table.items():
        cells = "".join(f"{row[k]:>16.3f}" if isinstance(row[k], float) else f"{row[k]:>16}" for k in keys)
        rows.append(f"{label:<14}{cells}")
    rows += [f"  {k:<16} {v}" for k, v in TABLE_COLUMNS.items()]
    return "\n".join(rows)


STATUS_HEADER = (
    "# name status point_inliers line_inliers median_error_px focal_ratio reason\n"
    "# inliers: distinct 2D-3D correspondences (query keypoint, 3D point) and (query line, 3D line)\n"
    "# consistent with the pose; a query keypoint can see one 3D point through several retrieved images\n"
    "# but is counted once (a failed query: those of its rejected pose, when it had one).\n"
    "# median_error_px: the point inliers' reprojection error; focal_ratio: the focal they fit over the\n"
    "# given one (plloc.intrinsics; - when not measured); reason: why it failed, or an ok query's warning.\n"
)


def status_line(name: str, r: PoseResult) -> str:
    """One row of the status file (``STATUS_HEADER``)."""
    fig = r.intrinsics or {}

    def num(key: str, fmt: str) -> str:
        v = fig.get(key)
        return "-" if v is None or not np.isfinite(v) else format(v, fmt)

    reason = r.reason or r.warning
    if not reason and fig.get("refined_params"):  # --refine-intrinsics replaced the focal
        reason = f"intrinsics refined: params {' '.join(f'{v:.2f}' for v in fig['refined_params'])}"
    return (
        f"{name} {r.status} {r.num_point_inliers} {r.num_line_inliers} {num('median_error', '.2f')} "
        f"{num('focal_ratio', '.3f')} {reason}"
    ).rstrip()


def write_results(path: str | Path, results: dict[str, PoseResult]) -> Path:
    """``name qw qx qy qz tx ty tz`` (cam_from_world) for the localized queries and a
    ``<path>.status`` file (``STATUS_HEADER``)."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    rows, status = [], []
    for name in sorted(results):
        r = results[name]
        if r.ok:
            q, t = r.qvec, r.t
            rows.append(f"{name} {' '.join(f'{v:.10f}' for v in q)} {' '.join(f'{v:.10f}' for v in t)}")
        status.append(status_line(name, r))
    # the poses file stays header-free (hloc's format); the status file explains itself
    for p, text, h in ((path, rows, ""), (path.with_name(path.name + ".status"), status, STATUS_HEADER)):
        tmp = p.with_name(p.name + ".tmp")
        tmp.write_text(h + "\n".join(text) + ("\n" if text else ""))
        os.replace(tmp, p)
    return path
