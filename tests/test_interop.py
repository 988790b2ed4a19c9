"""hloc's file layouts: export field by field as hloc reads them, import, round trips."""

import logging
import os

import h5py
import numpy as np
import pytest

import plloc
from plloc import extract
from plloc import match as match_stage
from plloc.interop import hloc
from plloc.io import (
    FeatureFile,
    MatchFile,
    StageMismatch,
    file_sha256,
    match_entries,
    read_features,
    write_features,
    write_header,
)
from plloc.types import Features

from .test_cli import plloc_cli
from .test_integrity import images, tiny_eth3d  # noqa: F401 (fixture)


@pytest.fixture()
def stage_files(images, tmp_path, random_checkpoint):  # noqa: F811
    model = plloc.load_model(random_checkpoint, max_keypoints=64)
    feats = extract.run(model, images, tmp_path / "features.h5")
    pairs = [("a/b.png", "c.png"), ("a|b.png", "c.png"), ("a/b.png", "a|b.png")]
    matches = match_stage.run(feats, pairs, tmp_path / "matches.h5")
    return feats, matches, pairs


def test_export_is_hlocs_layout_and_round_trips(stage_files, tmp_path):
    feats, matches, pairs = stage_files
    hf = hloc.export_features(feats, tmp_path / "feats-hloc.h5")
    hm = hloc.export_matches(matches, feats, tmp_path / "matches-hloc.h5")
    with FeatureFile(feats) as ff, h5py.File(hf, "r") as h5:
        for name in ff.names:
            f = ff.read(name)
            g = h5[name]  # hloc: hfile[name]["keypoints"] etc., '/' in names nests groups
            assert np.allclose(g["keypoints"][()], f.keypoints - 0.5)  # hloc's pixel centre is (0, 0)
            assert g["descriptors"].shape == (128, len(f.keypoints))  # D x N
            assert np.array_equal(g["scores"][()], f.keypoint_scores)
            assert tuple(g["image_size"][()]) == f.image_size and "uncertainty" in g["keypoints"].attrs
    with FeatureFile(feats) as ff, MatchFile(matches) as mf, h5py.File(hm, "r") as h5:
        for a, b in match_entries(mf.h5):
            grp = h5[f"{a.replace('/', '-')}/{b.replace('/', '-')}"]  # hloc's names_to_pair
            m0 = grp["matches0"][()]
            assert m0.dtype == np.int16 and len(m0) == len(ff.read(a).keypoints)
            assert grp["matching_scores0"].dtype == np.float16
            pm = mf.get(a, b).point_matches
            assert set(map(tuple, pm.tolist())) == {(i, int(j)) for i, j in enumerate(m0) if j >= 0}
    # back to plloc, with plloc's lines: the same features and matches
    back_f = hloc.import_features(hf, tmp_path / "back.h5", lines_from=feats)
    back_m = hloc.import_matches(hm, back_f, pairs, tmp_path / "back_m.h5", line_matches_from=matches)
    with FeatureFile(feats) as a, FeatureFile(back_f) as b:
        for name in a.names:
            fa, fb = a.read(name), b.read(name)
            for k in ("keypoints", "descriptors", "keypoint_scores", "lines", "line_descriptors"):
                assert np.array_equal(getattr(fa, k), getattr(fb, k)), k
    with MatchFile(matches) as ma, MatchFile(back_m) as mb:
        for p in pairs:
            x, y = ma.get(*p), mb.get(*p)
            assert sorted(map(tuple, x.point_matches.tolist())) == sorted(
                map(tuple, y.point_matches.tolist())
            )
            assert np.array_equal(x.line_matches, y.line_matches)
    # the CLI does the same
    plloc_cli("convert", feats, "--to", "hloc", "-o", tmp_path / "cli.h5")
    with h5py.File(tmp_path / "cli.h5", "r") as h5:
        assert h5["c.png"]["descriptors"].shape[0] == 128


