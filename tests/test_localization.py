"""Localization: VLAD retrieval, the 7-Scenes pipeline on a synthetic scene, CLI paths."""

import shutil

import numpy as np
import pytest

from plloc.retrieval import VLAD

from .test_cli import plloc_cli


def test_vlad_retrieves_the_right_image():
    rng = np.random.default_rng(0)
    db = [rng.normal(size=(300, 16)).astype(np.float32) for _ in range(6)]
    db = [d / np.linalg.norm(d, axis=1, keepdims=True) for d in db]
    vlad = VLAD.fit(db, k=8)
    g = np.stack([vlad.encode(d) for d in db])
    for i, d in enumerate(db):
        q = d[rng.permutation(300)[:200]] + 0.05 * rng.normal(size=(200, 16)).astype(np.float32)
        assert vlad.top_k(vlad.encode(q), g, [f"im{k}" for k in range(6)], 1) == [f"im{i}"]
    with pytest.raises(ValueError, match="at least"):
        VLAD.fit([db[0][:3]], k=8)


@pytest.mark.slow
def test_localize_synthetic_7scenes(tmp_path):
    from plloc.synthetic import write_7scenes

    root = tmp_path / "7scenes"
    write_7scenes(root / "synth", n_train=14, n_test=6)
    out = tmp_path / "out"
    proc = plloc_cli(
        "localize",
        "--scene",
        "synth",
        "--root",
        root,
        "-o",
        out,
        "--max-keypoints",
        1024,
        "--num-retrieved",
        5,
    )
    rows = {ln.split()[0]: ln.split()[1:] for ln in proc.stdout.splitlines() if ln.startswith("points")}
    recall_lines = float(rows["points+lines"][4])
    assert recall_lines >= 0.95 and float(rows["points"][4]) >= 0.95
    poses = (out / "poses_points_lines.txt").read_text().splitlines()
    assert len(poses) == 6 and len(poses[0].split()) == 8
    assert (out / "map" / "lines.obj").is_file()
    # the stage table (printed and in timings.json): every stage, with its item count
    import json

    stages = {s["stage"]: s for s in json.loads((out / "timings.json").read_text())}
    assert stages["map features"]["count"] == 14 and stages["query features"]["count"] == 6
    for need in ("map matching", "COLMAP triangulation", "line lifting", "map load + VLAD", "query poses"):
        assert stages[need]["seconds"] >= 0 and stages[need]["peak_rss_mb"] > 0
    assert "query matching" in proc.stdout and "peak RSS MB" in proc.stdout
    # a rerun takes the journaled queries (same map, model, options, images) instead of
    # localizing them again, and writes the same poses
    assert len((out / "queries.jsonl").read_text().splitlines()) == 6
    first = (out / "poses_points_lines.txt").read_text()
    plloc_cli("localize", "--scene", "synth", "--root", root, "-o", out, "--max-keypoints", 1024,
              "--num-retrieved", 5)  # fmt: skip
    stages = {s["stage"]: s for s in json.loads((out / "timings.json").read_text())}
    assert stages["query features"]["count"] == 0 and (out / "poses_points_lines.txt").read_text() == first
    assert "COLMAP triangulation" not in stages and "line lifting" not in stages  # the map is reused too

    # one matching per query for both pose solvers gives the poses of two separate runs
    from plloc import load_model
    from plloc.localization import LocalizationConfig, LocalizationMap, localize, localize_variants
    from plloc.synthetic import DEFAULT_K

    lmap = LocalizationMap.load(out / "map")
    by_image = {}
    for n, li in lmap.line_segments:
        by_image.setdefault(n, set()).add(li)
    for n in lmap.names:
        assert set(lmap.mapped(n)[2].tolist()) == by_image.get(n, set())
    model = load_model(max_keypoints=1024)
    qs = {n: root / "synth" / n for n in ("seq-02/frame-000001.color.png", "seq-02/frame-000004.color.png")}
    cam = {"model": "PINHOLE", "width": 640, "height": 480,
           "params": [DEFAULT_K[0, 0], DEFAULT_K[1, 1], DEFAULT_K[0, 2], DEFAULT_K[1, 2]]}  # fmt: skip
    cams = dict.fromkeys(qs, cam)
    clock = {}
    both = localize_variants(model, lmap, qs, cams, {"p": False, "pl": True}, timings=clock)
    assert set(clock) == {"extract", "match", "pose"} and clock["extract"] > 0
    for label, use_lines in (("p", False), ("pl", True)):
        alone = localize(model, lmap, qs, cams, config=LocalizationConfig(use_lines=use_lines))
        for n in qs:
            assert both[label][n].ok and alone[n].ok
            np.testing.assert_allclose(both[label][n].t, alone[n].t, atol=1e-9)
            assert both[label][n].num_point_inliers == alone[n].num_point_inliers

    # your own queries against the map: hloc-style intrinsics file, pose + status files
    names = ["seq-02/frame-000000.color.png", "seq-02/frame-000003.color.png"]
    intr = tmp_path / "queries.txt"
    intr.write_text("".join(f"{n} PINHOLE 640 480 525 525 320 240\n" for n in names))
    res = tmp_path / "poses.txt"
    own = tmp_path / "own"  # a folder of the queries alone (every image in it is a query)
    for n in names:
        (own / n).parent.mkdir(parents=True, exist_ok=True)
        shutil.copy(root / "synth" / n, own / n)
    proc = plloc_cli(
        "localize",
        "--map",
        out / "map",
        "--queries",
        own,
        "--intrinsics",
        intr,
        "-o",
        res,
        "--max-keypoints",
        1024,
    )
    assert "2/2 queries localized" in proc.stdout
    # a rerun resumes from the journal next to the output (the same poses, nothing localized)
    first = res.read_text()
    journal = tmp_path / "poses.txt.queries.jsonl"
    assert len(journal.read_text().splitlines()) == 2
    proc = plloc_cli("localize", "--map", out / "map", "--queries", own, "--intrinsics", intr,
                     "-o", res, "--max-keypoints", 1024)  # fmt: skip
    assert "2 of 2 queries resumed" in proc.stderr and res.read_text() == first
    gt = {ln.split()[0]: ln.split()[1:] for ln in poses}
    mine = {ln.split()[0]: np.array(ln.split()[1:], float) for ln in res.read_text().splitlines()}
    for n in names:
        assert np.abs(mine[n][4:] - np.array(gt[n][4:], float)).max() < 0.05  # same poses as the scene run
    status = [
        ln for ln in res.with_name("poses.txt.status").read_text().splitlines() if not ln.startswith("#")
    ]
    assert len(status) == 2 and all(" ok " in ln for ln in status)
    # bad queries are reported as failed (with the reason) and do not stop the others:
    # intrinsics for another image size, an unreadable image, a picture of another scene
    import cv2

    from plloc.sample import sample_image

    qdir = tmp_path / "queries"
    (qdir / "seq-02").mkdir(parents=True)
    for n in names:
        shutil.copy(root / "synth" / n, qdir / n)
    (qdir / "broken.png").write_bytes(b"not a png")
    cv2.imwrite(str(qdir / "elsewhere.png"), sample_image(640, 480, seed=3))
    intr.write_text(
        f"{names[0]} PINHOLE 640 480 525 525 320 240\n{names[1]} PINHOLE 1280 960 1050 1050 640 480\n"
        "broken.png PINHOLE 640 480 525 525 320 240\nelsewhere.png PINHOLE 640 480 525 525 320 240\n"
    )
    proc = plloc_cli(
        "localize", "--map", out / "map", "--queries", qdir, "--intrinsics", intr, "-o", res,
        "--max-keypoints", 1024,
    )  # fmt: skip
    assert "1/4 queries localized" in proc.stdout
    st = {
        ln.split()[0]: ln for ln in res.with_name("poses.txt.status").read_text().splitlines() if ln[0] != "#"
    }
    assert " ok " in st[names[0]] and "1280 x 960 images but the image is 640 x 480" in st[names[1]]
    assert "failed" in st["broken.png"] and "failed" in st["elsewhere.png"]
    assert len(res.read_text().splitlines()) == 1
    pairs = tmp_path / "retrieval.txt"
    pairs.write_text(f"unknown.png {names[0]}\n")
    proc = plloc_cli(
        "localize", "--map", out / "map", "--queries", qdir, "--intrinsics", intr, "-o", res,
        "--retrieval", pairs, check=False,
    )  # fmt: skip
    assert proc.returncode == 2 and "have no intrinsics" in proc.stderr
    intr.write_text("".join(f"{n} PINHOLE 640 480 525 525 320 240\n" for n in names))
    # queries through a smaller network input (--resize): same poses within a few cm
    proc = plloc_cli(
        "localize", "--map", out / "map", "--queries", own, "--intrinsics", intr,
        "-o", tmp_path / "new" / "small.txt", "--max-keypoints", 1024, "--resize", 480,
    )  # fmt: skip
    assert "2/2 queries localized" in proc.stdout
    small = {
        ln.split()[0]: np.array(ln.split()[1:], float)
        for ln in (tmp_path / "new" / "small.txt").read_text().splitlines()
    }
    for n in names:
        assert np.abs(small[n][4:] - np.array(gt[n][4:], float)).max() < 0.05
    # the map's triangulation: the adaptive observation filter tightened on the exact poses;
    # --no-adaptive-limit rebuilds the map (other options) at COLMAP's 4 px
    assert 2.0 <= json.loads((out / "map" / "map.json").read_text())["reproj_limit"] < 4.0
    plloc_cli("localize", "--scene", "synth", "--root", root, "-o", out, "--max-keypoints", 1024,
              "--num-retrieved", 5, "--no-adaptive-limit")  # fmt: skip
    stages = {s["stage"]: s for s in json.loads((out / "timings.json").read_text())}
    assert "COLMAP triangulation" in stages
    assert json.loads((out / "map" / "map.json").read_text())["reproj_limit"] == 4.0


