"""Exports of 3D maps: line tracks (h5), .obj / .ply of segments, a top-view PNG.

World coordinates throughout. The .obj has ``v x y z`` vertices and ``l i j`` line
records (CloudCompare, MeshLab and Blender read it); the .ply (ASCII) has the same
vertices and an ``edge`` element, plus optional coloured points as a second file.
Files are written to a temp name and renamed when complete.
"""

from __future__ import annotations

import os
from pathlib import Path

import cv2
import numpy as np

from .lines3d import LineTrack


def _atomic_write_text(path: Path, text: str) -> Path:
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_text(text)
    os.replace(tmp, path)
    return path


def write_obj(path: str | Path, segments: np.ndarray) -> Path:
    segs = np.asarray(segments, np.float64).reshape(-1, 2, 3)
    rows = [f"# plloc 3D line map: {len(segs)} segments (world frame)"]
    rows += [f"v {x:.6f} {y:.6f} {z:.6f}" for x, y, z in segs.reshape(-1, 3)]
    rows += [f"l {2 * i + 1} {2 * i + 2}" for i in range(len(segs))]
    return _atomic_write_text(Path(path), "\n".join(rows) + "\n")


def write_ply_lines(path: str | Path, segments: np.ndarray) -> Path:
    segs = np.asarray(segments, np.float64).reshape(-1, 2, 3)
    head = [
        "ply",
        "format ascii 1.0",
        "comment plloc 3D line map (world frame)",
        f"element vertex {2 * len(segs)}",
        "property float x",
        "property float y",
        "property float z",
        f"element edge {len(segs)}",
        "property int vertex1",
        "property int vertex2",
        "end_header",
    ]
    rows = [f"{x:.6f} {y:.6f} {z:.6f}" for x, y, z in segs.reshape(-1, 3)]
    rows += [f"{2 * i} {2 * i + 1}" for i in range(len(segs))]
    return _atomic_write_text(Path(path), "\n".join(head + rows) + "\n")


def write_ply_points(path: str | Path, points: np.ndarray, colors: np.ndarray | None = None) -> Path:
    """Coloured point cloud, binary little-endian PLY (double x y z, uchar r g b)."""
    pts = np.asarray(points, np.float64).reshape(-1, 3)
    cols = (
        np.full((len(pts), 3), 200, np.uint8)
        if colors is None
        else np.asarray(colors, np.uint8).reshape(-1, 3)
    )
    head = [
        "ply", "format binary_little_endian 1.0", f"element vertex {len(pts)}",
        "property double x", "property double y", "property double z",
        "property uchar red", "property uchar green", "property uchar blue", "end_header",
    ]  # fmt: skip
    rec = np.empty(
        len(pts), dtype=[("x", "<f8"), ("y", "<f8"), ("z", "<f8"), ("r", "u1"), ("g", "u1"), ("b", "u1")]
    )
    rec["x"], rec["y"], rec["z"] = pts.T
    rec["r"], rec["g"], rec["b"] = cols.T
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(path.name + ".tmp")
    with open(tmp, "wb") as f:
        f.write(("\n".join(head) + "\n").encode("ascii"))
        f.write(rec.tobytes())
    os.replace(tmp, path)
    return path


def write_tracks(path: str | Path, tracks: list[LineTrack], image_names: list[str]) -> Path:
    """h5: ``segments`` (T x 2 x 3), ``track_offsets`` (T+1), ``supports`` (S x 2 int32:
    image index, 2D line index), ``image_names`` (the index's names)."""
    import h5py

    path = Path(path)
    tmp = path.with_name(path.name + ".tmp")
    segs = np.array([t.segment for t in tracks], np.float64).reshape(-1, 2, 3)
    sup = [np.asarray(t.supports, np.int32).reshape(-1, 2) for t in tracks]
    offsets = np.cumsum([0] + [len(s) for s in sup])
    with h5py.File(tmp, "w") as h5:
        h5["segments"] = segs
        h5["track_offsets"] = offsets
        h5["supports"] = np.concatenate(sup) if sup else np.zeros((0, 2), np.int32)
        h5["image_names"] = np.array(image_names, dtype=h5py.string_dtype())
        h5.attrs["frame"] = "world"
    os.replace(tmp, path)
    return path


def read_tracks(path: str | Path) -> tuple[list[LineTrack], list[str]]:
    import h5py

    with h5py.File(path, "r") as h5:
        segs, off, sup = h5["segments"][()], h5["track_offsets"][()], h5["supports"][()]
        names = [n.decode() if isinstance(n, bytes) else n for n in h5["image_names"][()]]
    tracks = [
        LineTrack(segs[i], [tuple(map(int, s)) for s in sup[off[i] : off[i + 1]]]) for i in range(len(segs))
    ]
    return tracks, names


def top_view_png(
    path: str | Path,
    points: np.ndarray,
    segments: np.ndarray,
    centers: np.ndarray | None = None,
    up: np.ndarray | None = None,
    size: int = 1000,
) -> Path:
    """Orthographic view from above: along ``up`` (e.g. the cameras' mean up direction)
    when given, else along the scene's least-spread axis (PCA); points grey, lines
    green, cameras red."""
    pts = np.asarray(points, np.float64).reshape(-1, 3)
    segs = np.asarray(segments, np.float64).reshape(-1, 2, 3)
    allp = np.concatenate([pts, segs.reshape(-1, 3)] + ([np.asarray(centers)] if centers is not None else []))
    if len(allp) == 0:
        raise ValueError("Nothing to draw: no points, lines or cameras.")
    mu = np.median(allp, 0)
    if up is not None:
        u = np.asarray(up, np.float64) / np.linalg.norm(up)
        a = np.linalg.svd((allp - mu) - np.outer((allp - mu) @ u, u), full_matrices=False)[2][0]
        basis = np.stack([a, np.cross(u, a)])
    else:
        basis = np.linalg.svd(allp - mu, full_matrices=False)[2][:2]
    proj = lambda x: (np.asarray(x).reshape(-1, 3) - mu) @ basis.T  # noqa: E731
    q = proj(allp)
    lo, hi = np.percentile(q, 2, axis=0), np.percentile(q, 98, axis=0)
    if centers is not None:
        qc = proj(centers)
        lo, hi = np.minimum(lo, qc.min(0)), np.maximum(hi, qc.max(0))
    scale = (size - 40) / max(float((hi - lo).max()), 1e-9)
    to_px = lambda x: ((proj(x) - lo) * scale + 20).astype(np.int32)  # noqa: E731
    canvas = np.full((size, size, 3), 255, np.uint8)
    for p in to_px(pts):
        cv2.circle(canvas, tuple(int(v) for v in p), 1, (150, 150, 150), -1)
    for a, b in to_px(segs.reshape(-1, 3)).reshape(-1, 2, 2):
        cv2.line(canvas, tuple(int(v) for v in a), tuple(int(v) for v in b), (40, 160, 40), 1, cv2.LINE_AA)
    if centers is not None:
        for p in to_px(centers):
            cv2.circle(canvas, tuple(int(v) for v in p), 4, (40, 40, 220), -1)
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(path.name + ".tmp.png")
    cv2.imwrite(str(tmp), canvas)
    os.replace(tmp, path)
    return path
