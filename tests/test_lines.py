import cv2
import numpy as np
import pytest
import torch

from plloc import detect_lines
from plloc.image import read_image
from plloc.lines import distance_field_from_segments

from .conftest import recall, shared_path


def _step_image(edge_col: int = 100) -> np.ndarray:
    img = np.full((200, 240), 40, np.uint8)
    img[:, edge_col:] = 200
    return img


def test_classical_pixel_convention():
    """A step edge between pixel columns 99 and 100 lies at x = 100 in COLMAP pixels."""
    lines, scores = detect_lines(_step_image())
    assert len(lines) >= 1
    best = lines[np.argmax(scores)]
    assert np.abs(best[:, 0] - 100.0).max() < 0.3
    assert abs(best[0, 1] - best[1, 1]) > 150  # spans most of the image height


def test_df_mode_pixel_convention():
    img = _step_image()
    xs = np.arange(240) + 0.5  # pixel centres, COLMAP
    df = np.minimum(np.abs(xs - 100.0), 5.0)[None].repeat(200, 0).astype(np.float32)
    lines, _ = detect_lines(img, df)
    assert len(lines) >= 1
    assert np.abs(lines[0][:, 0] - 100.0).max() < 0.3


def _opencv(img: np.ndarray) -> np.ndarray:
    return cv2.createLineSegmentDetector().detect(img)[0].reshape(-1, 2, 2)


@pytest.mark.slow
@pytest.mark.parametrize("name", ["boat/img1.png", "graf/img1.png"])
def test_classical_agrees_with_opencv(name):
    img = cv2.imread(str(shared_path("homography", name)), cv2.IMREAD_GRAYSCALE)
    ref = _opencv(img)
    ours = detect_lines(img)[0] - 0.5  # OpenCV reports integer-centre pixels
    assert recall(ref, ours) >= 0.90
    assert recall(ours, ref) >= 0.90


@pytest.mark.parametrize("name", ["boat/img1.png", "graf/img1.png"])
def test_df_mode_recovers_segments(name):
    img = cv2.imread(str(shared_path("homography", name)), cv2.IMREAD_GRAYSCALE)
    ref = _opencv(img)
    df = distance_field_from_segments(img.shape, ref)
    ours = detect_lines(img, torch.from_numpy(df))[0] - 0.5
    assert recall(ref, ours) >= 0.85


def test_adv_refinement_validates_with_nfa():
    rng = np.random.default_rng(0)
    noise = rng.integers(0, 255, (200, 200)).astype(np.uint8)
    n_std, n_adv = len(detect_lines(noise)[0]), len(detect_lines(noise, refine="adv")[0])
    assert n_adv < n_std  # the NFA test rejects segments found in pure noise
    assert n_adv <= 2
    assert len(detect_lines(_step_image(), refine="adv")[0]) >= 1


def test_line_edge_cases(tmp_path):
    assert len(detect_lines(np.zeros((100, 100), np.uint8))[0]) == 0
    assert detect_lines(np.zeros((1, 1), np.uint8))[0].shape == (0, 2, 2)
    assert detect_lines(np.zeros((20, 20), np.uint8), np.zeros((20, 20), np.float32))[0].shape == (0, 2, 2)
    img = _step_image()
    df = np.full(img.shape, np.nan, np.float32)
    df[:, 95:105] = np.inf
    assert len(detect_lines(img, df)[0]) == 0  # NaN/inf distances read as "far from lines"
    deep = img.astype(np.uint16) * 257
    rgba = np.dstack([img] * 3 + [np.full_like(img, 255)])
    for variant in (deep, rgba):
        assert np.allclose(detect_lines(variant)[0], detect_lines(img)[0], atol=1e-3)
    huge = cv2.resize(img, (480, 400), interpolation=cv2.INTER_NEAREST)
    with pytest.warns(UserWarning, match="resized"):
        lines, _ = detect_lines(huge, max_side=240)
    assert np.abs(lines[0][:, 0] - 200.0).max() < 1.0  # mapped back to the full-size image
    with pytest.raises(ValueError, match="distance_field has shape"):
        detect_lines(img, np.zeros((10, 10), np.float32))
    with pytest.raises(ValueError, match="Unknown line option"):
        detect_lines(img, refin="adv")
    bad = tmp_path / "bad.png"
    bad.write_bytes(b"not a png")
    with pytest.raises(ValueError, match="Cannot decode image"):
        read_image(bad)
    with pytest.raises(FileNotFoundError):
        read_image(tmp_path / "missing.png")


def test_fused_cpu_df_field_matches_tensor_ops():
    """The CPU path (one numba pass) computes the same field and seeds as the tensor ops."""
    import torch

    from plloc.lines.detect import LineConfig, df_level_lines, df_level_lines_cpu
    from plloc.sample import sample_image

    grey = cv2.cvtColor(sample_image(200, 150, seed=3), cv2.COLOR_RGB2GRAY).astype(np.float32)
    rng = np.random.default_rng(0)
    df = rng.uniform(0, 6, grey.shape).astype(np.float32)  # distinct values: no ties in the order
    df[3, 4] = np.nan
    conf = LineConfig()
    ref = [t.numpy() for t in df_level_lines(torch.from_numpy(grey), torch.from_numpy(df), conf)]
    got = df_level_lines_cpu(grey, df, conf)
    for a, b in zip(ref[:3], got[:3], strict=True):
        assert a.shape == b.shape and np.abs(a - b).max() < 1e-4
    assert len(ref[3]) == len(got[3])
    # same seeds; the order agrees up to the 4096 DF bins of the counting sort
    assert set(map(tuple, ref[3])) == set(map(tuple, got[3]))
    dc = ref[0]  # modgrad = r - DF: non-increasing along the visiting order
    vals = dc[got[3][:, 1], got[3][:, 0]]
    assert np.all(np.diff(vals) <= 5.0 / 4096 * 2 + 1e-6)
