"""Synthetic piecewise-planar scenes: a textured room with boxes, posters and stairs.

``make_scene(seed)`` builds the geometry and procedural textures (no fetched images);
``render(scene, camera)`` ray-casts exact colour and depth for a pinhole camera;
``camera_path`` gives a smooth trajectory inside the room. Writers produce the real
on-disk layouts:

* ``write_7scenes(root, ...)``: ``seq-01`` (train) and ``seq-02`` (test) with
  ``frame-XXXXXX.color.png``, ``.depth.png`` (uint16 millimetres, 0 = no depth) and
  ``.pose.txt`` (4x4 camera-to-world, as 7-Scenes), ``TrainSplit.txt`` / ``TestSplit.txt``
  and ``intrinsics.txt`` (``PINHOLE w h fx fy cx cy``);
* ``write_eth3d(root, ...)``: ``images/dslr_images_undistorted/*.png``, a COLMAP text
  model in ``dslr_calibration_undistorted/`` and ``dslr_scan_eval/scan.ply`` (points
  sampled on the true surfaces).

World frame: metres, z up. Intrinsics use COLMAP's pixel convention: pixel (row i,
column j) is the ray through (j + 0.5, i + 0.5).
"""

from __future__ import annotations

import json
import os
import shutil
from dataclasses import dataclass, field
from pathlib import Path

import cv2
import numpy as np


@dataclass
class Quad:
    """A textured rectangle: corner ``origin``, edge vectors ``u`` and ``v`` (metres)."""

    origin: np.ndarray
    u: np.ndarray
    v: np.ndarray
    texture: np.ndarray  # T x T x 3 uint8
    tile: float = 0.0  # metres per texture repeat (0: one texture over the whole quad)

    @property
    def normal(self) -> np.ndarray:
        n = np.cross(self.u, self.v)
        return n / np.linalg.norm(n)

    @property
    def area(self) -> float:
        return float(np.linalg.norm(np.cross(self.u, self.v)))


@dataclass
class Scene:
    quads: list[Quad] = field(default_factory=list)
    bounds: tuple[np.ndarray, np.ndarray] = (np.zeros(3), np.ones(3))


