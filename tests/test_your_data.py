"""docs/your-data.md's worked example, run as written: its bash blocks in order, on the
generated photos (``python -m plloc.example``), then what the page promises is checked."""

import json
import os
import re
import shlex
import stat
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

DOC = Path(__file__).resolve().parents[1] / "docs" / "your-data.md"


def worked_example_blocks() -> list[str]:
    text = DOC.read_text()
    start, end = text.index("<!-- worked-example:begin"), text.index("<!-- worked-example:end")
    return re.findall(r"```bash\n(.*?)```", text[start:end], re.S)


def plloc_commands(blocks: list[str]) -> list[list[str]]:
    """The ``plloc ...`` command lines of the blocks (continuation lines joined)."""
    out = []
    for block in blocks:
        for line in block.replace("\\\n", " ").splitlines():
            if line.strip().startswith("plloc "):
                out.append(shlex.split(line)[1:])
    return out


def test_every_plloc_command_of_the_doc_parses():
    """Fast: the flags the page uses exist (the whole page, not only the worked example)."""
    from plloc.cli import build_parser

    blocks = re.findall(r"```bash\n(.*?)```", DOC.read_text(), re.S)
    cmds = plloc_commands(blocks)
    assert {c[0] for c in cmds} >= {"reconstruct", "triangulate", "localize", "view", "show"}, cmds
    parser = build_parser()
    for c in cmds:
        parser.parse_args(c)  # SystemExit (a test error) on an unknown flag


def _shims(bin_dir: Path) -> None:
    """``plloc`` and ``python`` on PATH as this interpreter (an uninstalled checkout works too)."""
    bin_dir.mkdir()
    for name, target in (("plloc", f'"{sys.executable}" -m plloc'), ("python", f'"{sys.executable}"')):
        p = bin_dir / name
        p.write_text(f'#!/bin/sh\nexec {target} "$@"\n')
        p.chmod(p.stat().st_mode | stat.S_IEXEC)


def _pose_errors(truth: Path, found: Path) -> dict[str, float]:
    from scipy.spatial.transform import Rotation

    def read(path):
        rows = [ln.split() for ln in path.read_text().splitlines() if ln.strip() and not ln.startswith("#")]
        out = {}
        for r in rows:
            q = [float(v) for v in r[1:5]]
            R = Rotation.from_quat([*q[1:], q[0]]).as_matrix()
            out[r[0]] = -R.T @ np.array(r[5:8], float)
        return out

    t, f = read(truth), read(found)
    return {n: float(np.linalg.norm(f[n] - t[n])) for n in t if n in f}


def _stages(path: Path) -> dict[str, dict]:
    return {s["stage"]: s for s in json.loads(path.read_text())}


@pytest.mark.slow  # SfM + two known-pose maps + localization: minutes on a 2-core CPU
def test_worked_example_runs_as_written(tmp_path):
    pytest.importorskip("plotly", reason='the example writes map.html: pip install "plloc[view]"')
    _shims(tmp_path / "bin")
    env = {**os.environ, "PATH": f"{tmp_path / 'bin'}{os.pathsep}{os.environ['PATH']}"}
    work = tmp_path / "work"
    work.mkdir()
    logs = []
    for block in worked_example_blocks():
        r = subprocess.run(
            ["bash", "-e", "-o", "pipefail", "-c", block],
            cwd=work,
            env=env,
            capture_output=True,
            text=True,
            timeout=1200,
        )
        logs.append(r.stdout)
        assert r.returncode == 0, f"{block}\n--- stdout\n{r.stdout[-3000:]}\n--- stderr\n{r.stderr[-3000:]}"
    photos = sorted((work / "example" / "photos").iterdir())

    # both maps: every photo registered, 3D lines, the judged outputs
    for m in ("sfm_map", "map"):
        for f in ("lines_in_view.png", "top_view.png", "line_report.json", "timings.json", "lines.h5"):
            assert (work / m / f).is_file(), (m, f)
        report = json.loads((work / m / "line_report.json").read_text())
        assert report["line_tracks"] >= 3 and report["lines_in_view"]["seen"] > 0, report
        assert (
            sum(report["judged"][c] for c in ("lifted", "along", "occluded", "unsupported"))
            == report["judged"]["seen"]
        )
    assert "images_not_registered: 0" in logs[0] and "images_without_matches: 0" in logs[0]
    # extract once: the known-pose map took every photo's features from the cache
    sfm, tri = _stages(work / "sfm_map" / "timings.json"), _stages(work / "map" / "timings.json")
    assert sfm["  extracted"]["count"] == len(photos) and "COLMAP mapping" in sfm
    assert tri["  extracted"]["count"] == 0 and tri["  from the feature cache"]["count"] == len(photos)
    # one line per query, and the known-pose map's poses near the truth (metres)
    assert re.search(r"query_0\.png: ok", logs[1]) and re.search(r"query_1\.png: ok", logs[1]), logs[1]
    err = _pose_errors(work / "example" / "true_query_poses.txt", work / "poses.txt")
    assert len(err) == 2 and max(err.values()) < 0.05, err
    assert (work / "map.html").stat().st_size > 1_000_000 and (work / "pair.png").is_file()
    assert " cm, " in logs[3]

    # a second map of the same photos into another folder: nothing extracted, the same map
    from plloc.cli import main
    from plloc.io import FeatureFile

    tri_cmd = next(c for c in plloc_commands(worked_example_blocks()) if c[0] == "triangulate")
    again = [v if tri_cmd[k - 1] not in ("-o", "--output") else "again" for k, v in enumerate(tri_cmd)]
    assert again != tri_cmd
    os.chdir(work)  # (main is called in-process; pytest's tmp_path keeps the folder)
    try:
        assert main(again) == 0
    finally:
        os.chdir(tmp_path)
    assert _stages(work / "again" / "timings.json")["  extracted"]["count"] == 0
    with FeatureFile(work / "map" / "features.h5") as a, FeatureFile(work / "again" / "features.h5") as b:
        assert a.entries == b.entries  # the same features, image by image (digests)
    import pycolmap

    r1, r2 = (pycolmap.Reconstruction(str(work / d / "model")) for d in ("map", "again"))
    assert abs(r1.num_points3D() - r2.num_points3D()) <= 0.02 * r1.num_points3D()
    l1, l2 = (json.loads((work / d / "line_report.json").read_text()) for d in ("map", "again"))
    assert abs(l1["line_tracks"] - l2["line_tracks"]) <= 1, (l1, l2)
