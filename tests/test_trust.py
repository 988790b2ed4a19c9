"""Trust (issue 48): no command destroys an input, mismatched parts are refused, intrinsics
are checked, odd files and sizes give one-line errors, stored data is verified on read."""

import json
import os
import shutil
import subprocess
import sys

import cv2
import h5py
import numpy as np
import pytest
import torch

import plloc
from plloc import extract
from plloc.cli import main
from plloc.sample import sample_image

from .test_cli import plloc_cli


def _png(path, w=160, h=120, seed=0):
    path.parent.mkdir(parents=True, exist_ok=True)
    cv2.imwrite(str(path), sample_image(w, h, seed=seed))
    return path


@pytest.fixture()
def inputs(tmp_path):
    """One file or folder of every input kind (contents are never read: the rule comes first)."""
    d = {"images": tmp_path / "images", "map": tmp_path / "map", "ref": tmp_path / "ref"}
    _png(d["images"] / "a.png")
    d["image"] = d["images"] / "a.png"
    for k, name in (("features", "features.h5"), ("matches", "matches.h5"), ("pairs", "pairs.txt"),
                    ("intrinsics", "queries.txt"), ("retrieval", "retrieval.txt"), ("weights", "w.pt"),
                    ("config", "train.json"), ("list", "list.txt"), ("homography", "H.txt")):  # fmt: skip
        d[k] = tmp_path / name
        d[k].write_text("x\n")
    d["map"].mkdir()
    (d["map"] / "map.json").write_text("{}")
    d["ref"].mkdir()
    (d["ref"] / "cameras.txt").write_text("")
    d["queries"] = d["images"]
    return d


def _cases(d):
    """(argv, the path that must appear in the message) for every command and input kind."""
    loc = ["localize", "--map", d["map"], "--queries", d["queries"], "--intrinsics", d["intrinsics"],
           "--retrieval", d["retrieval"]]  # fmt: skip
    tri = ["triangulate", "--images", d["images"], "--reference", d["ref"]]
    return [
        (["extract", d["images"], "-o", d["images"] / "f.h5"], d["images"]),
        (["extract", d["images"], "-o", d["weights"], "--weights", d["weights"]], d["weights"]),
        (["lines", d["image"], "-o", d["image"]], d["image"]),
        (["pairs", "--image-dir", d["images"], "-o", d["images"] / "pairs.txt"], d["images"]),
        (["pairs", "--features", d["features"], "--retrieval", "2", "-o", d["features"]], d["features"]),
        (["pairs", "--model", d["ref"], "-o", d["ref"] / "images.txt"], d["ref"]),
        (["match", d["features"], "--exhaustive", "-o", d["features"]], d["features"]),
        (["match", d["features"], "--pairs", d["pairs"], "-o", d["pairs"]], d["pairs"]),
        (
            ["show", "a.png", "--image-dir", d["images"], "--features", d["features"], "-o", d["features"]],
            d["features"],
        ),  # fmt: skip
        (
            [
                "show",
                "a.png",
                "b.png",
                "--image-dir",
                d["images"],
                "--features",
                d["features"],
                "--matches",
                d["matches"],
                "-o",
                d["matches"],
            ],
            d["matches"],
        ),  # fmt: skip
        ([*tri, "-o", d["ref"]], d["ref"]),
        ([*tri, "-o", d["images"] / "map"], d["images"]),
        ([*tri, "--image-list", d["list"], "-o", d["list"]], d["list"]),
        ([*tri, "--features", d["features"], "-o", d["features"]], d["features"]),
        (
            ["triangulate", "--images", d["images"], "--reference", d["map"] / "model", "-o", d["map"]],
            d["map"] / "model",
        ),  # fmt: skip
        (["reconstruct", "--images", d["images"], "-o", d["images"]], d["images"]),
        (["reconstruct", "--images", d["images"], "-o", d["images"] / "sfm"], d["images"]),
        ([*loc, "-o", d["intrinsics"]], d["intrinsics"]),
        ([*loc, "-o", d["image"]], d["images"]),
        ([*loc, "-o", d["retrieval"]], d["retrieval"]),
        ([*loc, "-o", d["map"] / "map.json"], d["map"]),
        ([*loc, "-o", d["tmp"] / "w.pt", "--weights", d["weights"]], d["weights"]),
        (["convert", d["features"], "--to", "hloc", "-o", d["features"]], d["features"]),
        (
            ["convert", d["matches"], "--to", "hloc", "--features", d["features"], "-o", d["features"]],
            d["features"],
        ),  # fmt: skip
        (["train", d["config"], "--out", d["config"]], d["config"]),
        (["export", d["weights"], "-o", d["weights"]], d["weights"]),
    ]