def _texture(rng: np.random.Generator, size: int = 256, kind: str = "mixed") -> np.ndarray:
    """Procedural texture: smooth noise, blobs, stripes, checkers and rectangles."""
    base = rng.uniform(40, 215, 3)
    noise = rng.random((size // 16 + 2, size // 16 + 2, 3)).astype(np.float32)
    img = base + (cv2.resize(noise, (size, size), interpolation=cv2.INTER_CUBIC) - 0.5) * 70
    fine = rng.random((size // 4 + 2, size // 4 + 2, 1)).astype(np.float32)
    img += (cv2.resize(fine, (size, size), interpolation=cv2.INTER_LINEAR)[..., None] - 0.5) * 40
    img += (rng.random((size, size, 1)).astype(np.float32) - 0.5) * 30  # pixel-level grain
    if kind in ("mixed", "poster"):
        for _ in range(int(rng.integers(3, 9))):
            x0, y0 = rng.integers(0, size - 20, 2)
            w, h = rng.integers(12, size // 2, 2)
            cv2.rectangle(
                img,
                (int(x0), int(y0)),
                (int(x0 + w), int(y0 + h)),
                tuple(rng.uniform(0, 255, 3).tolist()),
                -1,
            )
        for _ in range(int(rng.integers(4, 12))):
            c = rng.integers(0, size, 2)
            cv2.circle(
                img,
                (int(c[0]), int(c[1])),
                int(rng.integers(3, 18)),
                tuple(rng.uniform(0, 255, 3).tolist()),
                -1,
            )
    # aperiodic patterns (random widths and colours) so that no texture repeats along an
    # epipolar line: straight edges without ambiguous matches
    if kind == "stripes" or (kind == "mixed" and rng.random() < 0.4):
        x = 0
        while x < size:
            w = int(rng.integers(4, 28))
            if rng.random() < 0.5:
                cv2.rectangle(img, (x, 0), (x + w, size), tuple(rng.uniform(0, 255, 3).tolist()), -1)
            x += w + int(rng.integers(4, 28))
    if kind == "checker":
        edges = np.cumsum(rng.integers(size // 16, size // 5, 32))
        edges = np.r_[0, edges[edges < size], size]
        for i in range(len(edges) - 1):
            for j in range(len(edges) - 1):
                if rng.random() < 0.5:
                    cv2.rectangle(
                        img,
                        (int(edges[j]), int(edges[i])),
                        (int(edges[j + 1]), int(edges[i + 1])),
                        tuple(rng.uniform(0, 255, 3).tolist()),
                        -1,
                    )
    return np.clip(img, 0, 255).astype(np.uint8)


def _box(quads, rng, lo, hi, faces="sides+top"):
    x0, y0, z0 = lo
    x1, y1, z1 = hi
    P = np.array
    sides = [
        (P([x0, y0, z0]), P([x1 - x0, 0, 0]), P([0, 0, z1 - z0])),  # front (y = y0)
        (P([x1, y1, z0]), P([x0 - x1, 0, 0]), P([0, 0, z1 - z0])),  # back
        (P([x0, y1, z0]), P([0, y0 - y1, 0]), P([0, 0, z1 - z0])),  # left
        (P([x1, y0, z0]), P([0, y1 - y0, 0]), P([0, 0, z1 - z0])),  # right
        (P([x0, y0, z1]), P([x1 - x0, 0, 0]), P([0, y1 - y0, 0])),  # top
    ]
    for o, u, v in sides:
        quads.append(Quad(o.astype(float), u.astype(float), v.astype(float), _texture(rng, 256)))


def make_scene(seed: int = 0, size: tuple[float, float, float] = (6.0, 8.0, 3.0)) -> Scene:
    """A room (walls, floor, ceiling) with boxes, wall posters and a small staircase."""
    rng = np.random.default_rng(seed)
    sx, sy, sz = size
    x0, x1, y0, y1 = -sx / 2, sx / 2, -sy / 2, sy / 2
    P = lambda *a: np.array(a, float)  # noqa: E731
    q: list[Quad] = []
    kinds = ["mixed", "stripes", "checker", "mixed"]
    q.append(Quad(P(x0, y0, 0), P(sx, 0, 0), P(0, sy, 0), _texture(rng, 1024, "checker")))  # floor
    q.append(Quad(P(x0, y1, sz), P(sx, 0, 0), P(0, -sy, 0), _texture(rng, 1024)))  # ceiling
    walls = [
        (P(x0, y1, 0), P(sx, 0, 0)),  # north wall, inner face towards -y
        (P(x1, y0, 0), P(-sx, 0, 0)),  # south
        (P(x0, y0, 0), P(0, sy, 0)),  # west
        (P(x1, y1, 0), P(0, -sy, 0)),  # east
    ]
    for k, (o, u) in enumerate(walls):
        q.append(Quad(o, u, P(0, 0, sz), _texture(rng, 1024, kinds[k])))
        # posters slightly in front of the wall
        n_in = np.cross(u, P(0, 0, 1))
        n_in /= np.linalg.norm(n_in)
        for _ in range(3):
            a = rng.uniform(0.1, 0.7)
            w, h = rng.uniform(0.5, 1.2), rng.uniform(0.5, 1.0)
            po = o + u * a + P(0, 0, rng.uniform(0.6, 1.6)) + n_in * 0.01
            q.append(Quad(po, u / np.linalg.norm(u) * w, P(0, 0, h), _texture(rng, 256, "poster")))
    for _ in range(5):
        c = rng.uniform([x0 + 0.6, y0 + 0.6], [x1 - 0.6, y1 - 0.6])
        if np.hypot(*c) < 1.2:
            c = c / max(np.hypot(*c), 1e-6) * 1.5
        w, d, h = rng.uniform(0.3, 0.9), rng.uniform(0.3, 0.9), rng.uniform(0.3, 1.2)
        _box(q, rng, (c[0] - w / 2, c[1] - d / 2, 0), (c[0] + w / 2, c[1] + d / 2, h))
    # stairs along the east wall
    for k in range(5):
        _box(q, rng, (x1 - 1.0, y0 + 1.0 + 0.3 * k, 0), (x1 - 0.02, y0 + 1.3 + 0.3 * k, 0.2 * (k + 1)))
    return Scene(q, (P(x0, y0, 0), P(x1, y1, sz)))


def look_at(center: np.ndarray, target: np.ndarray, up=(0, 0, 1)) -> tuple[np.ndarray, np.ndarray]:
    """cam_from_world (R, t) of a camera at ``center`` looking at ``target`` (y down)."""
    z = target - center
    z = z / np.linalg.norm(z)
    x = np.cross(z, up)
    x = x / np.linalg.norm(x)
    y = np.cross(z, x)
    R = np.stack([x, y, z])
    return R, -R @ center


def camera_path(
    n: int, seed: int = 0, radius: float = 1.2, phase: float = 0.0, arc: float = np.pi / 2
) -> list[tuple[np.ndarray, np.ndarray]]:
    """n poses on an arc (``arc`` radians of a loop around the room centre) looking
    outwards at the walls, with a little jitter."""
    rng = np.random.default_rng(seed)
    poses = []
    for k in range(n):
        a = phase + arc * k / max(n - 1, 1)
        c = np.array([radius * np.cos(a), radius * 1.3 * np.sin(a), 1.4 + 0.1 * np.sin(3 * a)])
        c += rng.normal(0, 0.03, 3)
        look = a + 0.5 + rng.normal(0, 0.05)
        target = c + np.array([np.cos(look), np.sin(look), rng.normal(-0.15, 0.05)])
        poses.append(look_at(c, target))
    return poses


def _bilinear(tex: np.ndarray, a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Texture colour at normalised coordinates (a, b) in [0, 1]."""
    n = tex.shape[0] - 1
    x, y = a * n, b * n
    x0 = np.clip(np.floor(x).astype(np.int64), 0, n - 1)
    y0 = np.clip(np.floor(y).astype(np.int64), 0, n - 1)
    fx, fy = (x - x0)[:, None], (y - y0)[:, None]
    t = tex.astype(np.float32)
    return (
        t[y0, x0] * (1 - fx) * (1 - fy)
        + t[y0, x0 + 1] * fx * (1 - fy)
        + t[y0 + 1, x0] * (1 - fx) * fy
        + t[y0 + 1, x0 + 1] * fx * fy
    )


def _quad_window(q: Quad, K, R, t, w, h):
    """Pixel window (r0, r1, c0, c1) that can see the quad (empty when it is behind the
    camera): its outline is clipped at the near plane, then projected."""
    corners = np.array([q.origin, q.origin + q.u, q.origin + q.u + q.v, q.origin + q.v]) @ R.T + t
    near = 1e-3
    poly = []
    for k in range(4):  # Sutherland-Hodgman against z >= near
        a, b = corners[k], corners[(k + 1) % 4]
        if a[2] >= near:
            poly.append(a)
        if (a[2] >= near) != (b[2] >= near):
            s = (near - a[2]) / (b[2] - a[2])
            poly.append(a + s * (b - a))
    if not poly:
        return 0, 0, 0, 0
    p = np.array(poly) @ K.T
    p = p[:, :2] / p[:, 2:]
    c0, r0 = np.floor(np.clip(p.min(0), -1e6, 1e6)).astype(int) - 1
    c1, r1 = np.ceil(np.clip(p.max(0), -1e6, 1e6)).astype(int) + 1
    return max(r0, 0), min(r1, h), max(c0, 0), min(c1, w)


def render(
    scene: Scene, K: np.ndarray, R: np.ndarray, t: np.ndarray, width: int, height: int, supersample: int = 1
) -> tuple[np.ndarray, np.ndarray]:
    """Colour (H x W x 3 uint8 RGB) and depth (H x W float32 metres, camera z; 0 = none).

    Exact ray casting per pixel centre; ``supersample`` > 1 averages s x s rays per pixel.
    """
    s = supersample
    ww, hh = width * s, height * s
    Ks = np.diag([s, s, 1.0]) @ K
    jj, ii = np.meshgrid(np.arange(ww) + 0.5, np.arange(hh) + 0.5)
    dirs = np.stack([(jj - Ks[0, 2]) / Ks[0, 0], (ii - Ks[1, 2]) / Ks[1, 1], np.ones_like(jj)], -1) @ R
    C = -R.T @ t
    best = np.full((hh, ww), np.inf)
    colour = np.zeros((hh, ww, 3), np.float32)
    for q in scene.quads:
        r0, r1, c0, c1 = _quad_window(q, Ks, R, t, ww, hh)
        if r1 <= r0 or c1 <= c0:
            continue
        d = dirs[r0:r1, c0:c1]
        n = np.cross(q.u, q.v)
        with np.errstate(divide="ignore", invalid="ignore"):
            depth = ((q.origin - C) @ n) / (d @ n)
        sub_best = best[r0:r1, c0:c1]
        cand = (depth > 1e-3) & (depth < sub_best)
        if not cand.any():
            continue
        p = C + depth[cand][:, None] * d[cand] - q.origin
        a = p @ q.u / (q.u @ q.u)
        b = p @ q.v / (q.v @ q.v)
        inside = (a >= 0) & (a <= 1) & (b >= 0) & (b <= 1)
        rr, cc = np.nonzero(cand)
        rr, cc, a, b = rr[inside], cc[inside], a[inside], b[inside]
        if len(rr) == 0:
            continue
        if q.tile > 0:
            a = (a * np.linalg.norm(q.u) / q.tile) % 1.0
            b = (b * np.linalg.norm(q.v) / q.tile) % 1.0
        sub_best[rr, cc] = depth[rr, cc]
        colour[r0:r1, c0:c1][rr, cc] = _bilinear(q.texture, a, b)
    dep = np.where(np.isfinite(best), best, 0).astype(np.float32)
    if s > 1:
        colour = cv2.resize(colour, (width, height), interpolation=cv2.INTER_AREA)
        dep = dep[s // 2 :: s, s // 2 :: s]
    return np.clip(colour + 0.5, 0, 255).astype(np.uint8), dep


def sample_surface(scene: Scene, n: int, seed: int = 0) -> np.ndarray:
    """n points sampled uniformly (by area) on the scene's surfaces (GT point cloud)."""
    rng = np.random.default_rng(seed)
    areas = np.array([q.area for q in scene.quads])
    k = rng.choice(len(scene.quads), n, p=areas / areas.sum())
    ab = rng.random((n, 2))
    O = np.array([q.origin for q in scene.quads])[k]
    U = np.array([q.u for q in scene.quads])[k]
    V = np.array([q.v for q in scene.quads])[k]
    return O + ab[:, :1] * U + ab[:, 1:] * V


def backproject(depth: np.ndarray, K: np.ndarray, R: np.ndarray, t: np.ndarray) -> np.ndarray:
    """World points of the pixels with depth (camera z) > 0; COLMAP pixel centres."""
    ii, jj = np.nonzero(depth > 0)
    z = depth[ii, jj].astype(np.float64)
    xc = np.stack([(jj + 0.5 - K[0, 2]) / K[0, 0] * z, (ii + 0.5 - K[1, 2]) / K[1, 1] * z, z], 1)
    return (xc - t) @ R


DEFAULT_K = np.array([[525.0, 0, 320.0], [0, 525.0, 240.0], [0, 0, 1]])


ETH3D_K = np.array([[1050.0, 0, 640.0], [0, 1050.0, 480.0], [0, 0, 1]])  # 1280 x 960, same FOV


def _write_png(path: Path, img: np.ndarray) -> None:
    tmp = path.with_name(path.stem + ".tmp" + path.suffix)
    if img.ndim == 3:
        img = cv2.cvtColor(img, cv2.COLOR_RGB2BGR)
    cv2.imwrite(str(tmp), img)
    os.replace(tmp, path)


def _distort(img: np.ndarray, K: np.ndarray, distortion) -> np.ndarray:
    """The image an OPENCV camera (K, k1 k2 p1 p2) sees of a pinhole render with K."""
    from .runtime import import_pycolmap

    pycolmap = import_pycolmap()

    h, w = img.shape[:2]
    cam = pycolmap.Camera(
        model="OPENCV", width=w, height=h, params=[K[0, 0], K[1, 1], K[0, 2], K[1, 2], *distortion]
    )
    ys, xs = np.mgrid[0:h, 0:w]
    pix = np.stack([xs.ravel(), ys.ravel()], 1).astype(np.float64) + 0.5  # COLMAP pixel centres
    n = np.asarray(cam.cam_from_img(pix)).reshape(-1, 2)
    src = n @ K[:2, :2].T + K[:2, 2] - 0.5  # pinhole pixels, integer-centre (cv2.remap)
    mx, my = (src[:, k].reshape(h, w).astype(np.float32) for k in (0, 1))
    return cv2.remap(img, mx, my, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)


_WORKER_SCENE: dict = {}


def _init_worker(seed: int) -> None:
    _WORKER_SCENE[seed] = make_scene(seed)  # built in each process, not pickled per frame


def _write_frame(job, scene: Scene | None = None) -> None:
    """Render and write one 7-Scenes frame (colour, depth, then the pose file, which marks
    the frame complete). ``scene``: default, the worker process's (``_init_worker``)."""
    seed, K, R, t, width, height, prefix = job
    scene = scene if scene is not None else _WORKER_SCENE[seed]
    img, depth = render(scene, K, R, t, width, height)
    _write_png(prefix.with_name(prefix.name + ".color.png"), img)
    _write_png(
        prefix.with_name(prefix.name + ".depth.png"), np.clip(depth * 1000, 0, 65534).astype(np.uint16)
    )
    T = np.eye(4)
    T[:3, :3], T[:3, 3] = R.T, -R.T @ t  # camera-to-world
    pose = prefix.with_name(prefix.name + ".pose.txt")
    tmp = pose.with_name(pose.name + ".tmp")
    tmp.write_text("\n".join(" ".join(f"{v:.9e}" for v in r) for r in T) + "\n")
    os.replace(tmp, pose)


def write_7scenes(
    root: str | Path,
    seed: int = 0,
    n_train: int = 20,
    n_test: int = 10,
    width: int = 640,
    height: int = 480,
    K: np.ndarray = DEFAULT_K,
    workers: int = 1,
    resume: bool = False,
) -> Path:
    """A 7-Scenes-style scene folder (see module docstring). Returns ``root``.

    workers: render frames in this many processes. resume: keep the frames a previous
    call with the same arguments (``synthetic.json``) completed (their pose file exists) and
    render the rest; a folder made with other arguments is rendered anew.
    """
    root = Path(root)
    args = {"seed": seed, "n_train": n_train, "n_test": n_test, "width": width, "height": height,
            "K": np.asarray(K, np.float64).tolist(), "version": 1}  # fmt: skip
    manifest = root / "synthetic.json"
    if resume and not (manifest.is_file() and json.loads(manifest.read_text()) == args):
        resume = False  # frames of other arguments (poses depend on n): render the scene anew
        for seq in ("seq-01", "seq-02"):
            shutil.rmtree(root / seq, ignore_errors=True)
    root.mkdir(parents=True, exist_ok=True)
    manifest.write_text(json.dumps(args))
    seqs = {
        "seq-01": camera_path(n_train, seed),
        "seq-02": camera_path(n_test, seed + 1, radius=1.0, phase=0.07),
    }
    jobs = []
    for seq, poses in seqs.items():
        d = root / seq
        d.mkdir(parents=True, exist_ok=True)
        for k, (R, t) in enumerate(poses):
            prefix = d / f"frame-{k:06d}"
            if resume and prefix.with_name(prefix.name + ".pose.txt").is_file():
                continue
            jobs.append((seed, K, R, t, width, height, prefix))
    if workers > 1 and len(jobs) > 1:
        from concurrent.futures import ProcessPoolExecutor

        from tqdm import tqdm

        with ProcessPoolExecutor(workers, initializer=_init_worker, initargs=(seed,)) as pool:
            for _ in tqdm(
                pool.map(_write_frame, jobs, chunksize=8), total=len(jobs), desc="render", unit="frame"
            ):
                pass
    elif jobs:
        scene = make_scene(seed)
        for job in jobs:
            _write_frame(job, scene)
    (root / "TrainSplit.txt").write_text("sequence1\n")
    (root / "TestSplit.txt").write_text("sequence2\n")
    (root / "intrinsics.txt").write_text(
        f"PINHOLE {width} {height} {K[0, 0]} {K[1, 1]} {K[0, 2]} {K[1, 2]}\n"
    )
    return root


def write_eth3d(
    root: str | Path,
    scene_name: str = "synthetic",
    seed: int = 0,
    n_images: int = 12,
    width: int = 1280,
    height: int = 960,
    K: np.ndarray = ETH3D_K,
    n_scan: int = 2_000_000,
    room: tuple[float, float, float] = (4.0, 5.0, 2.6),
    radius: float = 0.7,
    distortion: tuple[float, float, float, float] | None = None,
) -> Path:
    """An ETH3D-style scene folder ``root/scene_name`` (see module docstring): a smaller
    room than the 7-Scenes-style one, seen from closer and at a higher resolution
    (1280 x 960), as ETH3D's close-range DSLR captures.

    distortion: (k1, k2, p1, p2): the images are those of an OPENCV camera with this
    distortion (rendered with the pinhole K, then distorted) and ``cameras.txt`` says so.
    """
    from .pose import rotmat_to_qvec

    base = Path(root) / scene_name
    img_dir = base / "images" / "dslr_images_undistorted"
    cal = base / "dslr_calibration_undistorted"
    scan = base / "dslr_scan_eval"
    for d in (img_dir, cal, scan):
        d.mkdir(parents=True, exist_ok=True)
    scene = make_scene(seed, room)
    rows, scan_pts = [], []
    for k, (R, t) in enumerate(camera_path(n_images, seed, radius=radius)):
        name = f"img_{k:04d}.png"
        img, depth = render(scene, K, R, t, width, height)
        _write_png(img_dir / name, img if distortion is None else _distort(img, K, distortion))
        scan_pts.append(backproject(depth, K, R, t))
        q = rotmat_to_qvec(R)
        rows.append(
            f"{k + 1} {' '.join(f'{v:.12f}' for v in q)} {' '.join(f'{v:.12f}' for v in t)} 1 "
            f"dslr_images_undistorted/{name}\n\n"
        )
    intr = f"{K[0, 0]} {K[1, 1]} {K[0, 2]} {K[1, 2]}"
    if distortion is None:
        (cal / "cameras.txt").write_text(f"1 PINHOLE {width} {height} {intr}\n")
    else:
        extra = " ".join(f"{v}" for v in distortion)
        (cal / "cameras.txt").write_text(f"1 OPENCV {width} {height} {intr} {extra}\n")
    (cal / "images.txt").write_text("".join(rows))
    (cal / "points3D.txt").write_text("")
    from .mapping.export import write_ply_points

    # the "laser scan": every rendered depth pixel back-projected (exactly on the surfaces
    # the cameras see), thinned on a 3 mm grid, capped at n_scan points
    pts = np.concatenate(scan_pts)
    _, keep = np.unique(np.floor(pts / 0.003).astype(np.int64), axis=0, return_index=True)
    pts = pts[keep]
    if len(pts) > n_scan:
        pts = pts[np.random.default_rng(seed).choice(len(pts), n_scan, replace=False)]
    write_ply_points(scan / "scan.ply", pts)
    return base
