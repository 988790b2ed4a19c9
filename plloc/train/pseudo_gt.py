"""Distance-field pseudo ground truth by homographic adaptation (DeepLSD recipe).

For each training image: N random homographies (index 0 = identity), warp the image,
run plloc's classical LSD on the warp, map the segments back with H^-1, compute every
pixel's exact distance to the nearest segment (clipped at r), mask pixels the warp did
not see (eroded), and aggregate with a NaN-median across warps. The result is a H x W
float field in pixels, NaN where no warp saw the pixel. Cached once in HDF5 (float16).
"""

from __future__ import annotations

import hashlib
import json
import logging
import multiprocessing
import os
import shutil
from concurrent.futures import ProcessPoolExecutor
from dataclasses import asdict, dataclass
from pathlib import Path

import cv2
import numba
import numpy as np
from tqdm import tqdm

from ..config import check_range, check_types
from ..geometry import warp_points
from ..image import read_image, to_grey_uint8
from ..lines import detect_lines
from .homography import HomographyParams, random_homography

logger = logging.getLogger(__name__)


@numba.njit(cache=True, nogil=True)
def segment_distance_field(h: int, w: int, segments: np.ndarray, radius: float) -> np.ndarray:
    """Exact distance of each pixel centre to the nearest segment, clipped at radius.

    segments: L x 4 (x0, y0, x1, y1) in integer-centre pixels.
    """
    out = np.full((h, w), radius, np.float32)
    for i in range(segments.shape[0]):
        x0, y0, x1, y1 = segments[i, 0], segments[i, 1], segments[i, 2], segments[i, 3]
        dx, dy = x1 - x0, y1 - y0
        ll = dx * dx + dy * dy
        c0 = max(int(np.floor(min(x0, x1) - radius)), 0)
        c1 = min(int(np.ceil(max(x0, x1) + radius)), w - 1)
        r0 = max(int(np.floor(min(y0, y1) - radius)), 0)
        r1 = min(int(np.ceil(max(y0, y1) + radius)), h - 1)
        for r in range(r0, r1 + 1):
            for c in range(c0, c1 + 1):
                t = 0.0
                if ll > 0:
                    t = ((c - x0) * dx + (r - y0) * dy) / ll
                    t = min(max(t, 0.0), 1.0)
                ex, ey = c - (x0 + t * dx), r - (y0 + t * dy)
                d = np.sqrt(ex * ex + ey * ey)
                if d < out[r, c]:
                    out[r, c] = d
    return out


@dataclass(frozen=True)
class PseudoGTConfig:
    num_warps: int = 32
    radius: float = 5.0
    erode: int = 3  # px eroded off each warp's valid area
    min_length: float = 10.0  # LSD segments shorter than this (warped image px) are ignored
    max_side: int = 640  # images are resized to this long side first (training resolution)
    seed: int = 0

    def __post_init__(self):
        check_types(self)
        check_range(self.num_warps, "num_warps", 1)
        check_range(self.radius, "radius", 1e-6)
        check_range(self.erode, "erode", 0)
        check_range(self.max_side, "max_side", 16)


def homographic_df(grey: np.ndarray, conf: PseudoGTConfig, rng: np.random.Generator) -> np.ndarray:
    """NaN-median distance field of one grey uint8 image (H x W float32, NaN = unseen)."""
    h, w = grey.shape
    params = HomographyParams()
    fields = np.full((conf.num_warps, h, w), np.nan, np.float32)
    kernel = np.ones((2 * conf.erode + 1, 2 * conf.erode + 1), np.uint8)
    for k in range(conf.num_warps):
        H = np.eye(3) if k == 0 else random_homography(rng, (h, w), (w, h), params)
        warped = grey if k == 0 else cv2.warpPerspective(grey, H, (w, h), flags=cv2.INTER_LINEAR)
        lines, _ = detect_lines(warped, min_length=conf.min_length)
        segs = lines.reshape(-1, 2) - 0.5  # COLMAP -> integer centres
        if k:
            segs = warp_points(np.linalg.inv(H), segs)
        dist = segment_distance_field(h, w, segs.reshape(-1, 4).astype(np.float64), conf.radius)
        if k:
            seen = cv2.warpPerspective(
                np.ones((h, w), np.uint8), np.linalg.inv(H), (w, h), flags=cv2.INTER_NEAREST
            )
            seen = cv2.erode(seen, kernel)
            dist[seen == 0] = np.nan
        fields[k] = dist
    return np.nanmedian(fields, axis=0).astype(np.float32)


