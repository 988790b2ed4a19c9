"""Point/line matchers, pairs, matches.h5, `plloc match` / `plloc show`, metrics."""

import cv2
import h5py
import numpy as np
import pytest
import torch

from plloc import match as match_stage
from plloc.evaluation import line_repeatability, pose_auc
from plloc.geometry import orthogonal_distance, warp_points
from plloc.io import list_pairs, read_matches, write_features, write_header
from plloc.matching import (
    guided_line_mask,
    match_lines,
    match_points,
    match_points_batch,
    sinkhorn_log,
    two_view_geometry,
)
from plloc.pairs import exhaustive_pairs, pose_pairs, read_pairs, write_pairs
from plloc.types import Features, Matches

from .test_cli import plloc_cli


def unit(x):
    return x / np.linalg.norm(x, axis=-1, keepdims=True)


def noisy(d, rng, s=0.15):
    return unit(d + s * rng.standard_normal(d.shape) / np.sqrt(d.shape[-1])).astype(np.float32)


def naive_sinkhorn(scores, bin_score, iters):
    m, n = scores.shape
    z = torch.full((m + 1, n + 1), float(bin_score))
    z[:m, :n] = scores
    norm = -np.log(m + n)
    log_mu = torch.tensor([norm] * m + [np.log(n) + norm], dtype=torch.float32)
    log_nu = torch.tensor([norm] * n + [np.log(m) + norm], dtype=torch.float32)
    u, v = torch.zeros(m + 1), torch.zeros(n + 1)
    for _ in range(iters):
        u = log_mu - torch.logsumexp(z + v[None], dim=1)
        v = log_nu - torch.logsumexp(z + u[:, None], dim=0)
    return z + u[:, None] + v[None] - norm


def test_sinkhorn_matches_logsumexp_reference():
    torch.manual_seed(0)
    s = torch.rand(40, 55) * 2 - 1
    for temp in (0.02, 0.1):
        ref = naive_sinkhorn(s / temp, 0.5 / temp, 30)
        got = sinkhorn_log(s / temp, 0.5 / temp, 30)
        assert torch.allclose(got.exp(), ref.exp(), atol=1e-4)
    # real rows are (near) stochastic after enough iterations
    p = sinkhorn_log(s / 0.1, 5.0, 200).exp()
    assert torch.allclose(p[:-1].sum(1), torch.ones(40), atol=1e-3)


def test_point_mnn_recovers_permutation_and_filters():
    rng = np.random.default_rng(0)
    d0 = unit(rng.standard_normal((300, 128))).astype(np.float32)
    perm = rng.permutation(300)
    d1 = noisy(d0[perm], rng)
    m, s = match_points(d0, d1)
    assert m.dtype == np.int32 and m.shape[1] == 2 and len(m) >= 295
    assert (perm[m[:, 1]] == m[:, 0]).all()
    assert np.all(s > 0.9)
    batch = match_points_batch(np.stack([d0, d0]), np.stack([d1, d0]))
    assert (batch[0] == m).all() and (batch[1][:, 0] == batch[1][:, 1]).all() and len(batch[1]) == 300
    m2, _ = match_points(d0, d1, min_similarity=1.01)
    assert len(m2) == 0
    with pytest.raises(ValueError, match="different sizes"):
        match_points(d0, d1[:, :64])


def test_point_matching_restricted_to_candidates():
    rng = np.random.default_rng(1)
    d0 = unit(rng.standard_normal((50, 64))).astype(np.float32)
    d1 = noisy(d0, rng)
    cand = np.ones((50, 50), bool)
    cand[np.arange(10), np.arange(10)] = False  # the true partners of 0..9 are not allowed
    m, _ = match_points(d0, d1, candidates=cand)
    assert len(m) >= 40 and cand[m[:, 0], m[:, 1]].all()
    assert (m[:, 0] == m[:, 1]).sum() == len(m) - np.isin(m[:, 0], np.arange(10)).sum()
    none, _ = match_points(d0, d1, candidates=np.zeros((50, 50), bool))
    assert len(none) == 0  # no candidate, no match (never an arbitrary argmax)
    with pytest.raises(ValueError, match="candidates must be"):
        match_points(d0, d1, candidates=cand[:10])


