"""``plloc view``: a map as one self-contained, interactive HTML file (rotate, zoom, hover).

The page holds the 3D points (their colours), every 3D line of ``lines.h5`` and the cameras
(frusta, hover shows the image name), drawn with plotly.js, which is written into the file
(``pip install "plloc[view]"``; about 5 MB): the page loads nothing from the network and
opens from a local disk, offline. The map's data sit in the page as JSON
(``<script type="application/json" id="plloc-map">``: ``points`` N x 3, ``colors`` N x 3
uint8, ``lines`` T x 2 x 3, ``line_views`` T, ``cameras`` [{name, center, corners}],
``frame`` [lo, hi]: the box shown, 90 % of the map and every camera, when far points lie
outside it (``outside`` of them, said in the title; null: everything is shown)),
readable by other tools too. World frame of the map; lengths in its units (metres for a
metric reference, arbitrary for ``plloc reconstruct``).
"""

from __future__ import annotations

import html
import json
import logging
from pathlib import Path

import numpy as np

logger = logging.getLogger(__name__)

MAX_POINTS = 200_000  # more are subsampled (evenly, with a warning) to keep the page fluid


def _plotly_js() -> str:
    try:
        from plotly.offline import get_plotlyjs
    except ImportError:
        raise ImportError(
            "plloc view needs plotly (its offline JavaScript bundle goes into the page): "
            'pip install "plloc[view]"'
        ) from None
    return get_plotlyjs()


def find_model(map_dir: Path) -> Path:
    """The COLMAP model of a map folder (``MAP/model``), or the folder itself when it is one."""
    for cand in (map_dir / "model", map_dir):
        if any((cand / f).is_file() for f in ("images.bin", "images.txt")):
            return cand
    raise FileNotFoundError(
        f"No COLMAP model in {map_dir}: give a map folder written by `plloc triangulate` or "
        "`plloc reconstruct` (it holds model/ and lines.h5), or a COLMAP model folder."
    )


