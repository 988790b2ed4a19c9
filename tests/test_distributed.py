"""Extraction and matching on a local two-worker Ray cluster: the same datasets as one
process (with the workers' thread count), and a killed run's shards are resumed."""

import cv2
import h5py
import numpy as np
import pytest

import plloc
from plloc import extract
from plloc.sample import sample_image

ray = pytest.importorskip("ray")  # plloc[cluster]; the dev extra installs it


def datasets(path) -> dict:
    out = {}

    def visit(name, obj):
        if isinstance(obj, h5py.Dataset):
            out[name] = (obj.dtype.str, obj[()])

    with h5py.File(path, "r") as h5:
        h5.visititems(visit)
    return out


def same(a, b) -> bool:
    da, db = datasets(a), datasets(b)
    return da.keys() == db.keys() and all(
        da[k][0] == db[k][0] and np.array_equal(da[k][1], db[k][1]) for k in da
    )


@pytest.fixture(scope="module")
def pool():
    from plloc.distributed import RayPool

    p = RayPool(workers=2, threads=1)
    yield p
    p.close()


@pytest.mark.slow
def test_two_workers_equal_one_process_and_resume(tmp_path, random_checkpoint, pool):
    from .test_cli import plloc_cli

    root = tmp_path / "images"
    (root / "sub").mkdir(parents=True)
    names = ["a.png", "b.png", "c.png", "sub/d.png", "e.png"]
    for i, n in enumerate(names):
        cv2.imwrite(str(root / n), sample_image(160, 120, seed=i))
    common = ["--weights", random_checkpoint, "--max-keypoints", 64, "--threads", 1]
    # one process, one thread (what each worker uses) vs two workers on a local Ray cluster
    plloc_cli("extract", root, "-o", tmp_path / "single.h5", *common)
    plloc_cli("match", tmp_path / "single.h5", "--exhaustive", "-o", tmp_path / "single_m.h5", "--threads", 1)
    proc = plloc_cli("extract", root, "-o", tmp_path / "dist.h5", *common, "--workers", 2)
    assert "Features written" in proc.stdout
    assert "Discarding" not in proc.stdout + proc.stderr  # (the shards' lock files are not shards)
    assert same(tmp_path / "single.h5", tmp_path / "dist.h5")
    dist, dist_m = tmp_path / "dist.h5", tmp_path / "dist_m.h5"
    proc = plloc_cli("match", dist, "--exhaustive", "-o", dist_m, "--threads", 1, "--workers", 2)
    assert "Discarding" not in proc.stdout + proc.stderr
    assert same(tmp_path / "single_m.h5", tmp_path / "dist_m.h5")
    assert not (tmp_path / "dist.h5.shards").exists()
    # a killed run: the workers finished two images, the driver never merged them; the
    # rerun merges them and extracts only the rest
    model = plloc.load_model(random_checkpoint, max_keypoints=64)
    out = tmp_path / "resumed.h5"
    pool.extract(model.spec, root, names[:2], out)
    assert (tmp_path / "resumed.h5.shards").is_dir()
    seen = []
    orig = pool.extract
    pool.extract = lambda spec, d, todo, o: seen.append(list(todo)) or orig(spec, d, todo, o)
    try:
        extract.run(model, root, out, pool=pool, cache=False)  # the pool, not the feature cache
    finally:
        pool.extract = orig
    assert [sorted(s) for s in seen] == [sorted(names[2:])] and same(tmp_path / "dist.h5", out)
    with h5py.File(out, "r") as h5:
        assert sorted(plloc.io.list_images(h5)) == sorted(names)


def test_cluster_flags_without_ray_say_how_to_install(monkeypatch):
    import builtins

    from plloc.distributed import RayPool

    real = builtins.__import__

    def no_ray(name, *a, **k):
        if name == "ray":
            raise ImportError("no ray")
        return real(name, *a, **k)

    monkeypatch.setattr(builtins, "__import__", no_ray)
    with pytest.raises(ValueError, match="plloc\\[cluster\\]"):
        RayPool(workers=2)
