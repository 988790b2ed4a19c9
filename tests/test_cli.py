import json
import subprocess
import sys

import cv2
import h5py
import numpy as np
import pytest

import plloc
from plloc import extract
from plloc.sample import sample_image


def plloc_cli(*args, check=True):
    proc = subprocess.run([sys.executable, "-m", "plloc", *map(str, args)], capture_output=True, text=True)
    if check and proc.returncode != 0:
        raise AssertionError(f"plloc {args} failed ({proc.returncode}):\n{proc.stdout}\n{proc.stderr}")
    return proc


@pytest.fixture()
def image_dir(tmp_path):
    root = tmp_path / "images"
    (root / "sub").mkdir(parents=True)
    for i, name in enumerate(["a.png", "sub/b.jpg"]):
        cv2.imwrite(str(root / name), sample_image(160, 120, seed=i))
    (root / "notes.txt").write_text("not an image")
    return root


@pytest.mark.slow
def test_extract_cli_layout_and_resume(image_dir, random_checkpoint, tmp_path):
    out = tmp_path / "features.h5"
    args = ["extract", image_dir, "-o", out, "--weights", random_checkpoint, "--max-keypoints", 64]
    proc = plloc_cli(*args)
    assert "Features written" in proc.stdout
    with h5py.File(out, "r") as h5:
        assert h5.attrs["schema_version"] == 2 and h5.attrs["plloc_version"] == plloc.__version__
        identity = json.loads(h5.attrs["identity"])
        assert identity["extractor"]["max_keypoints"] == 64
        assert identity["weights_sha256"] == plloc.io.file_sha256(random_checkpoint)
        grp = h5["sub/b.jpg"]
        assert grp["keypoints"].shape == (64, 2) and grp["keypoints"].dtype == np.float32
        assert grp["descriptors"].shape == (64, 128)
        assert grp["lines"].shape[1:] == (2, 2)
        assert grp["line_descriptors"].shape == (grp["lines"].shape[0], 2, 128)
        assert tuple(grp.attrs["image_size"]) == (160, 120)
    f = plloc.read_features(out, "a.png")
    assert f.image_size == (160, 120) and len(f) == 64
    assert not out.with_name(out.name + ".partial").exists()

    # a rerun skips everything; a new image is added without recomputing the others
    cv2.imwrite(str(image_dir / "c.png"), sample_image(160, 120, seed=5))
    proc = plloc_cli(*args)
    assert "1 images (2 already done)" in proc.stderr
    # a killed run's corrupt partial file is discarded, the finished output is kept
    out.with_name(out.name + ".partial").write_bytes(b"\x00garbage")
    proc = plloc_cli(*args)
    assert "0 images (3 already done)" in proc.stderr
    # a different configuration is refused unless --overwrite
    proc = plloc_cli(*args[:-1], 32, check=False)
    assert proc.returncode == 2 and "other inputs or options" in proc.stderr and "--overwrite" in proc.stderr
    plloc_cli(*args[:-1], 32, "--overwrite")
    assert len(plloc.read_features(out, "c.png")) == 32


def test_extract_resumes_from_partial(image_dir, random_checkpoint, tmp_path):
    model = plloc.load_model(random_checkpoint, device="cpu", max_keypoints=16)
    out = tmp_path / "f.h5"
    extract.run(model, image_dir, out, names=["a.png"])
    out.rename(out.with_name(out.name + ".partial"))  # as if killed after the first image
    seen = []
    orig = model.extract
    model.extract = lambda img, **kw: seen.append(img.shape) or orig(img, **kw)
    extract.run(model, image_dir, out)
    assert len(seen) == 1  # only sub/b.jpg was extracted
    with h5py.File(out, "r") as h5:
        assert set(plloc.io.list_images(h5)) == {"a.png", "sub/b.jpg"}


