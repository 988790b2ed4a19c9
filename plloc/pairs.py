"""Image pairs to match: exhaustive, from a list file, or from known poses.

A pair list file has one pair per line, ``name0 name1`` (whitespace separated; names
are the image paths relative to the image folder, as stored in features.h5); blank
lines and lines starting with ``#`` are ignored.
"""

from __future__ import annotations

from itertools import combinations
from pathlib import Path

import numpy as np


def exhaustive_pairs(names: list[str]) -> list[tuple[str, str]]:
    """Every unordered pair of distinct names, in sorted order."""
    return list(combinations(sorted(names), 2))


def read_pairs(path: str | Path) -> list[tuple[str, str]]:
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"Pairs file not found: {path}.")
    pairs = []
    from .io import read_text

    for k, line in enumerate(read_text(path, "pairs file").splitlines(), 1):
        line = line.strip()
        if not line or line.startswith("#"):
            continue
        parts = line.split()
        if len(parts) != 2:
            raise ValueError(f"{path}:{k}: expected 'name0 name1', got {line!r}.")
        pairs.append((parts[0], parts[1]))
    return pairs


def write_pairs(path: str | Path, pairs: list[tuple[str, str]]) -> None:
    for a, b in pairs:
        if any(c.isspace() for c in a + b):
            raise ValueError(f"Image names with whitespace cannot go in a pairs file: {a!r}, {b!r}.")
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(path.name + ".tmp")  # a killed run leaves no half-written pairs file
    tmp.write_text("".join(f"{a} {b}\n" for a, b in pairs))
    tmp.replace(path)


_BLOCK = 1024  # rows of the pairing matrices at a time: memory linear in the images (N x N: 3.2 GB at 20k)


def pose_pairs(
    cam_from_world: dict[str, np.ndarray],
    num_neighbors: int = 10,
    max_angle: float = 60.0,
    min_baseline: float = 0.0,
) -> list[tuple[str, str]]:
    """Pairs from known poses: each image with its ``num_neighbors`` nearest cameras
    (by camera-centre distance) whose viewing directions differ by at most ``max_angle``
    degrees and whose centres are at least ``min_baseline`` apart.

    Args:
        cam_from_world: name -> 3x4 (or 4x4) [R | t] with x_cam = R X + t.

    Returns:
        unordered pairs (each once, names in sorted order).
    """
    from .config import check_range

    check_range(num_neighbors, "num_neighbors", 1)
    check_range(min_baseline, "min_baseline", 0.0)
    if not 0 < max_angle <= 180:  # NaN too
        raise ValueError(f"max_angle must be > 0 and <= 180 (degrees), got {max_angle!r}.")
    names = sorted(cam_from_world)
    if len(names) < 2:
        return []
    P = [np.asarray(cam_from_world[n], np.float64) for n in names]
    for n, p in zip(names, P, strict=True):
        if p.shape not in ((3, 4), (4, 4)):
            raise ValueError(f"Pose of {n} must be 3x4 or 4x4 cam_from_world, got {p.shape}.")
    R = np.stack([p[:3, :3] for p in P])
    t = np.stack([p[:3, 3] for p in P])
    centres = -np.einsum("nji,nj->ni", R, t)  # C = -R^T t
    views = R[:, 2, :]  # optical axis (camera z) in world coordinates
    pairs = set()
    for lo in range(0, len(names), _BLOCK):
        rows = np.arange(lo, min(lo + _BLOCK, len(names)))
        dist = np.linalg.norm(centres[rows, None] - centres[None], axis=-1)
        cos = np.clip(views[rows] @ views.T, -1, 1)
        ok = (np.degrees(np.arccos(cos)) <= max_angle) & (dist >= min_baseline)
        ok[np.arange(len(rows)), rows] = False
        for r, i in enumerate(rows):
            cand = np.flatnonzero(ok[r])
            for j in cand[np.argsort(dist[r, cand])][:num_neighbors]:
                pairs.add(tuple(sorted((names[i], names[j]))))
    return sorted(pairs)


def sequential_pairs(names: list[str], k: int) -> list[tuple[str, str]]:
    """Each image (in sorted order, e.g. video frames) with the next ``k``."""
    if k < 1:
        raise ValueError(f"sequential needs k >= 1, got {k}.")
    s = sorted(names)
    return sorted({(s[i], s[j]) for i in range(len(s)) for j in range(i + 1, min(i + 1 + k, len(s)))})


def retrieval_pairs(
    descriptors: dict[str, np.ndarray], num: int, vocabulary: int = 64, seed: int = 0
) -> list[tuple[str, str]]:
    """Each image with its ``num`` most similar images by VLAD over plloc's own local
    descriptors (``plloc.retrieval.VLAD``: a vocabulary learnt on these images).

    Args:
        descriptors: image name -> N x D local descriptors.
    """
    from .retrieval import VLAD

    names = sorted(descriptors)
    if num < 1:
        raise ValueError(f"retrieval needs num >= 1, got {num}.")
    if len(names) < 2:
        return []
    vlad = VLAD.fit([descriptors[n] for n in names], k=min(vocabulary, 8 * len(names)), seed=seed)
    g = np.stack([vlad.encode(descriptors[n]) for n in names])
    pairs = set()
    for lo in range(0, len(names), _BLOCK):
        sim = g[lo : lo + _BLOCK] @ g.T
        sim[np.arange(len(sim)), np.arange(lo, lo + len(sim))] = -np.inf
        top = np.argsort(-sim, axis=1)[:, :num]
        pairs |= {tuple(sorted((names[lo + r], names[j]))) for r in range(len(sim)) for j in top[r]}
    return sorted(pairs)