def test_old_and_reversed_pair_names_and_int32(tmp_path, caplog):
    with h5py.File(tmp_path / "m.h5", "w") as h5:
        g = h5.create_group("sub-a.png_b.png")  # older hloc: name0_name1, '/' -> '-'
        g["matches0"] = np.array([1, -1, 0], np.int16)
        g["matching_scores0"] = np.array([0.9, 0, 0.5], np.float16)
    with h5py.File(tmp_path / "m.h5", "r") as h5:
        m0, s0, swapped = hloc.read_hloc_matches(h5, "sub/a.png", "b.png")
        assert list(m0) == [1, -1, 0] and not swapped
        assert hloc.read_hloc_matches(h5, "b.png", "sub/a.png")[2]  # found reversed
        assert hloc.read_hloc_matches(h5, "x.png", "b.png") is None
    # >= 32768 keypoints: matches0 are int32, with a warning
    rng = np.random.default_rng(0)
    n = 33000
    big = Features(
        rng.uniform(1, 100, (n, 2)).astype(np.float32), np.ones(n, np.float32),
        np.ones((n, 8), np.float32) / np.sqrt(8), np.zeros((0, 2, 2), np.float32), np.zeros(0, np.float32),
        np.zeros((0, 2, 8), np.float32), (100, 100),
    )  # fmt: skip
    feats = tmp_path / "big.h5"
    with h5py.File(feats, "w") as h5:
        write_header(h5, {"stage": "features", "test": True})
        da = write_features(h5, "a.png", big)
        db = write_features(h5, "b.png", big)
    pm = np.stack([np.arange(n), np.arange(n)[::-1]], 1).astype(np.int32)
    with h5py.File(tmp_path / "mm.h5", "w") as h5:
        write_header(h5, {"stage": "matches"})
        m = plloc.Matches(pm, np.ones(n, np.float32), np.zeros((0, 2), np.int32), np.zeros(0, np.float32),
                          np.zeros(0, bool))  # fmt: skip
        from plloc.io import write_matches

        write_matches(h5, "a.png", "b.png", m, {"features0": da, "features1": db, "geometry": ""})
    with caplog.at_level(logging.WARNING):
        out = hloc.export_matches(tmp_path / "mm.h5", feats, tmp_path / "mm-hloc.h5")
    assert "int32" in caplog.text
    with h5py.File(out, "r") as h5:
        m0 = h5["a.png/b.png"]["matches0"][()]
        assert m0.dtype == np.int32 and m0[0] == n - 1 and m0.max() == n - 1


def test_export_matches_refuses_matches_of_other_features(stage_files, tmp_path):
    """Same image names and keypoint counts, other keypoints: matches0 would index the wrong
    keypoints, so the matches' feature digests must be those of --features."""
    feats, matches, pairs = stage_files
    other = tmp_path / "other.h5"
    with FeatureFile(feats) as ff, h5py.File(other, "w") as h5:
        write_header(h5, {"stage": "features", "test": "other"})
        for name in ff.names:
            f = ff.read(name)
            f.keypoints = f.keypoints[::-1].copy()  # same count, other order
            write_features(h5, name, f)
    refused = r"matches of \(a/b.png, .*\) were computed from other features than .*other.h5"
    with pytest.raises(StageMismatch, match=refused):
        hloc.export_matches(matches, other, tmp_path / "mh.h5")
    assert not (tmp_path / "mh.h5").exists()
    proc = plloc_cli(
        "convert", matches, "--to", "hloc", "--features", other, "-o", tmp_path / "mh.h5", check=False
    )
    assert proc.returncode == 2 and "rerun `plloc match`" in proc.stderr and "Traceback" not in proc.stderr
    hloc.export_matches(matches, feats, tmp_path / "mh.h5")  # its own features: fine


@pytest.mark.slow
def test_convert_refuses_output_that_is_an_input(stage_files, tmp_path):
    feats, matches, pairs = stage_files
    hf = hloc.export_features(feats, tmp_path / "h.h5")
    hm = hloc.export_matches(matches, feats, tmp_path / "hm.h5")
    os.symlink(feats, tmp_path / "link.h5")
    before = {p: file_sha256(p) for p in (feats, matches, hf, hm)}
    calls = [
        lambda: hloc.export_features(feats, feats),
        lambda: hloc.export_features(feats, tmp_path / "link.h5"),  # a symlink to the input
        lambda: hloc.export_features(feats, tmp_path / "x" / ".." / feats.name),  # another spelling
        lambda: hloc.export_matches(matches, feats, matches),
        lambda: hloc.export_matches(matches, feats, feats),
        lambda: hloc.import_features(hf, hf),
        lambda: hloc.import_features(hf, feats, lines_from=feats),
        lambda: hloc.import_matches(hm, feats, pairs, hm),
        lambda: hloc.import_matches(hm, feats, pairs, matches, line_matches_from=matches),
    ]
    for call in calls:
        with pytest.raises(ValueError, match="is the input .*Give another output path"):
            call()
    assert before == {p: file_sha256(p) for p in before}
    proc = plloc_cli("convert", feats, "--to", "hloc", "-o", tmp_path / "link.h5", check=False)
    assert proc.returncode == 2 and "is the input" in proc.stderr and "Traceback" not in proc.stderr
    assert file_sha256(feats) == before[feats]