def test_an_output_is_never_an_input(inputs, tmp_path, capsys):
    inputs["tmp"] = tmp_path
    (inputs["map"] / "model").mkdir()
    for argv, named in _cases(inputs):
        before = {p: p.read_bytes() for p in tmp_path.rglob("*") if p.is_file()}
        rc = main([str(a) for a in argv])
        err = capsys.readouterr().err
        assert rc == 2 and str(named) in err and "Traceback" not in err, (argv, err)
        assert "output" in err or "input" in err, (argv, err)
        assert {p: p.read_bytes() for p in tmp_path.rglob("*") if p.is_file()} == before, argv
    # the rule through the real entry point, for the case that destroyed a map
    loc = ["localize", "--map", inputs["map"], "--queries", inputs["queries"], "--intrinsics"]
    proc = plloc_cli(*loc, inputs["intrinsics"], "-o", inputs["map"] / "map.json", check=False)
    assert proc.returncode == 2 and "lies inside the input folder" in proc.stderr
    assert (inputs["map"] / "map.json").read_text() == "{}"


# ---- the map and its queries --------------------------------------------------------------


@pytest.fixture(scope="module")
def scene_map(tmp_path_factory):
    """A small synthetic 7-Scenes map (embedded model, 1024 keypoints) and its scene folder."""
    from plloc.datasets import localize_7scenes
    from plloc.synthetic import write_7scenes

    root = tmp_path_factory.mktemp("trust") / "7scenes"
    write_7scenes(root / "synth", n_train=10, n_test=3)
    model = plloc.load_model(max_keypoints=1024)
    out = root.parent / "out"
    map_dir = localize_7scenes.build_map(root, "synth", out, model)
    return map_dir, root / "synth"


QUERIES = ("seq-02/frame-000000.color.png", "seq-02/frame-000001.color.png")
CAM = "PINHOLE 640 480 525 525 320 240"


def _query_dir(scene, dst, names=QUERIES):
    for n in names:
        (dst / n).parent.mkdir(parents=True, exist_ok=True)
        shutil.copy(scene / n, dst / n)
    return dst


@pytest.mark.slow
def test_localize_map_refuses_another_extractor(scene_map, tmp_path, random_checkpoint):
    from plloc.localization import LocalizationMap

    map_dir, scene = scene_map
    lmap = LocalizationMap.load(map_dir)
    lmap.check_extractor(plloc.load_model(max_keypoints=512, resize=480))  # free options pass
    with pytest.raises(ValueError, match="other weights.*omit --weights"):
        lmap.check_extractor(plloc.load_model(random_checkpoint))
    with pytest.raises(ValueError, match="nms_radius 3 here, None in the map: omit --nms-radius"):
        lmap.check_extractor(plloc.load_model(max_keypoints=1024, nms_radius=3))
    qdir = _query_dir(scene, tmp_path / "q")
    intr = tmp_path / "q.txt"
    intr.write_text("".join(f"{n} {CAM}\n" for n in QUERIES))
    proc = plloc_cli("localize", "--map", map_dir, "--queries", qdir, "--intrinsics", intr,
                     "-o", tmp_path / "p.txt", "--weights", random_checkpoint, check=False)  # fmt: skip
    assert proc.returncode == 2 and "not the one that made the map's features" in proc.stderr
    assert "Traceback" not in proc.stderr and not (tmp_path / "p.txt").exists()


