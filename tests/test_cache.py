"""Extract once: the content-addressed feature cache shared by output folders, and the
image-path API (``model.extract(path)``, ``plloc.read_image``)."""

import logging

import cv2
import numpy as np
import pytest


@pytest.fixture
def photos(tmp_path):
    from plloc.sample import sample_image

    d = tmp_path / "photos"
    d.mkdir()
    for k in range(3):
        img = sample_image(160, 120, seed=k)
        cv2.imwrite(str(d / f"p{k}.png"), cv2.cvtColor(img, cv2.COLOR_RGB2BGR))
    return d


@pytest.fixture
def model(random_checkpoint):
    import plloc

    return plloc.load_model(random_checkpoint, device="cpu", max_keypoints=128)


def _digests(path):
    from plloc.io import FeatureFile

    with FeatureFile(path) as ff:
        return {n: ff.digest(n) for n in ff.names}


@pytest.mark.slow
def test_second_output_folder_extracts_nothing(photos, model, tmp_path, monkeypatch, caplog):
    import plloc
    from plloc import extract

    cache = tmp_path / "cache"
    st = {}
    extract.run(model, photos, tmp_path / "a" / "features.h5", cache=cache, stats=st)
    assert (st["extracted"], st["cached"], st["done"]) == (3, 0, 0)
    assert len(list(cache.rglob("*.h5"))) == 3
    st = {}
    extract.run(model, photos, tmp_path / "b" / "features.h5", cache=cache, stats=st)
    assert (st["extracted"], st["cached"]) == (0, 3)
    assert _digests(tmp_path / "a" / "features.h5") == _digests(tmp_path / "b" / "features.h5")

    # other options: other features, so nothing is reused
    other = plloc.load_model(model.spec["weights"], device="cpu", max_keypoints=64)
    st = {}
    extract.run(other, photos, tmp_path / "c" / "features.h5", cache=cache, stats=st)
    assert (st["extracted"], st["cached"]) == (3, 0)

    # an image whose content changed is extracted again; the others come from the cache
    from plloc.sample import sample_image

    cv2.imwrite(str(photos / "p1.png"), sample_image(160, 120, seed=9))
    st = {}
    extract.run(model, photos, tmp_path / "d" / "features.h5", cache=cache, stats=st)
    assert (st["extracted"], st["cached"]) == (1, 2)

    # a damaged entry is a miss, said once, and rewritten
    from plloc.cache import FeatureCache
    from plloc.io import file_sha256

    victim = FeatureCache(extract.features_identity(model), cache).path(file_sha256(photos / "p0.png"))
    assert victim.is_file()
    victim.write_bytes(b"not hdf5")
    st = {}
    with caplog.at_level(logging.WARNING):
        extract.run(model, photos, tmp_path / "e" / "features.h5", cache=cache, stats=st)
    assert st["extracted"] == 1 and st["cached"] == 2 and "damaged feature cache entry" in caplog.text

    # off: neither read nor written; overwrite: extracted again without reading it
    n_entries = len(list(cache.rglob("*.h5")))
    st = {}
    extract.run(model, photos, tmp_path / "f" / "features.h5", cache=False, stats=st)
    assert st["extracted"] == 3 and len(list(cache.rglob("*.h5"))) == n_entries
    st = {}
    extract.run(model, photos, tmp_path / "b" / "features.h5", cache=cache, overwrite=True, stats=st)
    assert st["extracted"] == 3 and st["cached"] == 0

    # the default folder follows $PLLOC_FEATURE_CACHE (tests never touch the user's cache)
    from plloc.cache import feature_cache_dir

    monkeypatch.setenv("PLLOC_FEATURE_CACHE", str(tmp_path / "env_cache"))
    assert feature_cache_dir() == tmp_path / "env_cache"
    extract.run(model, photos, tmp_path / "g" / "features.h5", stats=(st := {}))
    assert st["extracted"] == 0 or len(list((tmp_path / "env_cache").rglob("*.h5"))) == 3


def test_entry_identity_is_image_weights_and_options(model):
    from plloc.cache import FeatureCache
    from plloc.extract import features_identity

    a = FeatureCache(features_identity(model), "/nonexistent")
    ident = a.entry_identity("ab" * 32)
    assert ident["image_sha256"] == "ab" * 32 and ident["weights_sha256"] == model.weights_sha256
    assert a.path("ab" * 32) != a.path("cd" * 32)
    assert a.get("ab" * 32) is None  # a missing folder is a miss, not an error


def test_extract_cli_no_cache_flag(photos, random_checkpoint, tmp_path, capsys):
    from plloc.cli import main

    args = ["extract", str(photos), "--weights", str(random_checkpoint), "--max-keypoints", "64"]
    assert main([*args, "-o", str(tmp_path / "a.h5")]) == 0
    assert "3 images extracted, 0 from the feature cache" in capsys.readouterr().out
    assert main([*args, "-o", str(tmp_path / "b.h5")]) == 0
    assert "0 images extracted, 3 from the feature cache" in capsys.readouterr().out
    assert main([*args, "-o", str(tmp_path / "c.h5"), "--no-cache"]) == 0
    assert "3 images extracted, 0 from the feature cache" in capsys.readouterr().out


def test_extract_takes_a_path_and_read_image_is_rgb(photos, model, tmp_path):
    import plloc

    path = photos / "p0.png"
    a, b = model.extract(path), model.extract(plloc.read_image(path))
    assert len(a.keypoints) > 0
    for k in ("keypoints", "descriptors", "lines", "line_descriptors"):
        np.testing.assert_array_equal(getattr(a, k), getattr(b, k))
    np.testing.assert_array_equal(model.extract(str(path)).keypoints, a.keypoints)
    red = np.zeros((20, 30, 3), np.uint8)
    red[..., 2] = 255  # BGR: red
    cv2.imwrite(str(tmp_path / "red.png"), red)
    assert plloc.read_image(tmp_path / "red.png")[0, 0].tolist() == [255, 0, 0]  # RGB
    with pytest.raises(FileNotFoundError):
        model.extract(tmp_path / "missing.png")
