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


def write_tracks(path: str | Path, tracks: list[LineTrack], image_names: list[str], identity: dict) -> Path:
    """lines.h5: ``segments`` (T x 2 x 3, world), ``track_offsets`` (T+1), ``supports``
    (S x 2 int32: image index, 2D line index), ``image_names`` (the index's names); the
    root attribute ``identity`` records what the lines were lifted from."""
    from ..io import write_arrays

    segs = np.array([t.segment for t in tracks], np.float64).reshape(-1, 2, 3)
    sup = [np.asarray(t.supports, np.int32).reshape(-1, 2) for t in tracks]
    offsets = np.cumsum([0] + [len(s) for s in sup])
    arrays = {
        "segments": segs,
        "track_offsets": offsets,
        "supports": np.concatenate(sup) if sup else np.zeros((0, 2), np.int32),
        "image_names": np.array(image_names, dtype=object),
    }
    return write_arrays(path, arrays, identity, frame="world")


def read_tracks(path: str | Path) -> tuple[list[LineTrack], list[str], dict | None]:
    """(tracks, image names, identity) of a lines.h5, validated."""
    from ..io import read_arrays_file

    data, identity, _ = read_arrays_file(path)
    need = ("segments", "track_offsets", "supports", "image_names")
    if any(k not in data for k in need):
        raise ValueError(f"{path} is not a plloc lines file (needs {need}).")
    segs, off, sup, names = (data[k] for k in need)
    names = [str(n) for n in names]
    ok = (
        segs.ndim == 3
        and segs.shape[1:] == (2, 3)
        and len(off) == len(segs) + 1
        and (len(off) == 0 or (off[0] == 0 and off[-1] == len(sup) and (np.diff(off) >= 0).all()))
        and (len(sup) == 0 or (sup.min() >= 0 and sup[:, 0].max() < len(names)))
        and np.isfinite(segs).all()
    )
    if not ok:
        raise ValueError(f"{path} is corrupt (inconsistent segments, offsets or supports); rebuild the map.")
    tracks = [
        LineTrack(segs[i], [tuple(map(int, s)) for s in sup[off[i] : off[i + 1]]]) for i in range(len(segs))
    ]
    return tracks, names, identity


def lines_in_view_png(
    path: str | Path,
    image: np.ndarray,
    view,
    tracks,
    view_index: int,
    name: str = "",
    points2d: np.ndarray | None = None,
    depths: np.ndarray | None = None,
) -> tuple[Path, dict]:
    """The 3D lines projected into one image (``image``: undistorted to ``view``'s pinhole
    camera, RGB), each coloured by its class (``plloc.mapping.judge``): lifted from this image,
    along its 2D lines (match missed), likely occluded, or unsupported; the image's own 2D
    segments faint beneath. The legend gives each class's meaning and count. Returns the
    path and the counts."""
    from ..viz import SHIFT, _bgr, _pt, save_png
    from .judge import CLASSES, COLOURS, LEGEND, MIN_VISIBLE, judge_view

    h, w = image.shape[:2]
    cls, proj = judge_view(view, view_index, tracks, w, h, points2d, depths)
    canvas = (_bgr(image) * 0.45).astype(np.uint8)
    for seg in np.asarray(view.lines, np.float64).reshape(-1, 2, 2):  # the image's 2D lines
        cv2.line(canvas, _pt(seg[0]), _pt(seg[1]), (150, 150, 150), 1, cv2.LINE_AA, SHIFT)
    order = np.argsort(-cls, kind="stable")  # supported lines drawn last, on top
    for k in order:
        if cls[k] < 0:
            continue
        q = proj[k]
        colour = COLOURS[CLASSES[cls[k]]]
        cv2.line(canvas, _pt(q[0]), _pt(q[1]), colour, 2, cv2.LINE_AA, SHIFT)
    counts = {c: int((cls == i).sum()) for i, c in enumerate(CLASSES)}
    seen = sum(counts.values())
    text = [
        name,
        f"{seen} of {len(tracks)} 3D lines project here (>= {MIN_VISIBLE:g} px inside the image); "
        "grey: this image's 2D lines",
    ]
    for c in CLASSES:
        share = f"{100 * counts[c] / seen:.0f} %" if seen else "-"
        text.append(f"{counts[c]:>5} ({share})  {LEGEND[c]}")
    # the legend on a panel below the image (it fits small images too and hides no line)
    text = [t for t in text if t]
    z = max(1.0, w / 1280)  # text grows with large images, to stay readable when shrunk
    font, scale, thick, step = cv2.FONT_HERSHEY_SIMPLEX, 0.5 * z, max(1, round(z)), round(22 * z)
    width = max(cv2.getTextSize(t, font, scale, thick)[0][0] for t in text) + round(40 * z)
    panel = np.full((step * len(text) + round(12 * z), max(w, width), 3), 30, np.uint8)
    for i, t in enumerate(text):
        y = step * (i + 1)
        cv2.putText(panel, t, (round(30 * z), y), font, scale, (235, 235, 235), thick, cv2.LINE_AA)
        k = i - (len(text) - len(CLASSES))
        if k >= 0:  # the colour key of each class's line
            x0, x1 = round(8 * z), round(20 * z)
            cv2.rectangle(panel, (x0, y - round(11 * z)), (x1, y + 1), COLOURS[CLASSES[k]], -1)
    full = np.zeros((h + len(panel), max(w, width), 3), np.uint8)
    full[:h, :w] = canvas
    full[h:] = panel
    return save_png(path, full), {"seen": seen, **counts}