@pytest.mark.slow
def test_localize_map_reports_every_query(scene_map, tmp_path):
    """One line per query with its inliers; a query image without intrinsics fails (not
    dropped); the status file gives the figures of the intrinsics check."""
    map_dir, scene = scene_map
    qdir = _query_dir(scene, tmp_path / "q")
    intr = tmp_path / "q.txt"
    intr.write_text(f"{QUERIES[0]} {CAM}\n")
    res = tmp_path / "poses.txt"
    proc = plloc_cli("localize", "--map", map_dir, "--queries", qdir, "--intrinsics", intr, "-o", res,
                     "--max-keypoints", 1024)  # fmt: skip
    assert "1/2 queries localized" in proc.stdout
    lines = {ln.split(":")[0].strip(): ln for ln in proc.stdout.splitlines() if ln.startswith("  ")}
    assert " ok, " in lines[QUERIES[0]] and "point + " in lines[QUERIES[0]]
    assert "failed" in lines[QUERIES[1]] and "no intrinsics in" in lines[QUERIES[1]]
    status = {ln.split()[0]: ln.split() for ln in res.with_name("poses.txt.status").read_text().splitlines()
              if not ln.startswith("#")}  # fmt: skip
    row = status[QUERIES[0]]
    assert row[1] == "ok" and int(row[2]) >= 30 and float(row[4]) < 2.0 and abs(float(row[5]) - 1) < 0.05
    assert status[QUERIES[1]][1] == "failed"


@pytest.mark.slow
def test_wrong_intrinsics_are_flagged(scene_map, tmp_path):
    """Focal +-20 % and swapped cx / cy are flagged (ok with a warning, failed with
    --strict-intrinsics); --refine-intrinsics recovers the focal and the pose."""
    from plloc.localization import LocalizationConfig, LocalizationMap, localize
    from plloc.synthetic import DEFAULT_K

    map_dir, scene = scene_map
    lmap = LocalizationMap.load(map_dir)
    model = plloc.load_model(max_keypoints=1024)
    q = {QUERIES[0]: scene / QUERIES[0]}
    f, cx, cy = DEFAULT_K[0, 0], DEFAULT_K[0, 2], DEFAULT_K[1, 2]

    def run(params, **conf):
        cam = {"model": "PINHOLE", "width": 640, "height": 480, "params": params}
        return localize(model, lmap, q, {QUERIES[0]: cam}, config=LocalizationConfig(**conf))[QUERIES[0]]

    good = run([f, f, cx, cy])
    assert good.ok and not good.warning and abs(good.intrinsics["focal_ratio"] - 1) < 0.03
    for params in ([1.2 * f, 1.2 * f, cx, cy], [0.8 * f, 0.8 * f, cx, cy], [f, f, cy, cx]):
        r = run(params)
        assert r.ok and "intrinsics look wrong" in r.warning, (params, r.intrinsics)
        strict = run(params, strict_intrinsics=True)
        assert not strict.ok and "--strict-intrinsics" in strict.reason
    refined = run([1.2 * f, 1.2 * f, cx, cy], refine_intrinsics=True)
    assert refined.ok and not refined.warning
    assert abs(refined.intrinsics["refined_params"][0] / f - 1) < 0.03
    from plloc.localization import status_line

    assert "intrinsics refined: params" in status_line(QUERIES[0], refined)
    c_good, c_ref = -good.R.T @ good.t, -refined.R.T @ refined.t
    assert np.linalg.norm(c_good - c_ref) < 0.05


