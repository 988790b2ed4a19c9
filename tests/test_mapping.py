"""Synthetic scenes, 3D line lifting, exports, ETH3D helpers and known-pose triangulation."""

import shutil

import cv2
import numpy as np
import pytest

from plloc.datasets.eth3d import accuracy_completeness, read_ply_points, scan_points, scene_paths
from plloc.evaluation_lines3d import surface_distance
from plloc.mapping.export import read_tracks, write_obj, write_ply_lines, write_ply_points, write_tracks
from plloc.mapping.lines3d import LiftConfig, View, lift_lines, track_errors
from plloc.synthetic import DEFAULT_K, backproject, camera_path, look_at, make_scene, render, write_7scenes


def test_render_is_exact_and_deterministic():
    scene = make_scene(0)
    poses = camera_path(10, seed=0)
    K = DEFAULT_K * np.array([[0.5], [0.5], [1]])  # 320 x 240
    img0, d0 = render(scene, K, *poses[0], 320, 240)
    again, _ = render(make_scene(0), K, *poses[0], 320, 240)
    assert img0.shape == (240, 320, 3) and (img0 == again).all()
    assert (d0 > 0).all() and d0.max() < 10
    # depth is consistent across views: pixels of view 0 land where view 1 sees the same depth
    R1, t1 = poses[1]
    _, d1 = render(scene, K, R1, t1, 320, 240)
    X = backproject(d0, K, *poses[0])[::97]
    xc = X @ R1.T + t1
    p = xc @ K.T
    p = p[:, :2] / p[:, 2:]
    inside = (p[:, 0] > 1) & (p[:, 0] < 319) & (p[:, 1] > 1) & (p[:, 1] < 239)
    z1 = d1[p[inside, 1].astype(int), p[inside, 0].astype(int)]
    visible = np.abs(z1 - xc[inside, 2]) < 0.02  # not occluded in view 1
    assert inside.mean() > 0.3 and visible.mean() > 0.8


def test_write_7scenes_layout(tmp_path):
    root = write_7scenes(
        tmp_path / "syn",
        n_train=2,
        n_test=1,
        width=160,
        height=120,
        K=DEFAULT_K * np.array([[0.25], [0.25], [1]]),
    )
    assert (root / "seq-01" / "frame-000001.color.png").is_file()
    assert (root / "seq-02" / "frame-000000.depth.png").is_file()
    T = np.loadtxt(root / "seq-01" / "frame-000000.pose.txt")
    assert T.shape == (4, 4) and np.allclose(T[:3, :3] @ T[:3, :3].T, np.eye(3), atol=1e-6)
    assert (root / "TrainSplit.txt").read_text().strip() == "sequence1"
    # a killed run resumes: a frame without its pose file (written last) is rendered again,
    # in worker processes, to the same bytes; complete frames are left alone
    files = sorted(p for p in root.rglob("frame-*") if p.is_file())
    before = {p: p.read_bytes() for p in files}
    kept = root / "seq-01" / "frame-000000.color.png"
    stamp = kept.stat().st_mtime_ns
    (root / "seq-01" / "frame-000001.pose.txt").unlink()
    (root / "seq-01" / "frame-000001.color.png").write_bytes(b"half a png")
    write_7scenes(root, n_train=2, n_test=1, width=160, height=120,
                  K=DEFAULT_K * np.array([[0.25], [0.25], [1]]), workers=2, resume=True)  # fmt: skip
    assert {p: p.read_bytes() for p in files} == before and kept.stat().st_mtime_ns == stamp
    # other arguments (the camera path depends on the frame count): rendered anew, no stale frame
    write_7scenes(root, n_train=1, n_test=1, width=160, height=120,
                  K=DEFAULT_K * np.array([[0.25], [0.25], [1]]), resume=True)  # fmt: skip
    assert sorted(p.name for p in (root / "seq-01").iterdir()) == [
        "frame-000000.color.png", "frame-000000.depth.png", "frame-000000.pose.txt"]  # fmt: skip


def synthetic_lines(rng, n=40):
    segs = []
    for _ in range(n):
        a = rng.uniform([-1, -1, 3], [1, 1, 5])
        segs.append(np.stack([a, a + rng.normal(0, 0.4, 3)]))
    return np.array(segs)


