"""No silent wrong results: content-identified stage files, validated inputs, clean errors.

Each test is a case that exited 0 with a wrong result (or crashed) before
plloc.io's identities and validation existed.
"""

import json
import shutil
import subprocess
import sys
from contextlib import nullcontext
from pathlib import Path

import cv2
import h5py
import numpy as np
import pytest
import torch

import plloc
from plloc import extract
from plloc import match as match_stage
from plloc.io import FeatureFile, MatchFile, StageMismatch, list_pairs, read_features
from plloc.sample import sample_image

from .test_cli import plloc_cli

REPO = Path(__file__).resolve().parents[1]


@pytest.fixture()
def images(tmp_path):
    root = tmp_path / "images"
    (root / "a").mkdir(parents=True)
    for i, name in enumerate(["a/b.png", "a|b.png", "c.png"]):
        cv2.imwrite(str(root / name), sample_image(160, 120, seed=i))
    return root


def other_checkpoint(path: Path, seed: int) -> Path:
    from plloc.models.upal import UPAL

    torch.manual_seed(seed)
    path.parent.mkdir(parents=True, exist_ok=True)
    torch.save({"plloc_checkpoint": 1, "model": UPAL().state_dict(), "config": {}}, path)
    return path


@pytest.mark.slow
def test_weights_are_identified_by_content_not_name(images, tmp_path):
    a = other_checkpoint(tmp_path / "A" / "weights.pt", 1)
    b = other_checkpoint(tmp_path / "B" / "weights.pt", 2)  # same file name, other weights
    out = tmp_path / "f.h5"
    plloc_cli("extract", images, "-o", out, "--weights", a, "--max-keypoints", 32)
    proc = plloc_cli("extract", images, "-o", out, "--weights", b, "--max-keypoints", 32, check=False)
    assert proc.returncode == 2 and "weights_sha256" in proc.stderr and "--overwrite" in proc.stderr
    assert "Traceback" not in proc.stderr


def test_features_identity_records_resolved_defaults(random_checkpoint):
    # an option left at its default (None) must still identify the value it resolved to,
    # or a features file made under an earlier default would be reused after it changed
    model = plloc.load_model(random_checkpoint, max_keypoints=16)
    assert model.describe()["nms_radius"] == model.nms_radius == 2
    other = plloc.load_model(random_checkpoint, max_keypoints=16, nms_radius=3)
    assert extract.features_identity(other) != extract.features_identity(model)
    # precision "auto" resolves per machine (bf16 with bf16 hardware, else fp32): the
    # identity names the arithmetic used, so features of the other arithmetic are not reused
    from plloc.extractor import BF16_NUMERICS, cpu_has_native_bf16

    assert model.describe()["numerics"] == (BF16_NUMERICS if model.use_bf16 else "fp32")
    assert BF16_NUMERICS != "bf16"  # the first bf16 path's features (bf16 sampling positions)
    fp32 = plloc.load_model(random_checkpoint, max_keypoints=16, precision="fp32")

    with pytest.warns(UserWarning) if not cpu_has_native_bf16() else nullcontext():
        bf16 = plloc.load_model(random_checkpoint, max_keypoints=16, precision="bf16")
    if bf16.use_bf16:
        assert extract.features_identity(bf16) != extract.features_identity(fp32)