def test_intrinsics_check_on_exact_synthetic_points():
    from plloc.intrinsics import check_intrinsics, intrinsics_warning
    from plloc.pose import estimate_pose

    rng = np.random.default_rng(0)
    X = rng.uniform([-3, -2, 6], [3, 2, 12], (300, 3))
    x = X[:, :2] / X[:, 2:] * [1380, 1382] + [760, 504] + rng.normal(0, 0.5, (300, 2))
    cam = {"model": "PINHOLE", "width": 1536, "height": 1024}
    for params, flagged in (([1380, 1382, 760, 504], False), ([1656, 1658, 760, 504], True),
                            ([1104, 1106, 760, 504], True), ([1380, 1382, 504, 760], True)):  # fmt: skip
        c = {**cam, "params": params}
        r = estimate_pose(x, X, c)
        fig = check_intrinsics(x[r.point_inliers], X[r.point_inliers], c, r.R, r.t)
        assert bool(intrinsics_warning(fig, 0.1, 0.1)) == flagged, (params, fig)
    few = check_intrinsics(x[:5], X[:5], {**cam, "params": [1380, 1382, 760, 504]}, np.eye(3), np.zeros(3))
    assert np.isnan(few["focal_ratio"]) and np.isfinite(few["median_error"])


def test_failed_status_keeps_the_inlier_counts():
    from plloc.localization import status_line
    from plloc.pose import estimate_pose

    rng = np.random.default_rng(1)
    X = rng.uniform([-3, -2, 6], [3, 2, 12], (20, 3))
    x = X[:, :2] / X[:, 2:] * 500 + [320, 240]
    r = estimate_pose(x, X, {"model": "PINHOLE", "width": 640, "height": 480, "params": [500, 500, 320, 240]},
                      min_inliers=30)  # fmt: skip
    assert not r.ok and "only 20 point" in r.reason and r.num_point_inliers == 20
    assert status_line("q.png", r).split()[2] == "20"


# ---- image reading, sizes and memory ------------------------------------------------------


def test_file_names_that_are_not_utf8_do_not_crash(tmp_path, random_checkpoint):
    from plloc.image import read_image

    root = tmp_path / "imgs"
    _png(root / "ok.png")
    bad = os.fsdecode(os.fsencode(str(root)) + b"/bad_\xff\xfe.png")
    ok, buf = cv2.imencode(".png", sample_image(160, 120, seed=2))
    with open(os.fsencode(bad), "wb") as f:
        f.write(buf.tobytes())
    with pytest.raises(ValueError, match="not UTF-8.*rename"):
        read_image(bad)
    out = tmp_path / "f.h5"
    proc = plloc_cli(
        "extract", root, "-o", out, "--weights", random_checkpoint, "--max-keypoints", 64, check=False
    )
    assert proc.returncode == 0, proc.stderr
    assert "bad_\\xff\\xfe.png" in proc.stderr and "Traceback" not in proc.stderr
    with plloc.io.FeatureFile(out) as ff:
        assert ff.names == ["ok.png"]


def test_undecodable_and_oversized_images_are_refused_by_name(tmp_path):
    from plloc.image import read_image

    junk = tmp_path / "junk.jpg"
    junk.write_bytes(b"\xff\xd8 not really a jpeg")
    with pytest.raises(ValueError, match="junk.jpg"):
        read_image(junk)
    # a PNG header claiming 30000 x 30000 px: refused before anything is decoded
    _, buf = cv2.imencode(".png", np.zeros((4, 4, 3), np.uint8))
    data = bytearray(buf.tobytes())
    data[16:24] = (30000).to_bytes(4, "big") * 2
    huge = tmp_path / "huge.png"
    huge.write_bytes(bytes(data))
    with pytest.raises(ValueError, match="huge.png is 30000 x 30000 px.*Downscale"):
        read_image(huge)