def test_lift_lines_recovers_segments():
    rng = np.random.default_rng(0)
    segs3d = synthetic_lines(rng)
    K = np.array([[500.0, 0, 320], [0, 500, 240], [0, 0, 1]])
    views = []
    for k in range(5):
        c = np.array([-0.6 + 0.3 * k, 0.1 * np.sin(k), 0])
        R, t = look_at(c, np.array([0, 0, 4.0]))
        v = View(K, R, t, np.zeros((0, 2, 2)))
        p, _ = v.project(segs3d.reshape(-1, 3))
        v.lines = p.reshape(-1, 2, 2) + rng.normal(0, 0.2, (len(segs3d), 2, 2))
        views.append(v)
    ident = np.stack([np.arange(len(segs3d))] * 2, 1)
    matches = {(a, b): ident for a in range(5) for b in range(a + 1, 5)}
    tracks = lift_lines(views, matches, LiftConfig(min_views=3))
    assert len(tracks) >= 0.8 * len(segs3d)
    errs = track_errors(views, tracks)
    assert np.median(errs) < 0.5
    offs = []
    for tr in tracks:
        gt = segs3d[tr.supports[0][1]]
        d = (gt[1] - gt[0]) / np.linalg.norm(gt[1] - gt[0])
        offs.append(np.linalg.norm(np.cross(tr.segment - gt[0], d), axis=1).max())  # to the GT line
        assert len({s[1] for s in tr.supports}) == 1  # one 3D line per track
    # 0.2 px noise, 1.2 m baseline at 3-5 m: centimetre accuracy except near-degenerate lines
    assert np.median(offs) < 0.02 and np.percentile(offs, 90) < 0.1
    refined = lift_lines(views, matches, LiftConfig(min_views=3, refine=True))
    assert len(refined) == len(tracks)
    assert np.mean(track_errors(views, refined) ** 2) <= np.mean(errs**2) * 1.01  # least squares: no worse


def test_exports_roundtrip(tmp_path):
    from plloc.mapping.lines3d import LineTrack

    segs = np.arange(12, dtype=float).reshape(2, 2, 3)
    obj = write_obj(tmp_path / "l.obj", segs).read_text().splitlines()
    assert sum(r.startswith("v ") for r in obj) == 4 and "l 3 4" in obj
    ply = write_ply_lines(tmp_path / "l.ply", segs).read_text()
    assert "element edge 2" in ply
    pts = np.random.default_rng(0).normal(size=(50, 3))
    assert np.allclose(read_ply_points(write_ply_points(tmp_path / "p.ply", pts)), pts)
    tracks = [LineTrack(segs[0], [(0, 3), (1, 5)]), LineTrack(segs[1], [(2, 1)])]
    back, names, ident = read_tracks(write_tracks(tmp_path / "t.h5", tracks, ["a", "b", "c"], {"model": "x"}))
    assert names == ["a", "b", "c"] and back[0].supports == [(0, 3), (1, 5)] and ident == {"model": "x"}
    assert np.allclose(back[1].segment, segs[1])


def test_eth3d_helpers(tmp_path):
    with pytest.raises(FileNotFoundError, match="download_eth3d.py"):
        scene_paths(tmp_path, "courtyard")
    base = tmp_path / "s" / "dslr_scan_eval"
    base.mkdir(parents=True)
    pts = np.random.default_rng(0).uniform(0, 1, (2000, 3))
    write_ply_points(base / "scan1.ply", pts)
    (base / "scan_alignment.mlp").write_text(
        '<MeshLabProject><MeshGroup><MLMesh label="a" filename="scan1.ply"><MLMatrix44>\n'
        "1 0 0 10 \n0 1 0 0 \n0 0 1 0 \n0 0 0 1 \n</MLMatrix44></MLMesh></MeshGroup></MeshLabProject>"
    )
    scan = scan_points(tmp_path, "s")
    assert np.allclose(np.sort(scan[:, 0]), np.sort(pts[:, 0] + 10))
    ac = accuracy_completeness(scan[:100] + [0.015, 0, 0], scan)
    assert ac["accuracy@1cm"] < 50 and ac["accuracy@2cm"] == 100.0
    assert 0 < ac["completeness@5cm"] <= 100