@pytest.mark.slow
def test_matches_of_re_extracted_features_are_not_reused(images, tmp_path):
    a = other_checkpoint(tmp_path / "a.pt", 1)
    b = other_checkpoint(tmp_path / "b.pt", 2)
    feats, matches = tmp_path / "f.h5", tmp_path / "m.h5"
    plloc_cli("extract", images, "-o", feats, "--weights", a, "--max-keypoints", 48)
    plloc_cli("match", feats, "--exhaustive", "-o", matches)
    # re-extracted with other weights and fewer keypoints: the old matches are refused ...
    plloc_cli("extract", images, "-o", feats, "--weights", b, "--max-keypoints", 16, "--overwrite")
    proc = plloc_cli("match", feats, "--exhaustive", "-o", matches, check=False)
    assert proc.returncode == 2 and "--overwrite" in proc.stderr and "Traceback" not in proc.stderr
    # ... and so is drawing them against the new features (indices would run out of range)
    proc = plloc_cli(
        "show", "c.png", "a/b.png", "--image-dir", images, "--features", feats, "--matches", matches,
        "-o", tmp_path / "p.png", check=False,
    )  # fmt: skip
    assert proc.returncode == 2 and "computed from other features" in proc.stderr
    plloc_cli("match", feats, "--exhaustive", "-o", matches, "--overwrite")
    with FeatureFile(feats) as ff, MatchFile(matches) as mf:
        for x, y in [("a/b.png", "c.png"), ("a|b.png", "c.png")]:
            m = mf.get(x, y, (16, 3000), (16, 3000), digests=(ff.digest(x), ff.digest(y)))
            assert m.point_matches.max(initial=0) < 16


def test_changed_image_is_extracted_again(images, tmp_path, random_checkpoint):
    model = plloc.load_model(random_checkpoint, max_keypoints=16)
    out = extract.run(model, images, tmp_path / "f.h5")
    before = read_features(out, "c.png").keypoints.copy()
    cv2.imwrite(str(images / "c.png"), sample_image(160, 120, seed=9))  # same name, new content
    extract.run(model, images, out)
    assert not np.array_equal(read_features(out, "c.png").keypoints, before)


def test_pair_names_do_not_collide(images, tmp_path, random_checkpoint):
    model = plloc.load_model(random_checkpoint, max_keypoints=32)
    feats = extract.run(model, images, tmp_path / "f.h5")
    pairs = [("a/b.png", "c.png"), ("a|b.png", "c.png")]
    out = match_stage.run(feats, pairs, tmp_path / "m.h5")
    with h5py.File(out, "r") as h5:
        assert sorted(list_pairs(h5)) == sorted(pairs)
    m0, m1 = (plloc.io.read_matches(out, *p) for p in pairs)
    with FeatureFile(feats) as ff:
        direct = match_stage.match_pair(ff.read("a|b.png"), ff.read("c.png"))
    assert np.array_equal(m1.point_matches, direct.point_matches)
    # a rerun settles: nothing left to do
    assert match_stage.run(feats, pairs, out) == out


def test_incomplete_group_is_redone_and_nan_features_are_refused(images, tmp_path, random_checkpoint):
    model = plloc.load_model(random_checkpoint, max_keypoints=16)
    out = extract.run(model, images, tmp_path / "f.h5")
    with h5py.File(out, "a") as h5:
        del h5["c.png/descriptors"]  # a group missing a dataset is not done
        h5["a/b.png/keypoints"][0] = [np.nan, 1.0]
    with FeatureFile(out) as ff:
        assert "c.png" not in ff.names
        with pytest.raises(ValueError, match=r"a/b.png.*NaN"):
            ff.read("a/b.png")
    extract.run(model, images, out)  # repairs c.png
    assert len(read_features(out, "c.png").descriptors) == 16