def load_training_image(path: Path, max_side: int) -> np.ndarray:
    """RGB uint8 at most max_side px on its long side (INTER_AREA)."""
    img = read_image(path)
    if img.ndim == 2:
        img = np.repeat(img[..., None], 3, axis=2)
    h, w = img.shape[:2]
    if max(h, w) > max_side:
        s = max_side / max(h, w)
        img = cv2.resize(img, (round(w * s), round(h * s)), interpolation=cv2.INTER_AREA)
    return img


def _seed(name: str) -> int:
    """A per-image seed from the image's name (not its position in a listing)."""
    return int.from_bytes(hashlib.sha256(name.encode()).digest()[:8], "little")


def entry_identity(name: str, path: Path, conf: PseudoGTConfig) -> str:
    """What a cached field is a function of: the image's bytes, its name (the seed) and
    the pseudo-GT options; a stored field is reused only when this matches."""
    from ..models.weights import sha256

    key = json.dumps(
        {"name": name, "image_sha256": sha256(Path(path)), "config": asdict(conf)}, sort_keys=True
    )
    return hashlib.sha256(key.encode()).hexdigest()


def cache_identities(images: dict[str, Path], conf: PseudoGTConfig) -> dict[str, str]:
    """name -> ``entry_identity`` of every image (what ``read_arrays`` checks entries against)."""
    return {n: entry_identity(n, p, conf) for n, p in images.items()}


def _one(args) -> tuple[str, bool, np.ndarray]:
    """(name, whether the file still has the identity the build expects once read, field)."""
    name, path, conf, identity = args
    import warnings

    warnings.filterwarnings("ignore")
    rng = np.random.default_rng([conf.seed, _seed(name)])
    grey = to_grey_uint8(load_training_image(Path(path), conf.max_side))
    unchanged = entry_identity(name, Path(path), conf) == identity
    return name, unchanged, homographic_df(grey, conf, rng)


def build_cache(
    images: dict[str, Path], cache: str | Path, conf: PseudoGTConfig, workers: int | None = None
) -> Path:
    """Compute the pseudo-GT DF of every image into ``cache`` (HDF5, float16).

    Resumable: results go to ``<cache>.partial`` and the file is renamed when complete;
    a rerun skips the images already in the partial file. Entries are identified by
    content (``entry_identity``: image bytes, name, options) and stored under that
    identity: an entry computed from another image file or with other options is never
    reused, and is kept next to the new one (switching back to those options recomputes
    nothing; each variant adds its own ~0.2 MB per image; delete the file to clear them).
    """
    from ..io import append_array, array_index, h5_readable, merge_arrays, output_lock, partial_path

    cache = Path(cache)
    with output_lock(cache):  # two trainers sharing a cache: the second waits, then reads it
        want = cache_identities(images, conf)
        if cache.is_file() and set(want.values()) <= set(array_index(cache)):
            return cache
        partial = partial_path(cache)
        if partial.exists() and not h5_readable(partial):
            partial.unlink()  # killed mid-write; the cache itself was never touched
        if cache.is_file() and not partial.exists():
            shutil.copyfile(cache, partial)  # extend a copy: the cache stays whole until the rename
        stored = array_index(partial) if partial.is_file() else {}
        todo = [(n, str(p), conf, want[n]) for n, p in sorted(images.items()) if want[n] not in stored]
        if stored and todo:
            logger.info(
                "Pseudo-GT cache %s: computing %d field(s) it holds for no image with these "
                "bytes and options, reusing %d.",
                cache,
                len(todo),
                len(images) - len(todo),
            )
        workers = workers or min(2, os.cpu_count() or 1)
        bar = tqdm(total=len(images), initial=len(images) - len(todo), desc="pseudo-GT DF", unit="img")
        if todo:
            # spawn, not fork: the parent may already run numba/torch thread pools
            with ProcessPoolExecutor(workers, mp_context=multiprocessing.get_context("spawn")) as pool:
                for name, unchanged, df in pool.map(_one, todo, chunksize=4):
                    if not unchanged:
                        raise RuntimeError(
                            f"{images[name]} changed while its pseudo-GT field was computed; "
                            "rerun when the training images are no longer being written."
                        )
                    append_array(partial, want[name], df.astype(np.float16), name=name)
                    bar.update()
        bar.close()
        if cache.is_file():
            merge_arrays(cache, partial)  # entries the cache gained meanwhile are kept
        os.replace(partial, cache)
        return cache


def load_fields(
    images: dict[str, Path], cache: str | Path, conf: PseudoGTConfig, workers: int | None = None
) -> dict[str, np.ndarray]:
    """``build_cache``, then the fields of ``images`` read from it, under one lock (so that
    another process extending the same cache cannot move it away between the two; the lock
    is re-entrant, so ``build_cache`` takes it again)."""
    from ..io import output_lock, read_arrays

    with output_lock(cache):
        build_cache(images, cache, conf, workers)
        return read_arrays(cache, cache_identities(images, conf))