@pytest.mark.slow
def test_triangulation_on_synthetic_eth3d(tmp_path, monkeypatch):
    """Known-pose triangulation + line lifting end to end with the embedded model."""
    import plloc
    from plloc.mapping.triangulation import triangulate_scene
    from plloc.synthetic import write_eth3d

    write_eth3d(tmp_path / "eth3d", n_images=8, n_scan=500_000)
    images, ref = scene_paths(tmp_path / "eth3d", "synthetic")
    model = plloc.load_model(max_keypoints=1024, device="cpu")
    res = triangulate_scene(images, ref, tmp_path / "out", model=model)
    s = res.summary()
    # (the messages show the figures: this test failed once in a full local run, 2026-12-17,
    # on an assertion without a message, and passed in every rerun, with 992 points, 23 line
    # tracks, 96.3 % and 0.99 each time; the stage-5 weights, 2026-12-18: 963 points, 23 line
    # tracks, 95.5 % in every run, with 1 or 2 threads; with the adaptive observation filter,
    # 2026-12-19: 930 points, 23 line tracks, 97.6 %)
    assert s["points3D"] > 500 and s["median_reprojection_error"] < 1.0, s
    assert s["line_tracks"] >= 20 and s["median_line_reprojection_error"] < 1.5, s
    assert "lines_in_map_images" in s and s["line_tracks_by_views"].startswith("4: "), s
    assert 2.0 <= res.reproj_limit < 4.0, res.reproj_limit  # exact poses: the adaptive limit tightens
    pts = np.array([p.xyz for p in res.reconstruction.points3D.values()])
    ac = accuracy_completeness(pts, scan_points(tmp_path / "eth3d", "synthetic"))
    assert ac["accuracy@2cm"] >= 95, (ac, s)  # the bar on the synthetic ETH3D-style scene
    # 3D lines on the true surfaces (LIMAP's line-map precision): >= 90 % of their length within 5 mm
    from plloc.evaluation_lines3d import synthetic_line_metrics

    lm = synthetic_line_metrics(
        np.array([t.segment for t in res.line_tracks]), make_scene(0, (4.0, 5.0, 2.6))
    )
    assert lm["precision@5mm"] >= 0.9, (lm, s)
    for key in ("lines_obj", "lines_ply", "points_ply", "top_view", "lines_h5", "lines_in_view", "map"):
        assert res.outputs[key].is_file()
    # an unchanged rerun reuses the model, lines and exports (identified by content)
    import plloc.mapping.triangulation as tm

    calls = []
    real = tm.triangulate
    # (one entry per build: its first COLMAP pass; the adaptive second one passes a filter limit)
    monkeypatch.setattr(
        tm, "triangulate", lambda *a, **k: calls.extend([1] if len(a) < 7 else []) or real(*a, **k)
    )
    map_json = (tmp_path / "out" / "map.json").read_bytes()
    again = triangulate_scene(images, ref, tmp_path / "out", model=model)
    assert calls == [], calls
    assert again.summary() == s, (again.summary(), s)
    assert (tmp_path / "out" / "map.json").read_bytes() == map_json
    assert again.outputs == res.outputs
    with open(tmp_path / "out" / "lines.obj", "a") as f:  # an output changed since: rebuilt
        f.write("v 0 0 0\n")
    rebuilt = triangulate_scene(images, ref, tmp_path / "out", model=model)
    assert calls == [1], calls
    # recomputed by COLMAP (multi-threaded): the same map up to its arithmetic
    r = rebuilt.summary()
    # (the numbers; the line histogram and judgement texts follow the line count)
    num = [k for k, v in s.items() if isinstance(v, int | float)]
    near = {k: pytest.approx(s[k], rel=0.02, abs=1 if isinstance(s[k], int) else 0.01) for k in num}
    assert r["images"] == s["images"] and r.keys() == s.keys() and all(r[k] == near[k] for k in num), (r, s)
    triangulate_scene(images, ref, tmp_path / "out", model=model, lift_config=LiftConfig(min_views=3))
    assert calls == [1, 1]  # other lifting options: rebuilt
    # a rerun with other options resumes from the cached features and matches
    res2 = triangulate_scene(images, ref, tmp_path / "out", model=model, lines=False)
    assert calls == [1, 1, 1]
    assert res2.reconstruction.num_points3D() > 500
    with pytest.raises(FileNotFoundError, match="not in"):
        triangulate_scene(tmp_path, ref, tmp_path / "bad", model=model)
    # pose-guided point matching (same features): more points, all consistent with the poses
    (tmp_path / "guided").mkdir()
    shutil.copy(tmp_path / "out" / "features.h5", tmp_path / "guided" / "features.h5")
    g = triangulate_scene(images, ref, tmp_path / "guided", model=model, lines=False, guided=True).summary()
    assert g["points3D"] > 1.2 * s["points3D"] and g["median_reprojection_error"] < 1.0, (g, s)

    # unknown poses, the embedded model: SfM recovers the cameras up to a similarity
    import pycolmap

    from plloc.mapping.reconstruction import reconstruct

    def sfm_run(name):  # the same features: reconstruct resumes from them
        (tmp_path / name).mkdir()
        shutil.copy(tmp_path / "out" / "features.h5", tmp_path / name / "features.h5")
        known = {"camera_model": "PINHOLE", "camera_params": [1050, 1050, 640, 480], "camera_mode": "single"}
        return reconstruct(images, tmp_path / name, model=model, lines=False, **known)

    sfm = sfm_run("sfm")
    gt = pycolmap.Reconstruction(str(ref))
    g = {im.name: im.projection_center() for im in gt.images.values()}
    e = {im.name: im.projection_center() for im in sfm.reconstruction.images.values() if im.has_pose}
    names = sorted(set(g) & set(e))
    assert len(names) == 8 and sfm.summary()["images_not_registered"] == 0
    A, B = np.array([e[n] for n in names]), np.array([g[n] for n in names])
    # (2026-12-21: this failed 2 times in 4 runs, all 8 images registered, residual 0.49-0.50 m:
    # COLMAP's mapper, unseeded, ended in a mirrored model at 0.7 px mean error in 4 of 24 seeds
    # on this scene, most of whose pairs verify as planar. reconstruct now seeds COLMAP and keeps
    # the best-fitting of 3 mapper runs: 0 of 24 base seeds failed, and reruns are identical)
    rec = sfm.reconstruction
    info = {"mean_reproj": rec.compute_mean_reprojection_error(), "points3D": rec.num_points3D()}
    residual = similarity_residual(A, B)
    assert residual < 0.01, (residual, info)  # metres, over a ~0.7 m camera path
    # seeded: a rerun on the same features gives the same model up to threaded arithmetic (the
    # bundle adjustment's threads: 2.9 mm apart once on 2026-12-22, on a 2-core machine; an
    # unseeded mapper's mirrored model is 0.5 m off)
    again = sfm_run("sfm2").reconstruction
    e2 = {im.name: im.projection_center() for im in again.images.values() if im.has_pose}
    assert sorted(e2) == names and similarity_residual(np.array([e2[n] for n in names]), A) < 5e-3