def test_localize_errors(tmp_path):
    data, out = tmp_path / "data", tmp_path / "out"  # outputs never inside an input folder
    data.mkdir()
    proc = plloc_cli("localize", "--scene", "stairs", "--root", data, "-o", out / "o", check=False)
    assert proc.returncode == 2 and "download_7scenes.py" in proc.stderr
    intr = tmp_path / "q.txt"
    intr.write_text("a.png PINHOLE 640\n")
    proc = plloc_cli(
        "localize",
        "--map",
        data,
        "--queries",
        data,
        "--intrinsics",
        intr,
        "-o",
        out / "p.txt",
        check=False,
    )
    assert proc.returncode == 2 and "expected 'name MODEL WIDTH HEIGHT" in proc.stderr


@pytest.mark.slow
def test_published_7scenes_protocol(tmp_path):
    """hloc's layout of the published protocol: a COLMAP model of all frames (SfM pseudo
    ground truth, here the true poses in a world shifted by 30 cm), list_test.txt and
    DenseVLAD-style retrieval pairs. The map and the evaluation use the model's poses."""
    import pycolmap

    from plloc.datasets.sevenscenes import read_camera, read_split, reference_model
    from plloc.synthetic import write_7scenes

    root = tmp_path / "7scenes"
    write_7scenes(root / "synth", n_train=14, n_test=4)
    train, test = read_split(root, "synth", "Train"), read_split(root, "synth", "Test")
    offset = np.array([0.3, 0.0, 0.0])  # x_world' = x_world + offset
    shifted = {n: np.c_[P[:, :3], P[:, 3] - P[:, :3] @ offset] for n, P in {**train, **test}.items()}
    ref = root / "7scenes_sfm_triangulated" / "synth" / "triangulated"
    rec = reference_model(shifted, read_camera(root / "synth"), ref)
    rec.write(str(ref))  # hloc distributes binary models
    (ref / "list_test.txt").write_text("".join(f"{n}\n" for n in sorted(test)))
    centres = {n: -P[:, :3].T @ P[:, 3] for n, P in train.items()}
    pairs = root / "7scenes_densevlad_retrieval_top_10" / "synth_top10.txt"
    pairs.parent.mkdir(parents=True)
    rows = []
    for q, P in sorted(test.items()):
        c = -P[:, :3].T @ P[:, 3]
        rows += [f"{q} {n}\n" for n in sorted(centres, key=lambda m: np.linalg.norm(centres[m] - c))[:4]]
    pairs.write_text("".join(rows))
    out = tmp_path / "out"
    proc = plloc_cli(
        "localize", "--scene", "synth", "--root", root, "--reference", ref, "--retrieval", pairs,
        "-o", out, "--max-keypoints", 1024,
    )  # fmt: skip
    rows = {ln.split()[0]: ln.split()[1:] for ln in proc.stdout.splitlines() if ln.startswith("points")}
    assert float(rows["points"][4]) >= 0.75 and float(rows["points"][2]) < 5  # cm, in the model's frame
    m = pycolmap.Reconstruction(str(out / "map" / "model"))
    assert m.num_images() == 14  # the training frames of the model
    got = {
        ln.split()[0]: np.array(ln.split()[1:], float)
        for ln in (out / "poses_points.txt").read_text().splitlines()
    }
    for n in test:  # poses are in the shifted frame: the raw ones are 30 cm away
        if n in got:
            assert np.abs(got[n][4:] - shifted[n][:, 3]).max() < 0.05