@pytest.mark.slow
def test_cli_errors(tmp_path, random_checkpoint):
    proc = plloc_cli(
        "extract", tmp_path / "nope", "-o", tmp_path / "f.h5", "--weights", random_checkpoint, check=False
    )
    assert proc.returncode == 2 and "Image folder not found" in proc.stderr
    (tmp_path / "empty").mkdir()
    proc = plloc_cli(
        "extract", tmp_path / "empty", "-o", tmp_path / "f.h5", "--weights", random_checkpoint, check=False
    )
    assert proc.returncode == 2 and "No images" in proc.stderr
    proc = plloc_cli(
        "extract", tmp_path / "empty", "-o", tmp_path / "f.h5", "--weights", tmp_path / "no.pt", check=False
    )
    assert proc.returncode == 2 and "Weights file not found" in proc.stderr
    assert "Traceback" not in proc.stderr
    # an output under a file (not a folder): the OS error in one line, the path and what to check
    (tmp_path / "plain").write_text("x")
    proc = plloc_cli("sample", "-o", tmp_path / "plain" / "x.png", check=False)
    assert proc.returncode == 2 and "Traceback" not in proc.stderr
    assert str(tmp_path / "plain") in proc.stderr and "check that the path exists" in proc.stderr
    # an output that is an input (an image, the features) or a folder: refused, the input kept
    imgs = tmp_path / "imgs"
    imgs.mkdir()
    cv2.imwrite(str(imgs / "x.png"), sample_image(64, 64))
    before = (imgs / "x.png").read_bytes()
    for out, what in ((imgs / "x.png", "lies inside the input folder"), (imgs, "is the input")):
        proc = plloc_cli(
            "extract", imgs, "-o", out, "--weights", random_checkpoint, "--overwrite", check=False
        )
        assert proc.returncode == 2 and what in proc.stderr, proc.stderr
    assert (imgs / "x.png").read_bytes() == before
    cv2.imwrite(str(imgs / "y.png"), sample_image(64, 64, seed=1))
    plloc_cli("extract", imgs, "-o", tmp_path / "f2.h5", "--weights", random_checkpoint)
    proc = plloc_cli("match", tmp_path / "f2.h5", "--exhaustive", "-o", tmp_path / "." / "f2.h5", check=False)
    assert proc.returncode == 2 and "is the input" in proc.stderr
    assert plloc.read_features(tmp_path / "f2.h5", "x.png").image_size == (64, 64)
    # -v is taken after the command name as well as before it
    from plloc.cli import build_parser

    assert build_parser().parse_args(["sample", "-v"]).verbose
    assert build_parser().parse_args(["-v", "sample"]).verbose
    assert not build_parser().parse_args(["sample"]).verbose
    with pytest.raises(KeyError, match="No features for image 'zzz'"):
        out = tmp_path / "g.h5"
        cv2.imwrite(str(tmp_path / "empty" / "x.png"), sample_image(64, 64))
        extract.run(plloc.load_model(random_checkpoint, max_keypoints=8), tmp_path / "empty", out)
        plloc.read_features(out, "zzz")


def test_sample_and_lines_commands(tmp_path):
    img = tmp_path / "s.png"
    plloc_cli("sample", "-o", img)
    proc = plloc_cli("lines", img, "-o", tmp_path / "lines.png")
    n = int(proc.stdout.split()[0])
    assert n > 20
    assert cv2.imread(str(tmp_path / "lines.png")).shape == (480, 640, 3)


SIGTERM_SCRIPT = """
import sys, time
import plloc.cli as cli
from plloc.runtime import import_pycolmap

def slow(args):  # stands in for a long command that uses pycolmap (triangulate, train)
    import_pycolmap()
    print("ready", flush=True)
    time.sleep(60)
    return 0

cli._cmd_sample = slow
sys.exit(cli.main())
"""


def test_sigterm_stops_a_command_cleanly(tmp_path):
    """`kill` on a command that imported pycolmap: plloc's one-line stop (exit 143), not glog's
    native stack dump (which pycolmap's import installs for SIGTERM, and which hung a training run)."""
    import os
    import signal

    env = {**os.environ, "PLLOC_HUGEPAGES": "0"}
    proc = subprocess.Popen(
        [sys.executable, "-c", SIGTERM_SCRIPT, "sample", "-o", str(tmp_path / "x.png")],
        stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=env,
    )  # fmt: skip
    try:
        assert proc.stdout.readline().strip() == "ready"
        proc.send_signal(signal.SIGTERM)
        _, err = proc.communicate(timeout=30)
    finally:
        proc.kill()
    assert proc.returncode == 143, err
    assert "Terminated; rerun the same command to resume." in err
    assert "stack trace" not in err and "Traceback" not in err


def test_importing_pycolmap_through_plloc_keeps_sigterm_default():
    """Library use: plloc's modules import pycolmap through ``import_pycolmap``, so a ``kill``
    ends the caller's process as it would without pycolmap (no glog stack dump)."""
    import signal

    code = (
        "import os, signal, time\n"
        "from plloc.runtime import import_pycolmap\n"
        "import_pycolmap()\n"
        "os.kill(os.getpid(), signal.SIGTERM)\n"
        "time.sleep(10)\n"
    )
    proc = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60)
    assert proc.returncode == -signal.SIGTERM, proc.stderr
    assert "stack trace" not in proc.stderr and "Aborted" not in proc.stderr