def test_sampson_mask_keeps_epipolar_pairs():
    from plloc.geometry import sampson_error, sampson_mask

    rng = np.random.default_rng(2)
    K = np.array([[500.0, 0, 320], [0, 500, 240], [0, 0, 1]])
    ang = 0.1
    R = np.array([[np.cos(ang), 0, np.sin(ang)], [0, 1, 0], [-np.sin(ang), 0, np.cos(ang)]])
    t = np.array([-0.5, 0.05, 0.02])
    tx = np.array([[0, -t[2], t[1]], [t[2], 0, -t[0]], [-t[1], t[0], 0]])
    F = np.linalg.inv(K).T @ tx @ R @ np.linalg.inv(K)
    X = rng.uniform([-1, -1, 3], [1, 1, 6], (200, 3))
    x0 = X @ K.T
    x1 = (X @ R.T + t) @ K.T
    x0, x1 = x0[:, :2] / x0[:, 2:], x1[:, :2] / x1[:, 2:]
    mask = sampson_mask(x0, x1, F, 2.0)
    assert mask[np.arange(200), np.arange(200)].all()  # true correspondences
    assert mask.mean() < 0.05  # a 2 px band holds few of the other pairs
    i, j = rng.integers(0, 200, (2, 500))
    np.testing.assert_array_equal(mask[i, j], sampson_error(F, x0[i], x1[j]) <= 2.0)
    f0 = Features.empty((640, 480))
    with pytest.raises(ValueError, match="no fundamental matrix"):
        match_stage.match_pair(f0, f0, match_stage.MatchConfig(epipolar_threshold=4.0))


@pytest.mark.parametrize("method", ["sinkhorn", "nn"])
def test_line_matcher_recovers_lines_and_flips(method):
    rng = np.random.default_rng(1)
    n = 200
    d0 = unit(rng.standard_normal((n, 2, 128))).astype(np.float32)
    perm = rng.permutation(n)
    flip = rng.random(n) < 0.5
    d1 = d0[perm].copy()
    d1[flip] = d1[flip][:, ::-1]
    d1 = noisy(d1, rng)
    extra = unit(rng.standard_normal((50, 2, 128))).astype(np.float32)  # unmatched lines
    d1 = np.concatenate([d1, extra])
    m, s, f = match_lines(d0, d1, method=method)
    assert m.dtype == np.int32 and len(m) >= 190
    assert (m[:, 1] < n).all() and (perm[m[:, 1]] == m[:, 0]).all()
    assert (f == flip[m[:, 1]]).all()
    assert np.all(np.diff(s) <= 1e-6)  # sorted by score
    # unmatched lines only: OT with the dustbin returns (almost) nothing
    m_none, _, _ = match_lines(d0[:50], extra, method="sinkhorn")
    assert len(m_none) <= 2 or method == "nn"
    with pytest.raises(ValueError, match="L x 2 x D"):
        match_lines(d0[:, 0], d1)
    with pytest.raises(ValueError, match="Unknown line matcher option"):
        match_lines(d0, d1, temprature=0.1)


def test_guided_mask_rejects_inconsistent_pairs():
    rng = np.random.default_rng(2)
    H = np.array([[0.9, 0.1, 20], [-0.05, 1.1, -10], [1e-4, 2e-4, 1]])
    segs0 = rng.uniform(20, 400, (100, 2, 2))
    segs1 = warp_points(H, segs0)
    kp0 = rng.uniform(0, 500, (200, 2))
    kp1 = warp_points(H, kp0)
    pm = np.stack([np.arange(200)] * 2, 1)
    geom = two_view_geometry(kp0, kp1, pm)
    assert geom[0] == "homography" and np.allclose(geom[1] / geom[1][2, 2], H, atol=1e-3)
    mask = guided_line_mask(segs0, segs1, geom)
    assert mask.diagonal().all() and mask.mean() < 0.1
    # identical descriptors for every line: only the geometry can find the right pairs
    d = np.repeat(unit(rng.standard_normal((1, 2, 128))), 100, 0).astype(np.float32)
    d = noisy(d, rng, 0.05)
    m, _, _ = match_lines(d, d[::-1].copy()[::-1].copy(), candidates=mask)
    assert (m[:, 0] == m[:, 1]).mean() > 0.9


