from pathlib import Path

import numpy as np
import pytest
import torch

SHARED = Path(__file__).resolve().parents[1].parent / "shared" / "data"


def shared_path(*parts: str) -> Path:
    path = SHARED.joinpath(*parts)
    if not path.exists():
        pytest.skip(f"shared data not available: {path}")
    return path


@pytest.fixture(autouse=True)
def _seed():
    torch.manual_seed(0)
    np.random.seed(0)  # noqa: NPY002 - seeds any legacy global-RNG use


@pytest.fixture(autouse=True)
def _feature_cache(tmp_path_factory, monkeypatch):
    """Each test gets its own, empty feature cache (plloc.cache), never the user's."""
    monkeypatch.setenv("PLLOC_FEATURE_CACHE", str(tmp_path_factory.mktemp("feature_cache")))


@pytest.fixture(scope="session")
def random_checkpoint(tmp_path_factory) -> Path:
    """A plloc checkpoint of a randomly initialised UPAL (with DF head)."""
    from plloc.models.upal import UPAL

    torch.manual_seed(0)
    net = UPAL()
    path = tmp_path_factory.mktemp("ckpt") / "random_upal.pt"
    torch.save({"plloc_checkpoint": 1, "model": net.state_dict(), "config": {}}, path)
    return path


def seg_distance(a: np.ndarray, b: np.ndarray) -> float:
    """Mean distance of segment a's two endpoints to segment b."""
    d = b[1] - b[0]
    t = np.clip(((a - b[0]) @ d) / max(float(d @ d), 1e-9), 0, 1)
    return float(np.linalg.norm(a - (b[0] + t[:, None] * d), axis=1).mean())


def recall(ref: np.ndarray, cand: np.ndarray, min_length: float = 15.0, tol: float = 1.5) -> float:
    """Share of reference segments longer than min_length with a candidate within tol px.

    A pair agrees when one segment lies along the other: the mean distance of either's
    endpoints to the other segment is <= tol (so fragments of a longer segment count).
    """
    ref = [r for r in ref if np.linalg.norm(r[1] - r[0]) > min_length]
    if not ref:
        return 1.0
    hits = 0
    for r in ref:
        near = cand[np.linalg.norm(cand.mean(1) - r.mean(0), axis=1) < np.linalg.norm(r[1] - r[0]) + 50]
        hits += any(min(seg_distance(r, c), seg_distance(c, r)) <= tol for c in near)
    return hits / len(ref)