@pytest.mark.slow
def test_hloc_features_where_plloc_features_are_expected(stage_files, tmp_path):
    feats, matches, pairs = stage_files
    hf = hloc.export_features(feats, tmp_path / "h.h5")
    hint = r"hloc's layout.*plloc convert .*h\.h5 --from hloc -o FEATURES\.h5"
    with pytest.raises(StageMismatch, match=hint):
        FeatureFile(hf)
    with pytest.raises(ValueError, match=hint):
        read_features(hf, "c.png")
    with pytest.raises(ValueError, match=hint):
        match_stage.run(hf, pairs, tmp_path / "m.h5")
    for args in (
        ("match", hf, "--exhaustive", "-o", tmp_path / "m.h5"),
        ("pairs", "--features", hf, "--sequential", 1, "-o", tmp_path / "p.txt"),
    ):
        proc = plloc_cli(*args, check=False)
        assert proc.returncode == 2 and "--from hloc" in proc.stderr and "Traceback" not in proc.stderr
    # plloc files that are not hloc's keep their own messages
    with h5py.File(tmp_path / "old.h5", "w") as h5:
        h5.create_group("c.png").create_dataset("keypoints", data=np.zeros((1, 2)))
    with pytest.raises(StageMismatch, match="schema None") as e:
        FeatureFile(tmp_path / "old.h5")
    assert "hloc's layout" not in str(e.value)
    with pytest.raises(ValueError, match="incomplete"):
        read_features(tmp_path / "old.h5", "c.png")


@pytest.mark.slow
def test_triangulate_from_hloc_files(tmp_path, random_checkpoint):
    """Points and matches from hloc's files (here: plloc's, converted), lines from plloc:
    the same map as the direct run."""
    from plloc.mapping.triangulation import triangulate_scene

    images_dir, ref = tiny_eth3d(tmp_path / "eth3d")
    model = plloc.load_model(random_checkpoint, max_keypoints=256)
    direct = triangulate_scene(images_dir, ref, tmp_path / "direct", model=model, lines=False)
    d = tmp_path / "direct"
    hf = hloc.export_features(d / "features.h5", tmp_path / "h_feats.h5")
    hm = hloc.export_matches(d / "matches.h5", d / "features.h5", tmp_path / "h_matches.h5")
    with MatchFile(d / "matches.h5") as mf:
        pairs = list(match_entries(mf.h5))
    f2 = hloc.import_features(hf, tmp_path / "p_feats.h5", lines_from=d / "features.h5")
    m2 = hloc.import_matches(hm, f2, pairs, tmp_path / "p_matches.h5", line_matches_from=d / "matches.h5")
    proc = plloc_cli(
        "triangulate", "--images", images_dir, "--reference", ref, "-o", tmp_path / "via_hloc",
        "--features", f2, "--matches", m2, "--no-lines",
    )  # fmt: skip
    assert f"{direct.reconstruction.num_points3D()}" in proc.stdout.split("points3D:")[1].split()[0]


def test_limap_lines_into_a_plloc_map(tmp_path, random_checkpoint):
    """plloc's 2D lines and matches through LIMAP's triangulation, back as the map's lines."""
    pytest.importorskip("limap")  # optional extra plloc[limap]; pylimap pins pycolmap 4.2.0
    from plloc.interop.limap import export_structure_db, triangulate_map_lines
    from plloc.localization import LocalizationMap
    from plloc.mapping.export import read_tracks
    from plloc.mapping.triangulation import triangulate_scene

    images_dir, ref = tiny_eth3d(tmp_path / "eth3d")
    model = plloc.load_model(random_checkpoint, max_keypoints=256)
    triangulate_scene(images_dir, ref, tmp_path / "map", model=model)
    assert export_structure_db(tmp_path / "map", tmp_path / "s.db").is_file()
    out = triangulate_map_lines(tmp_path / "map", use_in_map=True)
    tracks, names, identity = read_tracks(out)
    assert identity["source"] == "limap" and len(names) == 4
    LocalizationMap.load(tmp_path / "map")  # map.json records LIMAP's lines: still consistent