def test_working_size_default_and_limits(tmp_path, capsys, monkeypatch):
    from plloc.config import DEFAULT_MAX_SIDE
    from plloc.extractor import ExtractorConfig

    assert ExtractorConfig().max_side == DEFAULT_MAX_SIDE == 1600
    for flag in ("--resize", "--max-side"):
        _png(tmp_path / "i" / "a.png")
        rc = main(["extract", str(tmp_path / "i"), "-o", str(tmp_path / "f.h5"), flag, "100000"])
        err = capsys.readouterr().err
        assert rc == 2 and flag in err and "8192" in err and "Traceback" not in err

    def oom(args):
        raise MemoryError

    import plloc.cli as cli

    parser = cli.build_parser
    monkeypatch.setattr(cli, "build_parser", lambda: _with_func(parser(), "extract", oom))
    rc = main(["extract", str(tmp_path / "i"), "-o", str(tmp_path / "g.h5")])
    err = capsys.readouterr().err
    assert rc == 2 and "out of memory" in err and "--max-side" in err


def _with_func(parser, command, func):
    parser._subparsers._group_actions[0].choices[command].set_defaults(func=func)
    return parser


# ---- integrity on read --------------------------------------------------------------------


def _flip_bytes(h5path, name, key, n=8):
    with h5py.File(h5path, "a") as h5:
        ds = h5[name][key]
        a = ds[()]
        raw = a.view(np.uint8).reshape(-1)
        raw[: n * 97 : 97] ^= 0xFF
        ds[...] = a


def test_corrupt_features_are_refused_or_recomputed(tmp_path, random_checkpoint):
    from plloc.io import FeatureFile, feature_entries

    root = tmp_path / "imgs"
    for i in range(2):
        _png(root / f"{i}.png", seed=i)
    model = plloc.load_model(random_checkpoint, max_keypoints=128)
    out = extract.run(model, root, tmp_path / "f.h5")
    with FeatureFile(out) as ff:
        good = ff.read("0.png")
    _flip_bytes(out, "0.png", "descriptors")
    with FeatureFile(out) as ff, pytest.raises(ValueError, match="do not match their stored digest"):
        ff.read("0.png")
    with FeatureFile(out) as ff, pytest.raises(ValueError, match=r"\['0.png'\]"):
        ff.verify(["0.png", "1.png"])
    proc = plloc_cli("match", out, "--exhaustive", "-o", tmp_path / "m.h5", check=False)
    assert proc.returncode == 2 and "stored digest" in proc.stderr and "Traceback" not in proc.stderr
    # a resumed extraction redoes the corrupt image (and only it)
    extract.run(model, root, out)
    with FeatureFile(out) as ff:
        np.testing.assert_array_equal(ff.read("0.png").descriptors, good.descriptors)
    with h5py.File(out, "r") as h5:
        assert set(feature_entries(h5, verify=True)) == {"0.png", "1.png"}


def test_hashing_cost_is_small(tmp_path):
    """The integrity check reads and hashes an image's arrays: ~2k keypoints and 3k lines
    (about 4 MB) in milliseconds."""
    import time

    from plloc.io import FeatureFile, stage_file, write_features
    from plloc.types import Features

    rng = np.random.default_rng(0)
    f = Features(
        rng.random((2048, 2), np.float32), rng.random(2048, np.float32), rng.random((2048, 128), np.float32),
        rng.random((3000, 2, 2), np.float32), rng.random(3000, np.float32),
        rng.random((3000, 2, 128), np.float32), (640, 480),
    )  # fmt: skip
    with stage_file(tmp_path / "f.h5", {"stage": "features"}, "features") as h5:
        write_features(h5, "a.png", f)
    with FeatureFile(tmp_path / "f.h5") as ff:
        t = time.perf_counter()
        ff.verify(["a.png"])
        assert time.perf_counter() - t < 0.25  # about 5 ms on an idle core


# ---- reference models ---------------------------------------------------------------------


def _text_model(d, camera="PINHOLE 160 120 150 150 80 60", qvec="1 0 0 0", t="0 0 0"):
    d.mkdir(parents=True, exist_ok=True)
    (d / "cameras.txt").write_text(f"1 {camera}\n")
    (d / "images.txt").write_text(f"1 {qvec} {t} 1 a.png\n\n2 1 0 0 0 1 0 0 1 b.png\n\n")
    (d / "points3D.txt").write_text("")
    return d