def line_histogram(tracks, top: int = 10) -> str:
    """Views per track as 'views: tracks' pairs, e.g. '4: 120, 5: 80, 10+: 3'."""
    if not tracks:
        return "-"
    nv = np.array([t.num_views for t in tracks])
    parts = []
    for v in range(int(nv.min()), min(int(nv.max()), top - 1) + 1):
        parts.append(f"{v}: {int((nv == v).sum())}")
    if nv.max() >= top:
        parts.append(f"{top}+: {int((nv >= top).sum())}")
    return ", ".join(parts)


def export_map(
    rec,
    tracks,
    views,
    names,
    output: Path,
    lines_identity: dict | None,
    image_dir: Path | None = None,
    units: str = "reference units",
) -> dict:
    """lines.h5, lines.obj, lines.ply, lines_in_view.png and line_report.json (when lines
    were lifted), points.ply and top_view.png in ``output``. ``units``: the map's length
    unit in the top view's scale bar (e.g. "m"; "model units: scale unknown" for SfM)."""
    import json

    segs = np.array([t.segment for t in tracks]).reshape(-1, 2, 3)
    pts = np.array([p.xyz for p in rec.points3D.values()]).reshape(-1, 3)
    cols = np.array([p.color for p in rec.points3D.values()]).reshape(-1, 3)
    cams = [np.asarray(im.cam_from_world().matrix()) for im in rec.images.values() if im.has_pose]
    out = {}
    if lines_identity is not None:
        from .judge import judge_map, undistort_image, view_observations

        out["lines_h5"] = write_tracks(output / "lines.h5", tracks, names, lines_identity)
        out["lines_obj"] = write_obj(output / "lines.obj", segs)
        out["lines_ply"] = write_ply_lines(output / "lines.ply", segs)
        report = {"line_tracks": len(tracks), "views_per_track": line_histogram(tracks)}
        if tracks:
            report["judged"] = judge_map(rec, tracks, views, names)
        if image_dir is not None and views:  # (a map without 3D lines shows its 2D lines)
            from ..image import read_image

            counts = np.bincount(
                np.array([i for t in tracks for i in {s[0] for s in t.supports}], np.int64),
                minlength=len(views),
            )
            k = int(np.argmax(counts))
            im = {i.name: i for i in rec.images.values()}[names[k]]
            cam = rec.cameras[im.camera_id]
            img = read_image(Path(image_dir) / names[k])
            if img.ndim == 2:
                img = np.repeat(img[..., None], 3, axis=2)
            xy, z = view_observations(rec, im, cam)
            out["lines_in_view"], report["lines_in_view"] = lines_in_view_png(
                output / "lines_in_view.png", undistort_image(cam, img), views[k], tracks, k, names[k], xy, z
            )
            report["lines_in_view"]["image"] = names[k]
        out["line_report"] = _atomic_write_text(
            output / "line_report.json", json.dumps(report, indent=1, sort_keys=True) + "\n"
        )
    out["points_ply"] = write_ply_points(output / "points.ply", pts, cols)
    out["top_view"] = top_view_png(output / "top_view.png", pts, segs, cams, units=units)
    return out


def _nice_length(x: float) -> float:
    """The largest 1, 2 or 5 x 10^k not above x."""
    k = np.floor(np.log10(max(x, 1e-12)))
    for m in (5, 2, 1):
        if m * 10**k <= x:
            return float(m * 10**k)
    return float(10**k)