def map_data(map_dir: str | Path, max_points: int = MAX_POINTS) -> dict:
    """The points, 3D lines and cameras of a map folder, as lists (the page's JSON)."""
    from .runtime import import_pycolmap

    pycolmap = import_pycolmap()
    map_dir = Path(map_dir)
    if not map_dir.is_dir():
        raise FileNotFoundError(f"Map folder not found: {map_dir}.")
    model = find_model(map_dir)
    rec = pycolmap.Reconstruction(str(model))
    pts = np.array([p.xyz for p in rec.points3D.values()], np.float64).reshape(-1, 3)
    cols = np.array([p.color for p in rec.points3D.values()], np.uint8).reshape(-1, 3)
    if len(pts) > max_points:
        logger.warning(
            "%d 3D points: drawing every %d-th (%d)", len(pts), -(-len(pts) // max_points), max_points
        )
        keep = np.linspace(0, len(pts) - 1, max_points).round().astype(int)
        pts, cols = pts[keep], cols[keep]
    segs, views = np.zeros((0, 2, 3)), np.zeros(0, int)
    lines_file = map_dir / "lines.h5"
    if lines_file.is_file():
        from .mapping.export import read_tracks

        tracks, _, _ = read_tracks(lines_file)
        segs = np.array([t.segment for t in tracks], np.float64).reshape(-1, 2, 3)
        views = np.array([t.num_views for t in tracks], int)
    scene = np.concatenate([pts, segs.reshape(-1, 3)]) if len(pts) + len(segs) else None
    centers = [im.projection_center() for im in rec.images.values() if im.has_pose]
    ref = scene if scene is not None and len(scene) > 1 else np.array(centers).reshape(-1, 3)
    span = (
        float(np.percentile(ref, 95, axis=0).max() - np.percentile(ref, 5, axis=0).min()) if len(ref) else 1
    )
    size = 0.05 * span if span > 0 else 0.1
    cams = []
    for im in sorted(rec.images.values(), key=lambda i: i.name):
        if not im.has_pose:
            continue
        cam = rec.cameras[im.camera_id]
        P = np.asarray(im.cam_from_world().matrix())
        R, t = P[:, :3], P[:, 3]
        c = -R.T @ t
        K = cam.calibration_matrix()
        w, h = cam.width, cam.height
        px = np.array([[0, 0, 1], [w, 0, 1], [w, h, 1], [0, h, 1]], np.float64)
        rays = px @ np.linalg.inv(K).T  # z = 1 in the camera frame
        corners = c + size * rays @ R  # world points at depth ``size``
        cams.append({"name": im.name, "center": c.tolist(), "corners": corners.tolist()})

    def r(a):  # 6 significant digits keep the page small and lose nothing visible
        return (
            np.asarray([float(f"{v:.6g}") for v in np.asarray(a, np.float64).ravel()])
            .reshape(np.shape(a))
            .tolist()
        )

    # the initial view frames 90 % of the map and every camera: stray far points (a distant
    # background, a wrong triangulation) would otherwise shrink the map to a dot
    allp = [a for a in (pts, segs.reshape(-1, 3)) if len(a)]
    frame, outside = None, 0
    if allp or centers:
        body = np.concatenate(allp) if allp else np.array(centers).reshape(-1, 3)
        lo, hi = np.percentile(body, 5, axis=0), np.percentile(body, 95, axis=0)
        if centers:
            c = np.array(centers).reshape(-1, 3)
            lo, hi = np.minimum(lo, c.min(0)), np.maximum(hi, c.max(0))
        pad = 0.1 * max(float((hi - lo).max()), 1e-6)
        lo, hi = lo - pad, hi + pad
        outside = int((~((pts >= lo) & (pts <= hi)).all(1)).sum())
        frame = [r(lo), r(hi)] if outside else None  # nothing to leave out: show it all
    return {
        "plloc_view": 1,
        "frame": frame,
        "outside": outside if frame else 0,
        "name": map_dir.resolve().name,
        "points": r(pts),
        "colors": cols.tolist(),
        "lines": r(segs),
        "line_views": views.tolist(),
        "cameras": [{**c, "center": r(c["center"]), "corners": r(c["corners"])} for c in cams],
    }


# The page's own script: builds the plotly traces from the JSON data block.
_SCRIPT = r"""
(function () {
  var d = JSON.parse(document.getElementById("plloc-map").textContent);
  function col(a, k) { return a.map(function (p) { return p[k]; }); }
  var traces = [];
  traces.push({type: "scatter3d", mode: "markers", name: d.points.length + " points",
    x: col(d.points, 0), y: col(d.points, 1), z: col(d.points, 2), hoverinfo: "skip",
    marker: {size: 1.6, color: d.colors.map(function (c) { return "rgb(" + c.join(",") + ")"; })}});
  var lx = [], ly = [], lz = [], lt = [];
  d.lines.forEach(function (s, i) {
    var label = "3D line " + i + ", " + d.line_views[i] + " views";
    lx.push(s[0][0], s[1][0], null); ly.push(s[0][1], s[1][1], null); lz.push(s[0][2], s[1][2], null);
    lt.push(label, label, null);
  });
  traces.push({type: "scatter3d", mode: "lines", name: d.lines.length + " 3D lines",
    x: lx, y: ly, z: lz, text: lt, hoverinfo: "text", line: {color: "rgb(20,170,40)", width: 4}});
  var cx = [], cy = [], cz = [], ct = [];
  d.cameras.forEach(function (c) {
    var o = c.center, k = c.corners;
    var path = [o, k[0], k[1], o, k[2], k[3], o, k[0], k[3], k[2], k[1]];
    path.forEach(function (p) { cx.push(p[0]); cy.push(p[1]); cz.push(p[2]); ct.push(c.name); });
    cx.push(null); cy.push(null); cz.push(null); ct.push(null);
  });
  traces.push({type: "scatter3d", mode: "lines", name: d.cameras.length + " cameras",
    x: cx, y: cy, z: cz, text: ct, hoverinfo: "text", line: {color: "rgb(220,40,40)", width: 2}});
  var scene = {aspectmode: "data", xaxis: {title: {text: "x"}}, yaxis: {title: {text: "y"}},
               zaxis: {title: {text: "z"}}};
  if (d.frame) {  // framed on 90 % of the map and the cameras (far strays are outside)
    var lo = d.frame[0], hi = d.frame[1], ext = [0, 1, 2].map(function (k) { return hi[k] - lo[k]; });
    var m = Math.max.apply(null, ext);
    ["xaxis", "yaxis", "zaxis"].forEach(function (a, k) { scene[a].range = [lo[k], hi[k]]; });
    scene.aspectmode = "manual";
    scene.aspectratio = {x: ext[0] / m, y: ext[1] / m, z: ext[2] / m};
  }
  var title = "plloc map " + d.name;
  if (d.frame) { title += " (framed on the map's core: " + d.outside + " far points are outside the box)"; }
  var layout = {title: {text: title}, margin: {l: 0, r: 0, t: 40, b: 0},
    scene: scene, legend: {x: 0, y: 1}};
  Plotly.newPlot("plloc-plot", traces, layout, {displaylogo: false, responsive: true}).then(function () {
    document.title = "plloc map " + d.name + ": " + d.lines.length + " lines drawn";
    document.body.setAttribute("data-rendered", String(d.lines.length));
  });
})();
"""


def write_html(map_dir: str | Path, output: str | Path, max_points: int = MAX_POINTS) -> Path:
    """Write ``output``: one HTML file with the map's points, every 3D line and the cameras,
    plotly.js inside (no network resource). Returns the path."""
    output = Path(output)
    if output.is_dir():
        raise ValueError(f"The output {output} is a folder; give a file name, e.g. {output / 'map.html'}.")
    if output.suffix.lower() not in (".html", ".htm"):
        raise ValueError(f"Give an .html output path, got {output}.")
    js = _plotly_js()
    data = map_data(map_dir, max_points)
    # "</" cannot end the JSON's script element early once escaped
    payload = json.dumps(data, separators=(",", ":")).replace("</", "<\\/")
    page = "\n".join(
        [
            "<!DOCTYPE html>",
            '<html lang="en"><head><meta charset="utf-8">',
            f"<title>plloc map {html.escape(data['name'])}</title>",
            "<style>html,body{margin:0;height:100%;font-family:sans-serif}"
            "#plloc-plot{width:100%;height:100%}</style>",
            "</head><body>",
            '<div id="plloc-plot"></div>',
            f'<script type="application/json" id="plloc-map">{payload}</script>',
            f"<script>{js}</script>",
            f"<script>{_SCRIPT}</script>",
            "</body></html>",
        ]
    )
    output.parent.mkdir(parents=True, exist_ok=True)
    tmp = output.with_name(output.name + ".tmp")
    tmp.write_text(page, encoding="utf-8")
    tmp.replace(output)
    logger.info(
        "%s: %d points, %d 3D lines, %d cameras",
        output,
        len(data["points"]),
        len(data["lines"]),
        len(data["cameras"]),
    )
    return output