def test_reference_models_are_validated(tmp_path, capsys):
    import pycolmap

    from plloc.mapping.colmap import read_reference

    read_reference(_text_model(tmp_path / "ok"))
    bad = {
        "fx": (_text_model(tmp_path / "fx", camera="PINHOLE 160 120 -150 150 80 60"), "must be > 0"),
        "pp": (_text_model(tmp_path / "pp", camera="PINHOLE 160 120 150 150 400 60"), "outside"),
        "q0": (_text_model(tmp_path / "q0", qvec="0 0 0 0"), "image a.png has norm 0"),
    }
    nan = tmp_path / "nan"  # binary models carry NaN poses (the text reader refuses them)
    rec = pycolmap.Reconstruction(str(tmp_path / "ok"))
    im = next(i for i in rec.images.values() if i.name == "a.png")
    nan_t = pycolmap.Rigid3d(pycolmap.Rotation3d(np.array([0.0, 0, 0, 1])), np.array([np.nan, 0, 0]))
    rec.frames[im.frame_id].rig_from_world = nan_t
    nan.mkdir()
    rec.write(str(nan))
    bad["nan"] = (nan, "pose of image a.png holds NaN")
    _png(tmp_path / "imgs" / "a.png")
    _png(tmp_path / "imgs" / "b.png", seed=1)
    for model, msg in bad.values():
        with pytest.raises(ValueError, match=msg):
            read_reference(model)
        rc = main(["triangulate", "--images", str(tmp_path / "imgs"), "--reference", str(model),
                   "-o", str(tmp_path / "out")])  # fmt: skip
        err = capsys.readouterr().err
        assert rc == 2 and str(model) in err and "Traceback" not in err


# ---- maps, checkpoints, messages ----------------------------------------------------------


@pytest.mark.slow
def test_map_json_with_other_types_is_refused_and_not_reused(scene_map, tmp_path, monkeypatch):
    from plloc.localization import LocalizationMap, map_record_problem
    from plloc.mapping import triangulation

    map_dir, _ = scene_map
    copy = tmp_path / "map"
    shutil.copytree(map_dir, copy)
    record = json.loads((copy / "map.json").read_text())
    assert map_record_problem(record) == ""
    for key, value in (("features", []), ("model", 7), ("lines", {"a": 1}), ("outputs", "x")):
        (copy / "map.json").write_text(json.dumps({**record, key: value}))
        with pytest.raises(ValueError, match=f"inconsistent.*'{key}'"):
            LocalizationMap.load(copy)
        assert triangulation._reusable_map(copy, record.get("inputs")) is None
    (copy / "map.json").write_bytes(b"\xff\xfe{")
    with pytest.raises(ValueError, match="not valid JSON"):
        LocalizationMap.load(copy)


@pytest.mark.slow
def test_read_only_map_gets_no_cache_file(scene_map, tmp_path, monkeypatch):
    import plloc.localization as loc

    map_dir, _ = scene_map
    copy = tmp_path / "map"
    shutil.copytree(map_dir, copy)
    for p in copy.glob("vlad*.npz"):
        p.unlink()
    real = os.access
    monkeypatch.setattr(loc.os, "access", lambda p, m: False if str(p) == str(copy) else real(p, m))
    loc.LocalizationMap.load(copy)  # root ignores permissions: the check is what is tested
    assert not list(copy.glob("vlad*"))