def test_query_journal_reuses_only_entries_of_the_same_inputs(tmp_path):
    from plloc.journal import QueryJournal
    from plloc.pose import PoseResult

    img = tmp_path / "q.png"
    img.write_bytes(b"image one")
    cam = {"model": "PINHOLE", "width": 640, "height": 480, "params": np.array([500.0, 500, 320, 240])}
    path, ctx = tmp_path / "queries.jsonl", {"map": "abc", "config": {"num_retrieved": 10}}
    j = QueryJournal(path, ctx)
    k = j.key("q.png", img, cam, None)
    R = np.linalg.qr(np.random.default_rng(0).normal(size=(3, 3)))[0]
    res = {"points": PoseResult("ok", "", R, np.array([0.1, 0.2, 1 / 3]), 120, 0),
           "points+lines": PoseResult("failed", "too few inliers")}  # fmt: skip
    j.add(k, res)
    with open(path, "a") as f:
        f.write('{"key": "cut by a kill", "resu')  # a half-written last line
    j2 = QueryJournal(path, ctx)
    assert path.read_text().endswith("}\n")  # the torn line is cut, not appended to
    j2.add("k2", {"points": PoseResult("failed", "no retrieved image is in the map")})
    assert set(QueryJournal(path, ctx).entries) == {k, "k2"}
    got = j2.get(k, {"points": False, "points+lines": True})
    assert got["points"].ok and np.array_equal(got["points"].R, R) and got["points"].t[2] == 1 / 3
    assert got["points"].num_point_inliers == 120 and got["points+lines"].reason == "too few inliers"
    assert j2.get(k, {"points": False}) is None  # other variants: localized again
    other_ctx = QueryJournal(path, {**ctx, "config": {"num_retrieved": 5}})
    assert other_ctx.key("q.png", img, cam, None) != k
    assert j2.key("q.png", img, {**cam, "width": 800}, None) != k
    assert j2.key("q.png", img, cam, ["db1.png"]) != k
    img.write_bytes(b"image two")
    assert j2.key("q.png", img, cam, None) != k
    from plloc.journal import pose_code_identity

    code = pose_code_identity()  # journaled results of other matching / pose code are not reused
    assert "plloc.pose" in code["sources"] and len(code["sources"]["plloc.localization"]) == 64
    j2.keep_only([k])
    assert len(path.read_text().splitlines()) == 1
    assert QueryJournal(path, ctx, overwrite=True).entries == {} and not path.exists()