def test_mapper_attempts_keep_the_best_fit(tmp_path, monkeypatch, caplog):
    """Of several seeded mapper runs: the most registered images first, then the lowest mean
    reprojection error; disagreeing runs are reported."""
    import logging

    import pycolmap

    from plloc.mapping import reconstruction as rc

    class Rec:
        def __init__(self, n, err):
            self.n, self.err = n, err

        def num_reg_images(self):
            return self.n

        def compute_mean_reprojection_error(self):
            return self.err

    outcomes = {0: [Rec(8, 0.70), Rec(3, 0.2)], 1: [Rec(8, 0.28)], 2: [Rec(7, 0.10)], 5: [], 6: [Rec(4, 0.3)]}
    seeds = []

    def fake(db, images, out, options, **callbacks):
        seeds.append(options.random_seed)
        return dict(enumerate(outcomes[options.random_seed]))

    monkeypatch.setattr(pycolmap, "incremental_mapping", fake)
    conf = rc.ReconstructionConfig(attempts=3)
    (tmp_path / "a").mkdir()
    with caplog.at_level(logging.WARNING, logger=rc.logger.name):
        best = rc._incremental(tmp_path / "db", tmp_path, tmp_path / "a", conf)
    assert seeds == [0, 1, 2] and (best.n, best.err) == (8, 0.28)
    assert "disagree" in caplog.text
    (tmp_path / "b").mkdir()
    seeds.clear()
    one = rc._incremental(
        tmp_path / "db", tmp_path, tmp_path / "b", rc.ReconstructionConfig(seed=5, attempts=2)
    )
    assert seeds == [5, 6] and one.n == 4  # a run without a model is skipped
    (tmp_path / "c").mkdir()
    outcomes[5] = []
    assert (
        rc._incremental(
            tmp_path / "db", tmp_path, tmp_path / "c", rc.ReconstructionConfig(seed=5, attempts=1)
        )
        is None
    )
    with pytest.raises(ValueError, match="attempts"):
        rc.ReconstructionConfig(attempts=0)