def test_pairs_from_list_exhaustive_and_poses(tmp_path):
    assert exhaustive_pairs(["c", "a", "b"]) == [("a", "b"), ("a", "c"), ("b", "c")]
    p = tmp_path / "pairs.txt"
    write_pairs(p, [("a.png", "b/c.png")])
    p.write_text(p.read_text() + "\n# comment\n")
    assert read_pairs(p) == [("a.png", "b/c.png")]
    p.write_text("a.png\n")
    with pytest.raises(ValueError, match="expected 'name0 name1'"):
        read_pairs(p)
    # cameras on a line looking along +z; one looks backwards
    poses = {}
    for i in range(5):
        poses[f"{i}"] = np.c_[np.eye(3), [-i, 0, 0]]
    poses["back"] = np.c_[np.diag([-1.0, 1, -1]), [0, 0, 0]]
    pairs = pose_pairs(poses, num_neighbors=1, max_angle=30)
    assert ("0", "1") in pairs and all("back" not in p for p in pairs)
    # a negative count once sliced the neighbour list from the end; NaN / 0 deg gave no pairs
    for kw, what in (
        ({"num_neighbors": -3}, "num_neighbors"),
        ({"num_neighbors": 0}, "num_neighbors"),
        ({"max_angle": float("nan")}, "max_angle"),
        ({"max_angle": 0.0}, "max_angle"),
        ({"min_baseline": -1.0}, "min_baseline"),
    ):
        with pytest.raises(ValueError, match=what):
            pose_pairs(poses, **kw)
    # written in a new folder, through a temp file
    write_pairs(tmp_path / "new" / "p.txt", pairs)
    assert read_pairs(tmp_path / "new" / "p.txt") == pairs
    assert not (tmp_path / "new" / "p.txt.tmp").exists()


def test_pose_pairs_in_row_blocks_equal_the_full_matrices():
    """pose_pairs works on blocks of rows (memory linear in the images); the pairs are those
    of the N x N distance and angle matrices, across block boundaries too."""
    from scipy.spatial.transform import Rotation

    rng = np.random.default_rng(0)
    n = 2300  # three blocks
    R = Rotation.from_rotvec(rng.normal(0, 0.6, (n, 3))).as_matrix()
    C = rng.uniform(-5, 5, (n, 3))
    poses = {f"im{k:05d}": np.c_[R[k], -R[k] @ C[k]] for k in range(n)}
    names = sorted(poses)
    dist = np.linalg.norm(C[:, None] - C[None], axis=-1)
    ang = np.degrees(np.arccos(np.clip(R[:, 2] @ R[:, 2].T, -1, 1)))
    ok = (ang <= 40) & (dist >= 0.3)
    np.fill_diagonal(ok, False)
    want = set()
    for i in range(n):
        cand = np.flatnonzero(ok[i])
        want |= {tuple(sorted((names[i], names[j]))) for j in cand[np.argsort(dist[i, cand])][:7]}
    assert pose_pairs(poses, num_neighbors=7, max_angle=40, min_baseline=0.3) == sorted(want)


def random_features(rng, n=50, lines=20, size=(160, 120)):
    return Features(
        keypoints=rng.uniform(0, 100, (n, 2)).astype(np.float32),
        keypoint_scores=rng.random(n).astype(np.float32),
        descriptors=unit(rng.standard_normal((n, 128))).astype(np.float32),
        lines=rng.uniform(0, 100, (lines, 2, 2)).astype(np.float32),
        line_scores=rng.random(lines).astype(np.float32),
        line_descriptors=unit(rng.standard_normal((lines, 2, 128))).astype(np.float32),
        image_size=size,
    )


@pytest.fixture()
def feature_file(tmp_path):
    rng = np.random.default_rng(3)
    path = tmp_path / "features.h5"
    base = random_features(rng)
    with h5py.File(path, "w") as h5:
        write_header(h5, {"test": True})
        for name in ["a.png", "sub/b.png", "c.png"]:
            f = random_features(rng)
            f.descriptors = noisy(base.descriptors, rng)
            f.line_descriptors = noisy(base.line_descriptors, rng)
            write_features(h5, name, f)
    for name, seed in (("a.png", 0), ("sub/b.png", 1), ("c.png", 2)):
        (tmp_path / "img" / name).parent.mkdir(parents=True, exist_ok=True)
        cv2.imwrite(
            str(tmp_path / "img" / name),
            (np.random.default_rng(seed).random((120, 160)) * 255).astype(np.uint8),
        )
    return path


