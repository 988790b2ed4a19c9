"""Judged map outputs: the classes of lines_in_view.png on a scene with known answers, the
views-per-track histogram, a top view of unknown scale without a metric unit, match pictures
whose counts are the inliers'."""

import numpy as np

from plloc.mapping.lines3d import LineTrack, View


def _scene():
    """One 100 x 100 view (f = 100, identity pose) and five 3D lines at depth 5 (one behind)."""
    K = np.array([[100.0, 0, 50], [0, 100.0, 50], [0, 0, 1]])
    lines2d = np.array([[[30.0, 70.0], [70.0, 70.0]], [[30.0, 30.0], [70.0, 30.0]]])
    view = View(K, np.eye(3), np.zeros(3), lines2d)
    segs = {
        "lifted": [[-1, -1, 5], [1, -1, 5]],  # y = 30, the view's 2D line 1 is in its track
        "along": [[-1, 1, 5], [1, 1, 5]],  # y = 70, along 2D line 0, which is not in its track
        "occluded": [[-1, 0, 5], [1, 0, 5]],  # y = 50, 3D points at depth 2 in front of it
        "unsupported": [[2, -0.5, 5], [2, 0.5, 5]],  # x = 90, nothing there
        "behind": [[-1, 0, -5], [1, 0, -5]],
    }
    sup = {"lifted": [(0, 1), (1, 0)], "along": [(1, 3), (2, 1)]}
    tracks = [LineTrack(np.array(s, float), sup.get(k, [(1, 7), (2, 7)])) for k, s in segs.items()]
    xs = np.linspace(32, 68, 19)
    points2d = np.c_[xs, np.full_like(xs, 50.0)]
    return view, tracks, points2d, np.full(len(xs), 2.0)


def test_every_class_on_known_geometry(tmp_path):
    from plloc.mapping.export import lines_in_view_png
    from plloc.mapping.judge import CLASSES, judge_view

    view, tracks, pts, depths = _scene()
    cls, proj = judge_view(view, 0, tracks, 100, 100, pts, depths)
    assert [CLASSES[c] if c >= 0 else "not seen" for c in cls] == [
        "lifted",
        "along",
        "occluded",
        "unsupported",
        "not seen",
    ]
    assert proj[4] is None and np.allclose(proj[0], [[30, 30], [70, 30]], atol=1e-6)
    # without points there is no occlusion test: the hidden line is unsupported
    cls, _ = judge_view(view, 0, tracks, 100, 100)
    assert CLASSES[cls[2]] == "unsupported"
    img = np.full((100, 100, 3), 128, np.uint8)
    path, counts = lines_in_view_png(tmp_path / "v.png", img, view, tracks, 0, "view", pts, depths)
    assert path.is_file() and counts == {"seen": 4, "lifted": 1, "along": 1, "occluded": 1, "unsupported": 1}
    # a map without 3D lines still gets its picture (the image's 2D lines, zero counts)
    _, none = lines_in_view_png(tmp_path / "n.png", img, view, [], 0, "view")
    assert none == {"seen": 0, "lifted": 0, "along": 0, "occluded": 0, "unsupported": 0}


def test_views_histogram_and_judgement_text():
    from plloc.mapping.export import line_histogram
    from plloc.mapping.judge import format_judgement

    tracks = [LineTrack(np.zeros((2, 3)), [(i, 0) for i in range(n)]) for n in (4, 4, 5, 7, 12, 15)]
    assert line_histogram(tracks) == "4: 2, 5: 1, 6: 0, 7: 1, 8: 0, 9: 0, 10+: 2"
    assert line_histogram([]) == "-"
    text = format_judgement(
        {"images": 3, "seen": 200, "lifted": 120, "along": 30, "occluded": 20, "unsupported": 30}
    )
    assert text.startswith("75 % of 200 projections in 3 images supported (60 % lifted")
    assert text.endswith("10 % likely occluded, 15 % no 2D line")


def test_top_view_of_unknown_scale_has_no_metric_unit(tmp_path, monkeypatch):
    import cv2

    from plloc.mapping import export
    from plloc.mapping.reconstruction import UNKNOWN_SCALE

    texts = []
    real = cv2.putText
    monkeypatch.setattr(
        cv2, "putText", lambda img, text, *a, **k: texts.append(text) or real(img, text, *a, **k)
    )
    pts = np.random.default_rng(0).uniform(0, 3, (200, 3))
    export.top_view_png(tmp_path / "t.png", pts, np.zeros((0, 2, 3)), units=UNKNOWN_SCALE)
    bar = [t for t in texts if "units" in t]
    assert bar == ["1 (model units: scale unknown)"] or (len(bar) == 1 and "scale unknown" in bar[0]), texts
    assert not any(t.endswith(" m") for t in texts), texts
    texts.clear()
    export.top_view_png(tmp_path / "m.png", pts, np.zeros((0, 2, 3)), units="m")
    assert any(t.endswith(" m") for t in texts), texts


def test_match_picture_counts_are_the_inliers(monkeypatch):
    import cv2

    from plloc import viz
    from plloc.types import Features, Matches

    rng = np.random.default_rng(0)
    n = 300
    kp0 = rng.uniform(10, 150, (n, 2)).astype(np.float32)
    f0 = Features.empty((160, 160))
    f0.keypoints = kp0
    f1 = Features.empty((160, 160))
    f1.keypoints = kp0 + np.float32([5, 0])  # a pure translation: every match agrees ...
    f1.keypoints[:40] = rng.uniform(10, 150, (40, 2)).astype(np.float32)  # ... but 40 random ones
    m = Matches.empty()
    m.point_matches = np.stack([np.arange(n), np.arange(n)], 1).astype(np.int32)
    ok, what = viz.epipolar_inliers(f0, f1, m)
    assert ok[40:].all() and ok[:40].sum() < 40, ok.sum()  # (a translation: some random ones fit too)
    texts = []
    real = cv2.putText
    monkeypatch.setattr(
        cv2, "putText", lambda img, text, *a, **k: texts.append(text) or real(img, text, *a, **k)
    )
    img = np.zeros((160, 160, 3), np.uint8)
    viz.draw_matches(img, img, f0, f1, m, point_inliers=ok, inliers_what=what)
    assert f"green: {int(ok.sum())} {what}" in texts and f"red: {n - int(ok.sum())} outliers" in texts
    assert f"{n} point matches (200 drawn):" in texts, texts