def top_view_png(
    path: str | Path,
    points: np.ndarray,
    segments: np.ndarray,
    cameras: list[np.ndarray] | None = None,
    size: int = 1000,
    units: str = "m",
) -> Path:
    """Orthographic view from above (along the cameras' mean up direction, else the
    scene's least-spread axis), framed on the 2nd-98th percentile of the map so stray
    points do not shrink it: points grey, 3D lines green, cameras red frusta, with a
    legend (counts) and a scale bar in ``units`` ("m" is drawn as "1 m"; another unit,
    e.g. "model units: scale unknown" for a model of unknown scale, as "1 (model units: ...)").

    cameras: 3 x 4 cam_from_world matrices.
    """
    pts = np.asarray(points, np.float64).reshape(-1, 3)
    segs = np.asarray(segments, np.float64).reshape(-1, 2, 3)
    pts, segs = pts[np.isfinite(pts).all(1)], segs[np.isfinite(segs).all(axis=(1, 2))]
    cams = [np.asarray(c, np.float64) for c in (cameras or [])]
    centers = np.array([-c[:, :3].T @ c[:, 3] for c in cams]).reshape(-1, 3)
    mapp = np.concatenate([pts, segs.reshape(-1, 3)])
    allp = mapp if len(mapp) else centers
    if len(allp) == 0:
        raise ValueError("Nothing to draw: no points, lines or cameras.")
    mu = np.median(allp, 0)
    if cams:
        u = -np.mean([c[1, :3] for c in cams], axis=0)  # image y points down
        u /= max(np.linalg.norm(u), 1e-12)
        flat = (allp - mu) - np.outer((allp - mu) @ u, u)
        a = np.linalg.svd(flat, full_matrices=False)[2][0] if len(flat) > 1 else np.cross(u, [1.0, 0, 0])
        a /= max(np.linalg.norm(a), 1e-12)
        basis = np.stack([a, np.cross(u, a)])
    else:
        basis = np.linalg.svd(allp - mu, full_matrices=False)[2][:2]

    def proj(x):
        return (np.asarray(x, np.float64).reshape(-1, 3) - mu) @ basis.T

    q = proj(allp)
    lo, hi = np.percentile(q, 2, axis=0), np.percentile(q, 98, axis=0)
    if len(centers):  # cameras near the map are framed too; far ones are left off the picture
        qc = proj(centers)
        span = max(float((hi - lo).max()), 1e-9)
        near = (qc >= lo - span).all(1) & (qc <= hi + span).all(1)
        if near.any():
            lo, hi = np.minimum(lo, qc[near].min(0)), np.maximum(hi, qc[near].max(0))
    span = max(float((hi - lo).max()), 1e-9)
    margin = 60
    scale = (size - 2 * margin) / span
    offset = (size - (hi - lo) * scale) / 2

    def to_px(x):
        p = (proj(x) - lo) * scale + offset
        return np.round(np.c_[p[:, 0], size - p[:, 1]] * 16)  # y up, 4-bit subpixel (float: NaN-safe)

    canvas = np.full((size, size, 3), 255, np.uint8)
    grey, green, red = (150, 150, 150), (40, 150, 40), (40, 40, 220)
    # far outliers (outside the framed percentiles) would overflow OpenCV's int32 coordinates:
    # points off the canvas are not drawn, lines and cameras only within a few canvas sizes
    lim = 4 * size * 16

    def drawable(q: np.ndarray) -> np.ndarray:  # ... x k x 2 -> which rows are within lim
        return (np.abs(q) < lim).all(axis=(-1, -2))  # False for NaN

    q = to_px(pts)
    for p in q[((q >= 0) & (q < size * 16)).all(1)]:
        cv2.circle(canvas, (int(p[0]), int(p[1])), 16, grey, -1, cv2.LINE_AA, 4)
    q = to_px(segs.reshape(-1, 3)).reshape(-1, 2, 2)
    for a_, b_ in q[drawable(q)]:
        cv2.line(canvas, tuple(map(int, a_)), tuple(map(int, b_)), green, 1, cv2.LINE_AA, 4)
    flen = 0.04 * span
    for c, ctr in zip(cams, centers, strict=True):
        d, r = c[2, :3], c[0, :3]
        corners = [ctr + flen * (d + s * 0.6 * r) for s in (-1, 1)]
        q = to_px(np.stack([ctr, *corners]))
        if not drawable(q[None])[0]:
            continue
        pc, p0, p1 = (tuple(map(int, v)) for v in q)
        for x0, x1 in ((pc, p0), (pc, p1), (p0, p1)):
            cv2.line(canvas, x0, x1, red, 1, cv2.LINE_AA, 4)
    font = cv2.FONT_HERSHEY_SIMPLEX
    legend = [
        (grey, f"3D points ({len(pts)})"),
        (green, f"3D lines ({len(segs)})"),
        (red, f"cameras ({len(cams)})"),
    ]
    for k, (col, text) in enumerate(legend):
        y = 24 + 22 * k
        cv2.rectangle(canvas, (14, y - 10), (30, y + 2), col, -1)
        cv2.putText(canvas, text, (38, y + 2), font, 0.5, (30, 30, 30), 1, cv2.LINE_AA)
    bar = _nice_length(0.25 * span)
    x0, y0 = 20, size - 24
    x1 = x0 + int(round(bar * scale))
    cv2.line(canvas, (x0, y0), (x1, y0), (30, 30, 30), 2)
    for x in (x0, x1):
        cv2.line(canvas, (x, y0 - 5), (x, y0 + 5), (30, 30, 30), 2)
    label = f"{bar:g} {units}" if units in ("m", "cm", "mm", "km") else f"{bar:g} ({units})"
    cv2.putText(canvas, label, (x0, y0 - 10), font, 0.5, (30, 30, 30), 1, cv2.LINE_AA)
    cv2.putText(canvas, "top view", (size - 100, 24), font, 0.5, (30, 30, 30), 1, cv2.LINE_AA)
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(path.name + ".tmp.png")
    if not cv2.imwrite(str(tmp), canvas):
        raise ValueError(f"Cannot write {path}: use a .png path in a writable folder.")
    os.replace(tmp, path)
    return path