def similarity_residual(A: np.ndarray, B: np.ndarray) -> float:
    """Max distance after the best similarity alignment of points A onto B (Umeyama)."""
    ma, mb = A.mean(0), B.mean(0)
    Ac, Bc = A - ma, B - mb
    U, S, Vt = np.linalg.svd(Bc.T @ Ac)
    D = np.diag([1, 1, np.sign(np.linalg.det(U @ Vt))])
    R = U @ D @ Vt
    s = np.trace(np.diag(S) @ D) / (Ac**2).sum()
    return float(np.linalg.norm(s * Ac @ R.T + mb - B, axis=1).max())


def test_adaptive_reprojection_limit(tmp_path):
    """3x the median point error of the first pass, floored at 2 px of the network's input
    (scaled to image pixels by what the features file says the network saw), capped by the
    user's limit; a file plloc did not extract (no extractor options) counts as scale 1."""
    from types import SimpleNamespace

    import h5py

    from plloc.io import write_features, write_header
    from plloc.mapping.triangulation import adaptive_reproj_limit, network_scale
    from plloc.types import Features

    def rec(errors):
        return SimpleNamespace(points3D={k: SimpleNamespace(error=e) for k, e in enumerate(errors)})

    assert adaptive_reproj_limit(rec([0.2, 0.3, 0.4]), 4.0) == 2.0  # exact poses: the floor
    assert adaptive_reproj_limit(rec([0.8, 0.9, 1.0]), 4.0) == pytest.approx(2.7)  # between
    assert adaptive_reproj_limit(rec([1.5, 2.0]), 4.0) == 4.0  # noisy poses: the user's limit
    assert adaptive_reproj_limit(rec([0.2, 0.3]), 4.0, scale=1.5) == 3.0  # network at 2/3 size
    assert adaptive_reproj_limit(rec([0.2]), 1.0) == 1.0  # never above the user's limit
    assert adaptive_reproj_limit(rec([]), 4.0) == 4.0
    f = Features(
        np.zeros((1, 2), np.float32), np.ones(1, np.float32), np.ones((1, 8), np.float32) / np.sqrt(8),
        np.zeros((0, 2, 2), np.float32), np.zeros(0, np.float32), np.zeros((0, 2, 8), np.float32),
        (1536, 1024),
    )  # fmt: skip
    for name, ext, expected in [
        ("resized.h5", {"resize": 1024, "max_side": 4096}, 1.5),
        ("full.h5", {"resize": None, "max_side": 4096}, 1.0),
        ("capped.h5", {"resize": None, "max_side": 768}, 2.0),
        ("hloc.h5", None, 1.0),
        ("enlarged.h5", {"resize": 2048, "max_side": 4096}, 1.0),  # upscaled: no finer limit
    ]:
        with h5py.File(tmp_path / name, "w") as h5:
            write_header(h5, {"stage": "features"} | ({"extractor": ext} if ext else {}))
            write_features(h5, "a.png", f)
        assert network_scale(tmp_path / name, ["a.png", "missing.png"]) == expected, name


def test_download_resumes_and_extracts(tmp_path):
    """Download code on a local file:// fixture (no network)."""
    import tarfile

    from plloc.datasets.download import extract, fetch, fetch_and_extract

    src = tmp_path / "src"
    (src / "scene" / "images").mkdir(parents=True)
    (src / "scene" / "images" / "a.txt").write_text("hello")
    arc = tmp_path / "scene.tar.gz"
    with tarfile.open(arc, "w:gz") as tf:
        tf.add(src / "scene", arcname="scene")
    dest = tmp_path / "dl" / "scene.tar.gz"
    # a partial file from a killed run is resumed (file:// has no ranges: restarted cleanly)
    dest.parent.mkdir()
    dest.with_name(dest.name + ".part").write_bytes(b"junk")
    fetch(arc.as_uri(), dest)
    assert dest.read_bytes() == arc.read_bytes() and not dest.with_name(dest.name + ".part").exists()
    out = extract(dest, tmp_path / "data")
    assert (out / "scene" / "images" / "a.txt").read_text() == "hello"
    with pytest.raises(ConnectionError, match="Cannot download"):
        fetch((tmp_path / "missing.7z").as_uri(), tmp_path / "x.7z")
    # once per archive, behind a marker; the archive is removed after unpacking
    calls = []
    args = (arc.as_uri(), tmp_path / "dl2" / "s.tar.gz", tmp_path / "d2", tmp_path / "d2" / ".done")
    assert fetch_and_extract(*args, after=lambda: calls.append(1))
    assert (tmp_path / "d2" / "scene" / "images" / "a.txt").is_file() and calls == [1]
    assert not (tmp_path / "dl2" / "s.tar.gz").exists()
    assert not fetch_and_extract(*args, after=lambda: calls.append(1)) and calls == [1]