@pytest.mark.slow
def test_truncated_inputs_give_one_line_errors(images, tmp_path, random_checkpoint):
    # a truncated JPEG is skipped with a warning, not extracted from a half-grey image
    ok = cv2.imencode(".jpg", sample_image(160, 120, seed=4))[1].tobytes()
    (images / "cut.jpg").write_bytes(ok[: len(ok) // 2])
    out = tmp_path / "f.h5"
    proc = plloc_cli("extract", images, "-o", out, "--weights", random_checkpoint, "--max-keypoints", 8)
    assert "cut.jpg" in proc.stderr and "truncated" in proc.stderr
    with FeatureFile(out) as ff:
        assert "cut.jpg" not in ff.names and len(ff.names) == 3
    # a truncated features.h5
    bad = tmp_path / "bad.h5"
    bad.write_bytes(out.read_bytes()[:4000])
    proc = plloc_cli("match", bad, "--exhaustive", "-o", tmp_path / "m.h5", check=False)
    assert proc.returncode == 2 and "truncated" in proc.stderr and "Traceback" not in proc.stderr
    # an output folder that cannot be written
    ro = tmp_path / "ro"
    ro.mkdir()
    ro.chmod(0o500)
    try:
        if not (ro / "probe").exists():
            try:
                (ro / "probe").write_text("x")
                writable = True  # running as root: permissions are not enforced
            except PermissionError:
                writable = False
            if not writable:
                proc = plloc_cli(
                    "extract", images, "-o", ro / "f.h5", "--weights", random_checkpoint, check=False
                )
                assert proc.returncode == 2 and "Permission denied" in proc.stderr
                assert "Traceback" not in proc.stderr
    finally:
        ro.chmod(0o700)


def test_old_schema_and_foreign_files_are_refused(tmp_path):
    old = tmp_path / "old.h5"
    with h5py.File(old, "w") as h5:
        h5.attrs["schema_version"] = 1
    with pytest.raises(StageMismatch, match="schema 1"):
        FeatureFile(old)


def test_options_validate_themselves():
    from plloc.extractor import ExtractorConfig
    from plloc.localization import LocalizationConfig
    from plloc.mapping.reconstruction import ReconstructionConfig
    from plloc.mapping.triangulation import TriangulationConfig
    from plloc.match import MatchConfig

    with pytest.raises(ValueError, match="precision"):
        ExtractorConfig(precision="bogus")
    with pytest.raises(ValueError, match="ratio"):
        MatchConfig(ratio=3.0)
    with pytest.raises(ValueError, match="line matcher method"):
        MatchConfig(lines={"method": "magic"})
    with pytest.raises(ValueError, match="num_neighbors"):
        TriangulationConfig(num_neighbors=0)
    with pytest.raises(ValueError, match="Unknown camera model"):
        ReconstructionConfig(camera_model="FOOBAR")
    with pytest.raises(ValueError, match="takes 4 parameters"):
        ReconstructionConfig(camera_model="PINHOLE", camera_params=(1.0, 2.0))
    with pytest.raises(ValueError, match="min_inliers"):
        LocalizationConfig(min_inliers=0)
    with pytest.raises(ValueError, match="Unknown matching option"):
        MatchConfig.from_dict({"ration": 0.8})
    with pytest.raises(ValueError, match="must be a number"):
        MatchConfig.from_dict({"ratio": "0.8"})
    # built directly (the Python API) as well: the option is named, no bare TypeError
    from plloc.lines.detect import LineConfig
    from plloc.mapping.lines3d import LiftConfig

    for make, what in (
        (lambda: MatchConfig(ratio="0.8"), "MatchConfig option 'ratio' must be a number"),
        (lambda: ReconstructionConfig(lines="false"), "'lines' must be a bool"),
        (lambda: ReconstructionConfig(attempts=2.0), "'attempts' must be an integer"),
        (lambda: TriangulationConfig(num_neighbors="5"), "'num_neighbors' must be an integer"),
        (lambda: ExtractorConfig(precision=16), "'precision' must be a string"),
        (lambda: LocalizationConfig(use_lines=1), "'use_lines' must be a bool"),
    ):
        with pytest.raises(ValueError, match=what):
            make()
    from plloc.train.pseudo_gt import PseudoGTConfig
    from plloc.train.trainer import TrainConfig

    with pytest.raises(ValueError, match="'num_warps' must be an integer"):
        PseudoGTConfig(num_warps="3")
    with pytest.raises(ValueError, match="'w_kp' must be a number"):
        TrainConfig(w_kp="1").check()
    with pytest.raises(ValueError, match="camera_params must be a sequence of numbers"):
        ReconstructionConfig(camera_model="PINHOLE", camera_params="1,2,3,4")
    for bad in ((-525.0, 525.0, 32.0, 24.0), (525.0, float("nan"), 32.0, 24.0), (0.0, 0.0, 32.0, 24.0)):
        with pytest.raises(ValueError, match="finite with focal length"):
            ReconstructionConfig(camera_model="PINHOLE", camera_params=bad)
    with pytest.raises(ValueError, match="attempts - 1"):
        ReconstructionConfig(seed=2**31 - 2)  # the third run's seed would not fit COLMAP's int
    # numpy scalars are fine
    assert ReconstructionConfig(attempts=np.int64(2), lines=np.bool_(False), seed=2**31 - 2).seed
    (
        LiftConfig(),
        LineConfig(),
        MatchConfig(ratio=np.float32(0.8)),
        TriangulationConfig(num_neighbors=np.int32(5)),
    )
    # NaN passes every comparison, so a range check that only compares lets it through
    with pytest.raises(ValueError, match="min_plane_angle"):
        LiftConfig(min_plane_angle=float("nan"))
    with pytest.raises(ValueError, match="ratio"):
        MatchConfig(ratio=np.float32("nan"))
    with pytest.raises(ValueError, match="point_weight"):
        LiftConfig(point_weight=-1.0)
    # every option class the README lists has from_dict, with the list of valid names
    assert LiftConfig.from_dict({"min_views": 3}).min_views == 3
    with pytest.raises(ValueError, match="Unknown line lifting option.*valid options"):
        LiftConfig.from_dict({"min_view": 3})


def test_reconstruct_refuses_too_few_readable_images(tmp_path):
    """Two files, one unreadable: refused before COLMAP runs, with a message naming the cause."""
    import plloc
    from plloc.mapping.reconstruction import reconstruct

    cv2.imwrite(str(tmp_path / "a.png"), np.random.default_rng(0).integers(0, 255, (96, 128), np.uint8))
    (tmp_path / "b.png").write_bytes(b"not a png")
    with pytest.raises(ValueError, match="Only 1 of the 2 images .* could be read"):
        reconstruct(tmp_path, tmp_path / "out", model=plloc.load_model(max_keypoints=64, device="cpu"))
    # images of two sizes in one folder: refused with the camera mode to use (COLMAP only said "b.png")
    cv2.imwrite(str(tmp_path / "b.png"), np.random.default_rng(1).integers(0, 255, (64, 80), np.uint8))
    model = plloc.load_model(max_keypoints=64, device="cpu")
    with pytest.raises(ValueError, match=r"a.png \(128 x 96\), b.png \(80 x 64\).*--camera-mode per_image"):
        reconstruct(tmp_path, tmp_path / "out", model=model)


def test_cli_defaults_are_the_library_defaults():
    from plloc.cli import build_parser
    from plloc.extractor import ExtractorConfig
    from plloc.localization import LocalizationConfig
    from plloc.mapping.triangulation import TriangulationConfig

    parser = build_parser()
    args = parser.parse_args(["triangulate", "-o", "x"])
    for cls in (ExtractorConfig, TriangulationConfig):
        for k, v in cls().__dict__.items():
            if hasattr(args, k):
                assert getattr(args, k) == v, k
    args = parser.parse_args(["localize", "--scene", "stairs"])
    assert args.min_inliers == LocalizationConfig().min_inliers and args.use_lines is True
    assert parser.parse_args(["localize", "--scene", "s", "--no-lines"]).use_lines is False
    text = " ".join(plloc_cli("triangulate", "--help").stdout.split())
    assert "(default: 2048)" in text and "(default: 10)" in text


def test_no_import_cycle_and_matches_type():
    code = "import plloc.demo, sys; print('plloc.cli' in sys.modules)"
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.strip() == "False"
    from plloc.types import Matches

    m = Matches.empty()
    assert m.point_matches.shape == (0, 2) and m.swapped().line_matches.shape == (0, 2)


def test_numba_cache_and_packaging_stay_outside_the_package(tmp_path):
    code = "import plloc, numba, sys; print(numba.config.CACHE_DIR)"
    env = {"PATH": "/usr/bin:/bin", "HOME": str(tmp_path)}
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True, env=env)
    cache = Path(out.stdout.strip())
    assert cache == tmp_path / ".cache" / "plloc" / "numba"
    assert Path(plloc.__file__).parent not in cache.parents
    # a cold cache is noticed (the first extraction says it compiles), a warm one is not
    code = (
        "import plloc; from plloc.runtime import numba_cache_is_warm; "
        "from plloc.lines._lsd_core import grow_segments; print(numba_cache_is_warm(grow_segments))"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True, env=env)
    assert out.stdout.strip() == "False"
    # pyproject's package discovery (namespaces on) must not pick up output folders
    import tomllib
    from setuptools import find_namespace_packages

    conf = tomllib.loads((REPO / "pyproject.toml").read_text())["tool"]["setuptools"]["packages"]["find"]
    (tmp_path / "plloc" / "sub").mkdir(parents=True)
    (tmp_path / "plloc" / "__init__.py").write_text("")
    (tmp_path / "plloc_demo" / "map").mkdir(parents=True)
    found = find_namespace_packages(where=str(tmp_path), include=conf["include"])
    assert "plloc" in found and not any(p.startswith("plloc_demo") for p in found)


def tiny_eth3d(root: Path) -> tuple[Path, Path]:
    from plloc.datasets.eth3d import scene_paths
    from plloc.synthetic import ETH3D_K, write_eth3d

    K = ETH3D_K.copy()
    K[:2] *= 0.25
    write_eth3d(root, n_images=4, width=320, height=240, K=K, n_scan=1000)
    return scene_paths(root, "synthetic")


@pytest.mark.slow
def test_triangulate_identity_overwrite_and_corrupt_matches(tmp_path, random_checkpoint):
    from plloc.mapping.triangulation import triangulate_scene

    images, ref = tiny_eth3d(tmp_path / "eth3d")
    out = tmp_path / "out"
    args = ["triangulate", "--images", images, "--reference", ref, "-o", out, "--max-keypoints", 256]
    plloc_cli(*args, "--weights", random_checkpoint, "--no-lines")
    other = other_checkpoint(tmp_path / "other.pt", 5)
    proc = plloc_cli(*args, "--weights", other, "--no-lines", check=False)
    assert proc.returncode == 2 and "--overwrite" in proc.stderr
    plloc_cli(*args, "--weights", other, "--no-lines", "--overwrite")
    # out-of-range indices in matches.h5 are refused before database.db is rewritten
    db = out / "database.db"
    stamp = db.stat().st_mtime_ns
    with h5py.File(out / "matches.h5", "a") as h5:
        grp = h5[next(iter(h5))]
        pair = grp[next(iter(grp))]
        pm = pair["point_matches"][()]
        pm[0] = [-3, 10**6]
        del pair["point_matches"]
        pair["point_matches"] = pm
    model = plloc.load_model(other, max_keypoints=256)
    with pytest.raises(ValueError, match="invalid matches"):
        triangulate_scene(images, ref, out, model=model, lines=False)
    assert db.stat().st_mtime_ns == stamp
    # a subset of the reference model's images
    names = tmp_path / "names.txt"
    names.write_text("".join(f"dslr_images_undistorted/img_{k:04d}.png\n" for k in range(3)))
    res = triangulate_scene(
        images, ref, tmp_path / "sub", model=model, lines=False, image_names=names.read_text().split()
    )
    assert res.reconstruction.num_images() == 3
    # a camera id that does not exist in the model: one line, exit 2
    bad = tmp_path / "badref"
    shutil.copytree(ref, bad)
    rows = (bad / "images.txt").read_text().splitlines()
    i = next(k for k, r in enumerate(rows) if r and not r.startswith("#"))
    parts = rows[i].split()
    parts[8] = "7"
    rows[i] = " ".join(parts)
    (bad / "images.txt").write_text("\n".join(rows) + "\n")
    proc = plloc_cli("triangulate", "--images", images, "--reference", bad, "-o", tmp_path / "b", check=False)
    assert (
        proc.returncode == 2
        and "Traceback" not in proc.stderr
        and "Cannot read the COLMAP model" in proc.stderr
    )


@pytest.mark.slow
def test_map_parts_must_belong_together(tmp_path, random_checkpoint):
    from plloc.localization import LocalizationMap
    from plloc.mapping.triangulation import triangulate_scene

    images, ref = tiny_eth3d(tmp_path / "eth3d")
    model = plloc.load_model(random_checkpoint, max_keypoints=256)
    out = tmp_path / "map"
    triangulate_scene(images, ref, out, model=model, lines=False)
    LocalizationMap.load(out)
    # features of another extraction dropped in place of the map's own
    other = plloc.load_model(other_checkpoint(tmp_path / "o.pt", 3), max_keypoints=256)
    extract.run(other, images, tmp_path / "other.h5")
    shutil.copy(tmp_path / "other.h5", out / "features.h5")
    with pytest.raises(ValueError, match="inconsistent"):
        LocalizationMap.load(out)
    rec = json.loads((out / "map.json").read_text())
    assert set(rec["features"]) == {f"dslr_images_undistorted/img_{k:04d}.png" for k in range(4)}


def test_intrinsics_file_is_validated(tmp_path):
    from plloc.cli import read_intrinsics

    f = tmp_path / "q.txt"
    f.write_text("a.png FOOBAR 640 480 1 2 3\n")
    with pytest.raises(ValueError, match="unknown camera model 'FOOBAR'"):
        read_intrinsics(f)
    f.write_text("a.png PINHOLE 640 480 525 525 320\n")
    with pytest.raises(ValueError, match="takes 4 parameters"):
        read_intrinsics(f)
    f.write_text("a.png SIMPLE_RADIAL 640 480 525 320 240 0.01\n")
    assert read_intrinsics(f)["a.png"]["model"] == "SIMPLE_RADIAL"
    # a negative focal length (a pose rotated by 180 deg) or a principal point off the image
    # (a wrong size or order) would give a confident wrong pose: refused
    f.write_text("a.png PINHOLE 640 480 -525 525 320 240\n")
    with pytest.raises(ValueError, match="focal length.*must be > 0"):
        read_intrinsics(f)
    f.write_text("a.png PINHOLE 640 480 525 525 320 2400\n")
    with pytest.raises(ValueError, match=r"principal point \(320, 2400\) lies outside the 640 x 480"):
        read_intrinsics(f)
    with pytest.raises(ValueError, match="focal length"):
        plloc.estimate_pose(
            np.zeros((4, 2)), np.ones((4, 3)), {"model": "SIMPLE_PINHOLE", "width": 64, "height": 48,
                                                "params": [0, 32, 24]},
        )  # fmt: skip


def test_two_writers_of_one_output_take_turns(tmp_path):
    """Two processes building the same stage output (or pseudo-GT cache): the second waits
    for the first to commit, then resumes from its finished file, instead of both writing
    the same partial file (which lost a shared training cache once)."""
    import threading
    import time

    from plloc.io import partial_path, stage_file

    out, order, entered = tmp_path / "f.h5", [], threading.Event()

    def first():
        with stage_file(out, {"a": 1}, "features") as h5:
            entered.set()
            h5.attrs["who"] = "first"
            time.sleep(0.5)
            order.append("first committed")

    t = threading.Thread(target=first)
    t.start()
    assert entered.wait(10)
    with stage_file(out, {"a": 1}, "features") as h5:
        order.append("second in")
        assert h5.attrs["who"] == "first"
    t.join()
    assert order == ["first committed", "second in"]
    assert out.is_file() and not partial_path(out).exists()
    # where no lock file can be made (a read-only folder; here the name is taken by a
    # folder), the output is still written, without the lock
    other = tmp_path / "g.h5"
    (tmp_path / "g.h5.lock").mkdir()
    with stage_file(other, {"a": 1}, "features") as h5:
        h5.attrs["who"] = "unlocked"
    with h5py.File(other) as h5:
        assert h5.attrs["who"] == "unlocked"
    # re-entrant within a thread (a nested build of the same output does not wait for itself)
    from plloc.io import output_lock

    def nested():
        with output_lock(out), output_lock(out):
            order.append("nested")

    n = threading.Thread(target=nested, daemon=True)
    n.start()
    n.join(10)
    assert order[-1] == "nested"
