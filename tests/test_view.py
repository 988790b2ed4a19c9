"""plloc view: one self-contained HTML file holding every 3D line, checked without and with a
real (headless) browser."""

import json
import shutil
import subprocess
from html.parser import HTMLParser
from pathlib import Path

import numpy as np
import pytest

pytest.importorskip("plotly", reason='plloc view needs the optional extra: pip install "plloc[view]"')


def _small_map(root: Path, n_lines: int = 37) -> tuple[Path, np.ndarray]:
    """A map folder: a COLMAP model (3 cameras, 50 coloured points) and lines.h5."""
    from plloc.datasets.sevenscenes import reference_model
    from plloc.mapping.export import write_tracks
    from plloc.mapping.lines3d import LineTrack
    from plloc.synthetic import look_at

    rng = np.random.default_rng(0)
    poses = {}
    for k in range(3):
        R, t = look_at(np.array([k * 0.5, -3.0, 1.0]), np.array([0.0, 0.0, 0.5]))
        poses[f"img_{k}.png"] = np.c_[R, t]
    cam = {"model": "PINHOLE", "width": 320, "height": 240, "params": [300.0, 300.0, 160.0, 120.0]}
    rec = reference_model(poses, cam, root / "model")
    import pycolmap

    for p in rng.uniform(-1, 1, (50, 3)):
        rec.add_point3D(p, pycolmap.Track(), rng.integers(0, 255, 3).astype(np.uint8))
    rec.write(str(root / "model"))
    segs = rng.uniform(-1, 1, (n_lines, 2, 3))
    tracks = [LineTrack(s, [(0, i), (1, i), (2, i), (1 + (i % 2), i + 1)]) for i, s in enumerate(segs)]
    write_tracks(root / "lines.h5", tracks, sorted(poses), {"stage": "lines"})
    return root, segs


class _Refs(HTMLParser):
    """Every src / href attribute, and the data block."""

    def __init__(self):
        super().__init__()
        self.refs, self.data, self._in_data = [], None, False

    def handle_starttag(self, tag, attrs):
        a = dict(attrs)
        self.refs += [(tag, k, v) for k, v in attrs if k in ("src", "href") and v]
        self._in_data = tag == "script" and a.get("id") == "plloc-map"

    def handle_data(self, data):
        if self._in_data:
            self.data = (self.data or "") + data

    def handle_endtag(self, tag):
        self._in_data = False


def test_view_html_is_self_contained_and_holds_every_line(tmp_path):
    from plloc.cli import main

    map_dir, segs = _small_map(tmp_path / "map")
    out = tmp_path / "map.html"
    assert main(["view", str(map_dir), "-o", str(out)]) == 0
    page = out.read_text(encoding="utf-8")
    parser = _Refs()
    parser.feed(page)
    # nothing to fetch: no src / href at all (plotly.js is inline), no external link or import
    assert parser.refs == [], parser.refs
    assert "<link" not in page and "@import" not in page
    assert "Plotly.newPlot" in page and len(page) > 1_000_000  # the bundle itself is in the file
    data = json.loads(parser.data.replace("<\\/", "</"))
    assert len(data["lines"]) == len(segs) == 37
    np.testing.assert_allclose(np.array(data["lines"]), segs, rtol=1e-5, atol=1e-6)
    assert data["line_views"] == [3] * 37
    assert len(data["points"]) == 50 and len(data["colors"]) == 50
    assert [c["name"] for c in data["cameras"]] == ["img_0.png", "img_1.png", "img_2.png"]
    for c in data["cameras"]:  # the frustum's apex is the camera centre
        assert np.array(c["corners"]).shape == (4, 3)
    # a folder that is no map: a message, not a traceback
    assert main(["view", str(tmp_path / "nothing"), "-o", str(tmp_path / "x.html")]) == 2
    assert main(["view", str(map_dir), "-o", str(tmp_path / "x.png")]) == 2


def _browser() -> str | None:
    for name in ("chromium", "chromium-browser", "google-chrome", "google-chrome-stable"):
        if shutil.which(name):
            return shutil.which(name)
    return None


@pytest.mark.skipif(_browser() is None, reason="no Chromium installed (apt-get install chromium)")
def test_view_renders_in_headless_chromium_offline(tmp_path):
    """The page draws in a real browser with every network name unresolvable: the script sets
    ``data-rendered`` to the number of 3D lines once plotly has drawn them."""
    from plloc.view import write_html

    map_dir, segs = _small_map(tmp_path / "map", n_lines=12)
    out = write_html(map_dir, tmp_path / "map.html")
    cmd = [
        _browser(),
        "--headless=new",
        "--no-sandbox",
        "--disable-gpu",
        "--enable-unsafe-swiftshader",  # WebGL in software, as on a machine without a GPU
        "--use-angle=swiftshader",
        "--host-resolver-rules=MAP * ~NOTFOUND",  # offline: any network fetch would fail
        f"--user-data-dir={tmp_path / 'profile'}",
        "--window-size=1000,800",
        "--virtual-time-budget=20000",
        "--dump-dom",
        out.resolve().as_uri(),
    ]
    dom = subprocess.run(cmd, capture_output=True, text=True, timeout=180).stdout
    assert 'data-rendered="12"' in dom, dom[-2000:]
    assert "gl-container" in dom  # plotly's WebGL scene was built
