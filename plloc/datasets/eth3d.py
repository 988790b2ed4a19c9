"""ETH3D high-resolution multi-view training scenes (undistorted DSLR images).

Layout under ``root/<scene>/`` (as the official archives unpack):
* ``images/dslr_images_undistorted/*.JPG`` — the names in ``images.txt`` are relative
  to ``images/``;
* ``dslr_calibration_undistorted/{cameras,images,points3D}.txt`` — COLMAP text model,
  PINHOLE cameras, poses cam_from_world;
* ``dslr_scan_eval/scan_alignment.mlp`` + ``scan*.ply`` — the laser scan in the model's
  frame (``scan_points`` reads and merges them); plloc's synthetic ETH3D-style scenes
  write one ``dslr_scan_eval/scan.ply`` with an identity alignment.

Evaluation (pixel-perfect-sfm protocol): accuracy = share of reconstructed points within
t of the scan, completeness = share of scan points within t of the reconstruction, at
t = 1, 2, 5 cm (``accuracy_completeness``).
"""

from __future__ import annotations

import re
from pathlib import Path

import numpy as np

TRAINING_SCENES = [
    "courtyard", "delivery_area", "electro", "facade", "kicker", "meadow", "office",
    "pipes", "playground", "relief", "relief_2", "terrace", "terrains",
]  # fmt: skip


def scene_paths(root: str | Path, scene: str) -> tuple[Path, Path]:
    """(image folder, COLMAP model folder) of a scene; clear error when absent."""
    base = Path(root) / scene
    images, model = base / "images", base / "dslr_calibration_undistorted"
    if not model.is_dir() or not images.is_dir():
        raise FileNotFoundError(
            f"ETH3D scene '{scene}' not found under {Path(root)} (expected {images} and {model}). "
            f"Download it with: python datasets/download_eth3d.py --root {root} --scenes {scene}"
        )
    return images, model


def read_ply_points(path: str | Path) -> np.ndarray:
    """x, y, z of the vertices of a PLY file (ASCII or binary little-endian, float/double)."""
    path = Path(path)
    with open(path, "rb") as f:
        header = []
        while True:
            line = f.readline()
            if not line:
                raise ValueError(f"{path} is not a PLY file (no end_header).")
            header.append(line.decode("ascii", "replace").strip())
            if header[-1] == "end_header":
                break
        body = f.read()
    if not header or header[0] != "ply":
        raise ValueError(f"{path} is not a PLY file.")
    fmt = next(h.split()[1] for h in header if h.startswith("format"))
    n, props, in_vertex = 0, [], False
    for h in header:
        parts = h.split()
        if parts[:2] == ["element", "vertex"]:
            n, in_vertex = int(parts[2]), True
        elif parts and parts[0] == "element":
            in_vertex = False
        elif in_vertex and parts[0] == "property":
            props.append((parts[-1], parts[1]))
    types = {
        "float": "<f4",
        "float32": "<f4",
        "double": "<f8",
        "float64": "<f8",
        "uchar": "u1",
        "uint8": "u1",
        "char": "i1",
        "int": "<i4",
        "int32": "<i4",
        "uint": "<u4",
        "short": "<i2",
        "ushort": "<u2",
    }
    names = [p for p, _ in props]
    if fmt == "ascii":
        rows = body.decode().split("\n")[:n]
        data = np.array([r.split()[: len(props)] for r in rows], np.float64)
        return data[:, [names.index(c) for c in "xyz"]]
    if fmt != "binary_little_endian":
        raise ValueError(f"{path}: PLY format {fmt} is not supported (ascii or binary_little_endian).")
    dtype = np.dtype([(p, types[t]) for p, t in props])
    v = np.frombuffer(body[: n * dtype.itemsize], dtype=dtype, count=n)
    return np.stack([v["x"], v["y"], v["z"]], 1).astype(np.float64)


def _read_mlp(path: Path) -> list[tuple[str, np.ndarray]]:
    """(ply file name, 4x4 transform) pairs of a MeshLab project file."""
    text = path.read_text()
    out = []
    for m in re.finditer(r'<MLMesh[^>]*filename="([^"]+)"[^>]*>(.*?)</MLMesh>', text, re.S):
        mat = re.search(r"<MLMatrix44>(.*?)</MLMatrix44>", m.group(2), re.S)
        T = np.array(mat.group(1).split(), np.float64).reshape(4, 4) if mat else np.eye(4)
        out.append((m.group(1), T))
    return out


def scan_points(
    root: str | Path, scene: str, max_points: int | None = 2_000_000, seed: int = 0
) -> np.ndarray:
    """The scene's laser scan (N x 3, model frame), merged and optionally subsampled."""
    base = Path(root) / scene / "dslr_scan_eval"
    mlp = base / "scan_alignment.mlp"
    if mlp.is_file():
        parts = []
        for name, T in _read_mlp(mlp):
            p = read_ply_points(base / name)
            parts.append(p @ T[:3, :3].T + T[:3, 3])
        pts = np.concatenate(parts)
    elif (base / "scan.ply").is_file():
        pts = read_ply_points(base / "scan.ply")
    else:
        raise FileNotFoundError(f"No scan in {base} (scan_alignment.mlp + scan*.ply, or scan.ply).")
    if max_points and len(pts) > max_points:
        pts = pts[np.random.default_rng(seed).choice(len(pts), max_points, replace=False)]
    return pts


def accuracy_completeness(
    points: np.ndarray, scan: np.ndarray, thresholds=(0.01, 0.02, 0.05)
) -> dict[str, float]:
    """Accuracy and completeness (%) at each threshold (metres)."""
    from scipy.spatial import cKDTree

    points, scan = np.asarray(points, np.float64), np.asarray(scan, np.float64)
    out = {}
    d_acc = (
        cKDTree(scan).query(points, distance_upper_bound=max(thresholds))[0] if len(points) else np.zeros(0)
    )
    d_comp = (
        cKDTree(points).query(scan, distance_upper_bound=max(thresholds))[0]
        if len(points)
        else np.full(len(scan), np.inf)
    )
    for t in thresholds:
        key = f"{t * 100:g}cm"
        out[f"accuracy@{key}"] = 100.0 * float((d_acc <= t).mean()) if len(points) else 0.0
        out[f"completeness@{key}"] = 100.0 * float((d_comp <= t).mean()) if len(scan) else 0.0
    return out