def test_stage_log_is_written_after_each_stage(tmp_path):
    import json

    from plloc.runtime import format_stages, stage, stage_log

    f = tmp_path / "timings.json"
    stage_log(clear=True, file=f)
    with stage("first", 3):
        pass
    assert [s["stage"] for s in json.loads(f.read_text())] == ["first"]  # before the run ends
    with pytest.raises(RuntimeError), stage("second"):
        raise RuntimeError("a stage that fails is still logged")
    got = stage_log(clear=True)
    assert [s["stage"] for s in got] == ["first", "second"] and got[0]["count"] == 3
    assert "first" in format_stages(got) and stage_log() == []
    with stage("after"):
        pass
    assert len(json.loads(f.read_text())) == 2  # cleared: the old file is no longer written
    stage_log(clear=True)


def test_mapped_features_of_an_image_without_3d_lines():
    """A database image none of whose lines has a 3D line (few frames, short edges) still
    gives its mapped features; reshaping its empty line descriptors with -1 raised
    "cannot reshape array of size 0" and stopped the whole localization."""
    from plloc.localization import LocalizationMap
    from plloc.types import Features

    rng = np.random.default_rng(0)
    f = Features(
        rng.uniform(0, 100, (5, 2)).astype(np.float32), np.ones(5, np.float32),
        rng.normal(size=(5, 8)).astype(np.float32), rng.uniform(0, 100, (3, 2, 2)).astype(np.float32),
        np.ones(3, np.float32), rng.normal(size=(3, 2, 8)).astype(np.float32), (100, 100),
    )  # fmt: skip
    seg = np.zeros((2, 3))
    lmap = LocalizationMap(
        ["a.png", "b.png"], {"a.png": f, "b.png": f},
        {"a.png": np.array([0, -1, 1, -1, -1]), "b.png": np.full(5, -1)},
        {0: np.zeros(3), 1: np.ones(3)}, {("a.png", 2): seg, ("a.png", 0): seg}, None, np.zeros((2, 1)),
    )  # fmt: skip
    sub, kp, ln = lmap.mapped("b.png")
    assert len(kp) == 0 and sub.lines.shape == (0, 2, 2) and sub.line_descriptors.shape == (0, 2, 8)
    sub, kp, ln = lmap.mapped("a.png")
    assert kp.tolist() == [0, 2] and ln.tolist() == [0, 2]
    np.testing.assert_array_equal(sub.line_descriptors, f.line_descriptors[[0, 2]])