def test_point_guided_proposals_rescue_degenerate_lines():
    """A 3D line parallel to the baseline has no two-view plane intersection; the points
    triangulated on it still give its 3D position."""
    K = np.array([[500.0, 0, 320], [0, 500, 240], [0, 0, 1]])
    seg3d = np.array([[-0.8, 0.3, 4.0], [0.8, 0.3, 4.0]])  # along x, like the camera motion
    views, obs = [], {}
    for k in range(4):
        R, t = np.eye(3), -np.array([0.2 * k, 0.0, 0.0])
        v = View(K, R, t, np.zeros((0, 2, 2)))
        p, _ = v.project(seg3d)
        v.lines = p[None]
        views.append(v)
        X = seg3d[0] + np.linspace(0.1, 0.9, 6)[:, None] * (seg3d[1] - seg3d[0])
        obs[k] = (v.project(X)[0], X)
    matches = {(a, b): np.array([[0, 0]]) for a in range(4) for b in range(a + 1, 4)}
    assert lift_lines(views, matches) == []  # degenerate without points
    tracks = lift_lines(views, matches, point_obs=obs)
    assert len(tracks) == 1 and tracks[0].num_views == 4
    d = np.linalg.norm(np.cross(tracks[0].segment - seg3d[0], [1.0, 0, 0]), axis=1)
    assert d.max() < 1e-3


def test_triangulate_cli_errors(tmp_path):
    from .test_cli import plloc_cli

    data, out = tmp_path / "data", tmp_path / "out"  # outputs never inside an input folder
    data.mkdir()

    proc = plloc_cli(
        "triangulate",
        "--dataset",
        "eth3d",
        "--scene",
        "courtyard",
        "--root",
        data,
        "-o",
        out / "o",
        check=False,
    )
    assert proc.returncode == 2 and "download_eth3d.py" in proc.stderr
    proc = plloc_cli(
        "triangulate",
        "--images",
        data,
        "--reference",
        data / "none",
        "-o",
        out / "o",
        check=False,
    )
    assert proc.returncode == 2 and "Reference model folder not found" in proc.stderr
    proc = plloc_cli(
        "reconstruct", "--images", data, "-o", out / "o", "--camera-params", "a,b", check=False
    )
    assert proc.returncode == 2 and "comma-separated numbers" in proc.stderr


@pytest.mark.slow
def test_depth_corrected_map_points(tmp_path):
    """Registered depth moves triangulated points onto the true surfaces."""
    import pycolmap

    import plloc
    from plloc.datasets.localize_7scenes import build_map
    from plloc.mapping.depth import read_depth_png
    from plloc.synthetic import write_7scenes

    root = tmp_path / "7scenes"
    write_7scenes(root / "synth", n_train=8, n_test=1)
    model = plloc.load_model(max_keypoints=1024, device="cpu")
    errs = {}
    for label, depth in (("triangulated", None), ("depth", root / "synth")):  # one folder: the map is
        m = build_map(root, "synth", tmp_path / "out", model, depth_dir=depth)  # rebuilt, features kept
        rec = pycolmap.Reconstruction(str(m / "model"))
        errs[label] = surface_distance(make_scene(0), np.array([p.xyz for p in rec.points3D.values()]))
        assert rec.num_points3D() > 200
    # depth PNGs hold millimetres: corrected points sit within ~1 mm of the surfaces
    assert np.median(errs["depth"]) < 0.002 < np.median(errs["triangulated"])
    assert (errs["depth"] < 0.01).mean() > 0.99
    png = root / "synth" / "seq-01" / "frame-000000.depth.png"
    d = read_depth_png(png)
    assert d.dtype == np.float32 and d.shape == (480, 640) and d.max() < 20
    # the map is reused while the depth maps are unchanged, and rebuilt when one changes
    record = (m / "map.json").read_bytes()
    build_map(root, "synth", tmp_path / "out", model, depth_dir=root / "synth")
    assert (m / "map.json").read_bytes() == record
    raw = cv2.imread(str(png), cv2.IMREAD_UNCHANGED)
    raw[raw > 0] += 1
    cv2.imwrite(str(png), raw)
    build_map(root, "synth", tmp_path / "out", model, depth_dir=root / "synth")
    assert (m / "map.json").read_bytes() != record
    with pytest.raises(FileNotFoundError, match="Depth folder"):
        build_map(root, "synth", tmp_path / "bad", model, depth_dir=tmp_path / "nope")