def test_match_stage_layout_resume_and_reverse(feature_file, tmp_path):
    out = tmp_path / "matches.h5"
    pairs = [("a.png", "sub/b.png"), ("c.png", "a.png")]
    match_stage.run(feature_file, pairs, out)
    with h5py.File(out, "r") as h5:
        assert sorted(list_pairs(h5)) == sorted(pairs)
        grp = h5["a.png/sub%2Fb.png"]
        assert grp["point_matches"].dtype == np.int32 and grp["point_matches"].shape[1] == 2
        assert grp["line_flips"].dtype == bool
    m = read_matches(out, "a.png", "sub/b.png")
    r = read_matches(out, "sub/b.png", "a.png")
    assert len(m.point_matches) >= 45 and len(m.line_matches) >= 15
    assert (r.point_matches == m.point_matches[:, ::-1]).all()
    # a rerun with one more pair only matches the new one; the output stays complete
    match_stage.run(feature_file, [*pairs, ("sub/b.png", "c.png")], out)
    with h5py.File(out, "r") as h5:
        assert len(list_pairs(h5)) == 3
    assert not out.with_name(out.name + ".partial").exists()
    with pytest.raises(KeyError, match="not in"):
        match_stage.run(feature_file, [("a.png", "missing.png")], tmp_path / "x.h5")
    with pytest.raises(KeyError, match="No matches"):
        read_matches(out, "a.png", "nothing.png")
    # a pairs file's path is taken as the CLI takes it; a string that is not one is refused
    (tmp_path / "pairs.txt").write_text("a.png sub/b.png\nc.png a.png\nsub/b.png c.png\n")
    match_stage.run(feature_file, tmp_path / "pairs.txt", out)  # all three stored: nothing to do
    with h5py.File(out, "r") as h5:
        assert len(list_pairs(h5)) == 3
    with pytest.raises(FileNotFoundError, match="Pairs file not found"):
        match_stage.run(feature_file, "a.png c.png", tmp_path / "y.h5")
    with pytest.raises(ValueError, match="tuples of image names"):
        match_stage.run(feature_file, ["a.png c.png"], tmp_path / "y.h5")
    match_stage.run(feature_file, np.array([["a.png", "c.png"]]), tmp_path / "z.h5")  # np.loadtxt's rows
    assert list_pairs(h5py.File(tmp_path / "z.h5", "r")) == [("a.png", "c.png")]
    # a pair without line matches draws (OpenCV refused the empty palette)
    from plloc.io import read_features
    from plloc.viz import draw_matches

    fa, fb = read_features(feature_file, "a.png"), read_features(feature_file, "c.png")
    m = read_matches(out, "a.png", "c.png")
    none = Matches(m.point_matches, m.point_scores, np.zeros((0, 2), np.int32), np.zeros(0, np.float32),
                   np.zeros(0, bool))  # fmt: skip
    img = np.zeros((120, 160), np.uint8)
    assert draw_matches(img, img, fa, fb, none).ndim == 3


@pytest.mark.slow
def test_match_and_show_cli(feature_file, tmp_path):
    out = tmp_path / "m.h5"
    proc = plloc_cli("match", feature_file, "--exhaustive", "-o", out, "--guided")
    assert "3 pairs matched" in proc.stdout
    pic = tmp_path / "pair.png"
    plloc_cli(
        "show",
        "a.png",
        "sub/b.png",
        "--image-dir",
        tmp_path / "img",
        "--features",
        feature_file,
        "--matches",
        out,
        "-o",
        pic,
    )
    img = cv2.imread(str(pic))
    assert img.shape == (240, 320, 3)
    plloc_cli(
        "show",
        "c.png",
        "--image-dir",
        tmp_path / "img",
        "--features",
        feature_file,
        "-o",
        tmp_path / "one.png",
    )
    assert cv2.imread(str(tmp_path / "one.png")).shape == (120, 160, 3)
    proc = plloc_cli("match", feature_file, "-o", out, check=False)
    assert proc.returncode == 2 and "--pairs FILE or --exhaustive" in proc.stderr
    # matches drawn with other features (same names and counts), or features on another image,
    # were drawn without a word: their indices point at other keypoints
    other = tmp_path / "other.h5"
    rng = np.random.default_rng(9)
    with h5py.File(other, "w") as h5:
        write_header(h5, {"test": True})
        for name in ["a.png", "sub/b.png", "c.png"]:
            write_features(h5, name, random_features(rng))
    args = ["--image-dir", tmp_path / "img", "--matches", out, "-o", pic]
    proc = plloc_cli("show", "a.png", "sub/b.png", "--features", other, *args, check=False)
    assert proc.returncode == 2 and "computed from other features" in proc.stderr
    cv2.imwrite(str(tmp_path / "img" / "c.png"), np.zeros((60, 70), np.uint8))
    proc = plloc_cli("show", "c.png", "--image-dir", tmp_path / "img", "--features", feature_file, "-o", pic,
                     check=False)  # fmt: skip
    assert proc.returncode == 2 and "is 70 x 60" in proc.stderr
    # a recorded image digest that differs from the file's content is refused by name
    from plloc.extract import check_features_match_images

    entries = {
        "c.png": {"digest": "x", "image_sha256": "0" * 64},
        "a.png": {"digest": "y", "image_sha256": ""},
    }
    with pytest.raises(ValueError, match=r"other content .*\['c.png'\]"):
        check_features_match_images(entries, tmp_path / "img", ["a.png", "c.png"], feature_file)
    check_features_match_images(entries, tmp_path / "img", ["a.png"], feature_file)  # no digest: passes