def test_unsafe_checkpoints_give_one_line_errors(tmp_path):
    from plloc.io import load_checkpoint

    class Payload:
        def __reduce__(self):
            return (print, ("pwned",))

    evil = tmp_path / "last.pt"
    torch.save({"model": {}, "x": Payload()}, evil)
    with pytest.raises(ValueError) as e:
        load_checkpoint(evil, "the run's last checkpoint", "delete it")
    assert (
        "weights_only" not in str(e.value)
        and "Python objects" in str(e.value)
        and "delete it" in str(e.value)
    )
    torch.save([1, 2], tmp_path / "list.pt")
    with pytest.raises(ValueError, match="not a plloc checkpoint"):
        load_checkpoint(tmp_path / "list.pt", "the init checkpoint", "fix 'init'")
    src = (plloc.__file__.rsplit("/", 1)[0]) + "/train/trainer.py"
    text = open(src).read()  # the resume and the init go through load_checkpoint
    assert "torch.load(last" not in text and "torch.load(self.conf.init" not in text


def test_text_inputs_that_are_not_utf8_name_the_file(tmp_path, capsys):
    from plloc.cli import read_intrinsics
    from plloc.pairs import read_pairs

    f = tmp_path / "q.txt"
    f.write_bytes(b"\xff\xfe a.png PINHOLE 1 1 1 1 1 1\n")
    with pytest.raises(ValueError, match="q.txt is not UTF-8 text.*0xff"):
        read_intrinsics(f)
    with pytest.raises(ValueError, match="q.txt is not UTF-8"):
        read_pairs(f)


def test_linear_algebra_failures_name_the_inputs(tmp_path, capsys, monkeypatch):
    import plloc.cli as cli

    def boom(args):
        raise np.linalg.LinAlgError("SVD did not converge")

    parser = cli.build_parser
    monkeypatch.setattr(cli, "build_parser", lambda: _with_func(parser(), "match", boom))
    (tmp_path / "f.h5").write_text("x")
    rc = main(["match", str(tmp_path / "f.h5"), "--exhaustive", "-o", str(tmp_path / "m.h5")])
    err = capsys.readouterr().err
    assert rc == 2 and "SVD did not converge" in err and str(tmp_path / "f.h5") in err and "degenerate" in err


def test_a_finished_output_stays_while_a_stage_adds_to_it(tmp_path):
    """kill -9 while extract adds to an existing features.h5: the file must still be there."""
    from plloc.io import stage_file

    out = tmp_path / "f.h5"
    with stage_file(out, {"a": 1}, "features") as h5:
        h5.attrs["x"] = 1
    code = (
        "import os, sys\nfrom plloc.io import stage_file\n"
        f"with stage_file({str(out)!r}, {{'a': 1}}, 'features') as h5:\n"
        "    h5.attrs['y'] = 2\n    h5.flush()\n    os.kill(os.getpid(), 9)\n"
    )
    proc = subprocess.run([sys.executable, "-c", code], capture_output=True)
    assert proc.returncode == -9
    assert out.is_file()
    with h5py.File(out, "r") as h5:
        assert h5.attrs["x"] == 1
    with stage_file(out, {"a": 1}, "features") as h5:  # the rerun resumes from the partial copy
        assert h5.attrs["y"] == 2


def test_allocation_failures_of_torch_and_opencv_name_the_fix(tmp_path, capsys, monkeypatch):
    import plloc.cli as cli

    _png(tmp_path / "i" / "a.png")
    errors = (
        RuntimeError("[enforce fail at alloc_cpu.cpp:117] DefaultCPUAllocator: can't allocate memory: 9 GB"),
        cv2.error("OpenCV(5.1.0) alloc.cpp:73: error: (-4:Insufficient memory) Failed to allocate 9 GB"),
    )
    for err in errors:

        def boom(args, err=err):
            raise err

        parser = cli.build_parser
        monkeypatch.setattr(
            cli, "build_parser", lambda boom=boom, parser=parser: _with_func(parser(), "extract", boom)
        )
        rc = main(["extract", str(tmp_path / "i"), "-o", str(tmp_path / "f.h5")])
        out = capsys.readouterr().err
        assert rc == 2 and "--max-side" in out and "Traceback" not in out, out
        monkeypatch.undo()