def test_sample_depth_is_bilinear_except_across_edges():
    from plloc.mapping.depth import sample_depth

    depth = np.array([[2.0, 2.02, 5.0], [2.0, 2.02, 5.0]], np.float32)
    # COLMAP pixels: (1.0, 1.0) is halfway between the centres of columns 0 and 1
    d = sample_depth(depth, np.array([[1.0, 1.0], [0.5, 0.5], [1.9, 1.0], [2.2, 1.0]]))
    assert d[0] == pytest.approx(2.01, abs=1e-6) and d[1] == pytest.approx(2.0)
    assert d[2] == pytest.approx(2.02) and d[3] == pytest.approx(5.0)  # nearest across the edge


@pytest.mark.slow
def test_distorted_cameras_are_undistorted_for_lines(tmp_path):
    """A reference model with OPENCV cameras: verification and line lifting work on
    undistorted coordinates, so the 3D lines land on the true surfaces and reproject onto
    the raw (distorted) 2D lines they came from."""

    import plloc
    from plloc.evaluation_lines3d import synthetic_line_metrics
    from plloc.io import read_features
    from plloc.mapping.triangulation import triangulate_scene
    from plloc.synthetic import ETH3D_K, write_eth3d

    K = ETH3D_K.copy()
    K[:2] *= 0.5
    write_eth3d(tmp_path / "eth3d", n_images=8, width=640, height=480, K=K, n_scan=1000,
                distortion=(-0.12, 0.03, 0.001, -0.001))  # fmt: skip
    images, ref = scene_paths(tmp_path / "eth3d", "synthetic")
    model = plloc.load_model(max_keypoints=1024, device="cpu")
    res = triangulate_scene(images, ref, tmp_path / "out", model=model, lift_config=LiftConfig(min_views=3))
    assert res.reconstruction.cameras[1].model.name == "OPENCV"
    assert res.summary()["points3D"] > 300 and len(res.line_tracks) >= 10
    m = synthetic_line_metrics(np.array([t.segment for t in res.line_tracks]), make_scene(0, (4.0, 5.0, 2.6)))
    assert m["precision@5mm"] >= 0.85  # the same scene with pinhole cameras: 0.91
    # reprojection through the distorted camera onto the raw detections
    cam = res.reconstruction.cameras[1]
    names = sorted(im.name for im in res.reconstruction.images.values())
    by_name = {im.name: im for im in res.reconstruction.images.values()}
    errs = []
    for t in res.line_tracks:
        for img, li in t.supports:
            im = by_name[names[img]]
            raw = read_features(tmp_path / "out" / "features.h5", im.name).lines[li].astype(np.float64)
            P = np.asarray(im.cam_from_world().matrix())
            # the 3D line (beyond the segment's extent too), densely sampled
            samples = t.segment[0] + np.linspace(-1, 2, 600)[:, None] * (t.segment[1] - t.segment[0])
            xc = samples @ P[:, :3].T + P[:, 3]
            xc = xc[xc[:, 2] > 1e-3]
            proj = np.asarray(cam.img_from_cam(np.ascontiguousarray(xc)))
            errs += [np.min(np.linalg.norm(proj - e, axis=1)) for e in raw]  # endpoints to the curve
    assert np.median(errs) < 1.0 and np.percentile(errs, 90) < 3.0


def test_download_scripts_know_the_published_files():
    import importlib.util
    from pathlib import Path

    spec = importlib.util.spec_from_file_location(
        "dl7", Path(__file__).resolve().parents[1] / "datasets" / "download_7scenes.py"
    )
    dl = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(dl)
    assert set(dl.HLOC_GT) == {"7scenes_sfm_triangulated.zip", "7scenes_densevlad_retrieval_top_10.zip"}
    url = dl.gdrive_url(dl.HLOC_GT["7scenes_sfm_triangulated.zip"])
    assert url.startswith("https://drive.usercontent.google.com/download?id=1cu6KUR7") and "confirm=t" in url