def test_metrics():
    assert pose_auc([0.0, 0.0], [1, 5]) == pytest.approx([1.0, 1.0])
    assert pose_auc([np.inf], [1]) == pytest.approx([0.0])
    assert pose_auc([2.0], [4]) == pytest.approx([0.75])  # trapezoid over (0,0), (2,1), (4,1)
    rng = np.random.default_rng(4)
    segs = rng.uniform(10, 90, (30, 2, 2))
    H = np.eye(3)
    rep = line_repeatability(segs, segs, H, (100, 100), (100, 100))
    assert rep["rep@1"] == 1.0 and rep["loc_error"] == pytest.approx(0.0, abs=1e-9)
    shifted = segs + np.array([0.0, 2.0])
    d = orthogonal_distance(segs[:1], shifted[:1])[0, 0]
    assert 0 < d <= 2.0 + 1e-9
    rep = line_repeatability(segs, shifted, H, (100, 100), (100, 100))
    assert rep["rep@1"] < 0.5 and rep["rep@3"] > 0.9


@pytest.mark.slow
def test_boat_matching_bars():
    """Issue bars with ALIKED-n16 endpoints + classical lines, boat 1->2 at 800 px."""
    import plloc
    from plloc.evaluation import line_match_errors, load_oxford_homography, point_errors

    from .conftest import shared_path

    root = shared_path("homography", "boat")
    model = plloc.load_model(shared_path("teachers", "aliked-n16.pth"), device="cpu", resize=800)
    ims = [cv2.cvtColor(cv2.imread(str(root / f"img{i}.png")), cv2.COLOR_BGR2RGB) for i in (1, 2)]
    f0, f1 = (model.extract(im) for im in ims)
    H = load_oxford_homography(root / "H1to2p")
    m = match_stage.match_pair(f0, f1)
    perr = point_errors(f0.keypoints, f1.keypoints, m.point_matches, H)
    assert (perr <= 3).mean() >= 0.85
    lerr = line_match_errors(f0.lines, f1.lines, m.line_matches, H)
    assert len(lerr) >= 100 and (lerr[:100] <= 3).mean() >= 0.8


@pytest.mark.slow
def test_sequential_and_retrieval_pairs(feature_file, tmp_path):
    from plloc.pairs import retrieval_pairs, sequential_pairs

    assert sequential_pairs(["c", "a", "b", "d"], 2) == [
        ("a", "b"),
        ("a", "c"),
        ("b", "c"),
        ("b", "d"),
        ("c", "d"),
    ]
    rng = np.random.default_rng(0)
    # two "places": images of one place share most descriptors
    places = [unit(rng.standard_normal((400, 32))) for _ in range(2)]
    desc = {
        f"p{p}_{k}.png": noisy(places[p][rng.permutation(400)[:300]], rng, 0.3)
        for p in range(2)
        for k in range(3)
    }
    pairs = retrieval_pairs(desc, 2)
    assert pairs and all(a[:2] == b[:2] for a, b in pairs)  # never across places
    # more images than one block of rows: the pairs of the full similarity matrix
    from plloc.retrieval import VLAD

    many = {f"i{k:04d}": unit(rng.standard_normal((8, 32))).astype(np.float32) for k in range(1100)}
    names = sorted(many)
    vlad = VLAD.fit([many[n] for n in names], k=64, seed=0)
    g = np.stack([vlad.encode(many[n]) for n in names])
    sim = g @ g.T
    np.fill_diagonal(sim, -np.inf)
    top = np.argsort(-sim, axis=1)[:, :3]
    want = sorted({tuple(sorted((names[i], names[j]))) for i in range(len(names)) for j in top[i]})
    assert retrieval_pairs(many, 3) == want
    out = tmp_path / "pairs.txt"
    proc = plloc_cli("pairs", "--features", feature_file, "--retrieval", 1, "--sequential", 1, "-o", out)
    assert "pairs written" in proc.stdout and len(read_pairs(out)) >= 2
