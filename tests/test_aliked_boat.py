"""Architecture check with real weights: ALIKED-n16 through plloc's loader on boat 1->2."""

import cv2
import numpy as np
import pytest
import torch

import plloc
from plloc.extractor import cpu_supports_bf16

from .conftest import shared_path


def mutual_nn(d0: np.ndarray, d1: np.ndarray) -> np.ndarray:
    sim = torch.from_numpy(d0) @ torch.from_numpy(d1).T
    nn01, nn10 = sim.argmax(1), sim.argmax(0)
    i0 = torch.arange(len(d0))
    keep = nn10[nn01] == i0
    return torch.stack([i0[keep], nn01[keep]], 1).numpy()


def mma(f0, f1, H: np.ndarray, th: float = 3.0) -> float:
    m = mutual_nn(f0.descriptors, f1.descriptors)
    p0 = f0.keypoints[m[:, 0]] - 0.5  # Oxford homographies use integer pixel centres
    p1 = f1.keypoints[m[:, 1]] - 0.5
    ph = np.c_[p0, np.ones(len(p0))] @ H.T
    err = np.linalg.norm(ph[:, :2] / ph[:, 2:] - p1, axis=1)
    return float((err < th).mean())


@pytest.fixture(scope="module")
def boat():
    root = shared_path("homography", "boat")
    ims = [cv2.cvtColor(cv2.imread(str(root / f"img{i}.png")), cv2.COLOR_BGR2RGB) for i in (1, 2)]
    return ims, np.loadtxt(root / "H1to2p")


@pytest.mark.slow
def test_aliked_n16_boat_mma(boat):
    (i0, i1), H = boat
    model = plloc.load_model(shared_path("teachers", "aliked-n16.pth"), device="cpu", precision="fp32")
    f0, f1 = model.extract(i0), model.extract(i1)
    assert len(f0) == 2048
    assert mma(f0, f1, H) >= 0.80


@pytest.mark.skipif(not cpu_supports_bf16(), reason="CPU without bf16")
def test_bf16_matches_fp32(boat):
    (i0, i1), H = boat
    w = shared_path("teachers", "aliked-n16.pth")
    f32 = plloc.load_model(w, device="cpu", precision="fp32", max_keypoints=1024)
    b16 = plloc.load_model(w, device="cpu", precision="bf16", max_keypoints=1024)
    a, b = f32.extract(i0), b16.extract(i0)
    # same keypoints up to sub-pixel shifts: >= 90% of bf16 keypoints within 1 px of fp32 ones
    d = np.linalg.norm(a.keypoints[None] - b.keypoints[:, None], axis=-1)
    near = d.min(1) < 1.0
    assert near.mean() >= 0.9
    # descriptors of corresponding keypoints agree
    j = d.argmin(1)[near]
    cos = (a.descriptors[j] * b.descriptors[near]).sum(1)
    assert np.median(cos) >= 0.99
    # and matching quality is preserved
    assert mma(b, b16.extract(i1), H) >= mma(a, f32.extract(i1), H) - 0.03