def test_top_view_survives_far_outliers(tmp_path):
    """A stray 3D point, line or camera far from the map (seen in an SfM run of 50 views)
    overflowed OpenCV's int32 drawing coordinates and crashed the export."""
    from plloc.mapping.export import top_view_png

    rng = np.random.default_rng(0)
    pts = rng.normal(size=(500, 3))
    pts[0], pts[1] = [1e12, 0, 0], [np.nan, 0, 0]
    segs = rng.normal(size=(50, 2, 3))
    segs[0, 1] = [0, 1e12, 0]
    cams = [np.c_[np.eye(3), [0, 0, 5]], np.c_[np.eye(3), [1e12, 0, 0]]]
    path = top_view_png(tmp_path / "t.png", pts, segs, cams)
    img = cv2.imread(str(path))
    assert img.shape == (1000, 1000, 3) and (img < 200).any()  # the inliers are drawn


def _merge_tests_pass(seg_i, seg_j):
    """The geometric tests of ``_merge_collinear`` for the pair (i, j), written out."""
    u = (seg_i[1] - seg_i[0]) / np.linalg.norm(seg_i[1] - seg_i[0])
    li, lj = (np.linalg.norm(s[1] - s[0]) for s in (seg_i, seg_j))
    rel = seg_j.mean(0) - seg_i[0]
    if np.linalg.norm(rel - (rel @ u) * u) > 0.02 * max(li, lj):
        return False
    t = (seg_j - seg_i[0]) @ u
    return max(t.min(), 0) <= min(t.max(), li) + 0.1 * li


def test_merge_candidates_hold_every_mergeable_pair():
    """The k-d tree candidates of the collinear-track merge (linear in the number of tracks)
    contain every pair the merge's own tests accept, in the order the all-pairs scan had."""
    from plloc.mapping.lines3d import _merge_candidates, _ranges

    rng = np.random.default_rng(0)
    segs = []
    for _ in range(60):  # edges cut into overlapping, touching and separate fragments
        c, d = rng.uniform(-3, 3, 3), rng.normal(size=3)
        d /= np.linalg.norm(d)
        length = rng.uniform(0.05, 2.0)
        for _ in range(rng.integers(1, 6)):
            a = rng.uniform(-0.3, 1.0) * length
            b = a + rng.uniform(0.02, 1.2) * length
            jitter = rng.normal(0, 0.002, (2, 3))
            segs.append(np.stack([c + a * d, c + b * d]) + jitter)
    segs = np.array(segs)
    d = segs[:, 1] - segs[:, 0]
    ln = np.linalg.norm(d, axis=1)
    u = d / ln[:, None]
    cand = _merge_candidates(segs.mean(1), ln, u, 2.0)
    assert len(cand) and (np.diff(cand[:, 0]) >= 0).all()
    assert [tuple(p) for p in cand] == sorted(tuple(p) for p in cand)
    got = {tuple(p) for p in cand.tolist()}
    cos = np.abs(u @ u.T) >= np.cos(np.radians(2.0))
    want = set()
    for i in range(len(segs)):
        for j in range(i + 1, len(segs)):
            if cos[i, j] and _merge_tests_pass(segs[i], segs[j]):
                want.add((i, j))
    assert len(want) > 20 and want <= got
    assert len(got) < 0.05 * len(segs) ** 2  # a neighbourhood, not all pairs

    starts, stops = np.array([2, 5, 9, 0]), np.array([4, 5, 12, 1])
    assert _ranges(starts, stops).tolist() == [2, 3, 9, 10, 11, 0]


def test_vlad_vocabulary_from_a_sample_equals_the_concatenated_sample():
    """``VLAD.fit`` draws its k-means sample from the rows of all images' descriptors without
    concatenating them (a 2000-image map: 2 GB); the sample, so the vocabulary, is the one
    the concatenation gave (cached vocabularies stay valid)."""
    from scipy.cluster.vq import kmeans2

    from plloc.retrieval import VLAD

    rng = np.random.default_rng(1)
    descs = [rng.normal(size=(int(rng.integers(0, 300)), 16)).astype(np.float16) for _ in range(200)]
    data = np.concatenate([x for x in descs if len(x)]).astype(np.float32)
    pick = np.random.default_rng(0).choice(len(data), 5000, replace=False)
    want, _ = kmeans2(data[pick].astype(np.float64), 8, minit="++", seed=0, iter=20)
    got = VLAD.fit(descs, k=8, max_samples=5000).centers
    np.testing.assert_allclose(got, want, atol=1e-6)
