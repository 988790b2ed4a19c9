"""Line segment detection: classical LSD and the paper's fast, distance-field LSD.

Both modes share the numba core in ``_lsd_core``; they differ in the level-line field
and the seeds:

* classical (no distance field): LSD's Gaussian sub-sampling and 2x2 image gradient,
  every pixel a seed in pseudo-order. Defaults and preprocessing follow OpenCV's
  ``createLineSegmentDetector()`` (scale 0.8, sigma 0.6, standard refinement, which in
  OpenCV means density refinement without NFA validation); ``refine="adv"`` adds LSD's
  rectangle improvement and NFA test.
* distance field (DF): magnitude max(r - D, 0), angle from the blurred image's
  gradient, undefined where D > 1.5 px (paper: 2 px); seeds are the 20 % lowest-DF pixels of a
  stride-2 grid in increasing DF order. These steps are tensor ops on the DF's device;
  only region growing and validation run on the CPU.

Output segments are in plloc's pixel convention (COLMAP: the top-left pixel centre is
at (0.5, 0.5)), shape L x 2 x 2 (endpoint, xy), with scores sqrt(length), sorted by
decreasing score.
"""

from __future__ import annotations

import logging
import math
import warnings
from dataclasses import asdict, dataclass

import cv2
import numpy as np
import torch
import torch.nn.functional as F

from ..config import check_types, config_from_dict
from ..image import rgb_to_grey, to_float_rgb, to_grey_uint8
from ._lsd_core import df_field, grow_segments, pseudo_order

logger = logging.getLogger(__name__)


@dataclass(frozen=True)
class LineConfig:
    """Options of ``detect_lines``; unknown names raise an error listing these."""

    # shared
    ang_th: float = 22.5  # angle tolerance, degrees
    density_th: float = 0.7
    log_eps: float = 0.0
    min_length: float = 0.0  # pixels, original image
    max_lines: int | None = None
    max_side: int = 4096  # larger images are resized (with a warning)
    # classical
    scale: float = 0.8
    sigma_scale: float = 0.6
    quant: float = 2.0
    n_bins: int = 1024
    refine: str = "std"  # "none" | "std" (OpenCV default) | "adv" (+ NFA validation)
    # distance-field mode
    df_radius: float = 5.0
    # angle undefined where D > df_max_distance. The paper uses 2 px; 1.5 px measured (learned
    # DF, boat + graf at 800 px) as repeatable (rep@3 0.833 vs 0.831), better localised
    # (0.59 vs 0.63 px) and 1.5x faster (pipelines/benchmark_extraction.py)
    df_max_distance: float = 1.5
    df_seed_stride: int = 2
    df_seed_fraction: float = 0.2
    df_sigma: float = 0.8
    df_min_gradient: float = 1.0  # image gradient (0-255 scale) below which angle is undefined
    df_validate: bool = True  # NFA test in DF mode

    def __post_init__(self):
        check_types(self)
        if self.refine not in ("none", "std", "adv"):
            raise ValueError(f"refine must be 'none', 'std' or 'adv', got {self.refine!r}.")
        if not 0 < self.ang_th < 180:
            raise ValueError(f"ang_th must be in (0, 180) degrees, got {self.ang_th}.")
        if self.scale <= 0 or self.df_seed_stride < 1 or not 0 < self.df_seed_fraction <= 1:
            raise ValueError("scale must be > 0, df_seed_stride >= 1, df_seed_fraction in (0, 1].")
        if not 0 <= self.min_length < float("inf"):  # NaN too
            raise ValueError(f"min_length must be a finite number of pixels >= 0, got {self.min_length}.")
        if self.max_lines is not None and self.max_lines < 0:
            raise ValueError(f"max_lines must be >= 0 or None, got {self.max_lines}.")

    @classmethod
    def from_dict(cls, options: dict) -> LineConfig:
        return config_from_dict(cls, options, "line")

    def to_dict(self) -> dict:
        return asdict(self)


def _empty() -> tuple[np.ndarray, np.ndarray]:
    return np.zeros((0, 2, 2), np.float32), np.zeros((0,), np.float32)


def _finish(raw: np.ndarray, to_px, conf: LineConfig) -> tuple[np.ndarray, np.ndarray]:
    if len(raw) == 0:
        return _empty()
    lines = to_px(raw[:, :4].reshape(-1, 2, 2)).astype(np.float32)
    length = np.linalg.norm(lines[:, 1] - lines[:, 0], axis=-1)
    keep = length >= max(conf.min_length, 1e-6)
    lines, length = lines[keep], length[keep]
    order = np.argsort(-length, kind="stable")
    if conf.max_lines is not None:
        order = order[: conf.max_lines]
    return lines[order], np.sqrt(length[order]).astype(np.float32)


_COMPILED = False


def _announce_compilation() -> None:
    global _COMPILED
    if _COMPILED:
        return
    _COMPILED = True
    from ..runtime import numba_cache_is_warm

    if not numba_cache_is_warm(grow_segments):
        logger.info(
            "First run: compiling plloc's line detector (numba, 15-40 s on 2 cores); "
            "the result is cached for later runs."
        )


def _run_core(modgrad, uc, us, seeds, conf: LineConfig, refine: bool, validate: bool, size_hw):
    _announce_compilation()
    prec = math.pi * conf.ang_th / 180.0
    p = conf.ang_th / 180.0
    h, w = size_hw
    log_nt = 2.5 * (math.log10(w) + math.log10(h)) + math.log10(11.0)
    min_reg = int(-log_nt / math.log10(p))
    return grow_segments(
        np.ascontiguousarray(modgrad, np.float32),
        np.ascontiguousarray(uc, np.float32),
        np.ascontiguousarray(us, np.float32),
        np.ascontiguousarray(seeds, np.int64),
        prec,
        p,
        log_nt,
        min_reg,
        conf.density_th,
        refine,
        validate,
        conf.log_eps,
    )


def _unit_field(gx, gy, undefined):
    """Level-line unit vectors: the angle atan2(gx, -gy) as (cos, sin), 0 where undefined.

    Works on numpy arrays and on tensors (on their device).
    """
    if isinstance(gx, np.ndarray):
        inv = np.where(undefined, 0.0, 1.0 / np.sqrt(np.maximum(gx * gx + gy * gy, 1e-12)))
        return (-gy * inv).astype(np.float32), (gx * inv).astype(np.float32)
    inv = torch.rsqrt((gx * gx + gy * gy).clamp_min(1e-12)).masked_fill_(undefined, 0.0)
    return -gy * inv, gx * inv


def classical_level_lines(grey: np.ndarray, conf: LineConfig):
    """LSD's level-line field of a uint8 image: (scaled image, modgrad, cos, sin).

    As OpenCV: Gaussian blur + resize of the uint8 image, integer 2x2 gradient with
    norm sqrt((gx^2 + gy^2) / 4), angle undefined where norm <= quant / sin(ang_th)
    and on the last row and column.
    """
    img = grey
    if conf.scale != 1:
        sigma = conf.sigma_scale / conf.scale if conf.scale < 1 else conf.sigma_scale
        half = int(math.ceil(sigma * math.sqrt(2 * 3 * math.log(10.0))))
        img = cv2.GaussianBlur(grey, (2 * half + 1, 2 * half + 1), sigma)
        img = cv2.resize(img, None, fx=conf.scale, fy=conf.scale, interpolation=cv2.INTER_LINEAR_EXACT)
    a = img.astype(np.int32)
    h, w = a.shape
    da = a[1:, 1:] - a[:-1, :-1]
    bc = a[:-1, 1:] - a[1:, :-1]
    gx, gy = (da + bc).astype(np.float64), (da - bc).astype(np.float64)
    norm = np.sqrt((gx * gx + gy * gy) / 4.0)
    rho = conf.quant / math.sin(math.pi * conf.ang_th / 180.0)
    modgrad = np.zeros((h, w), np.float32)
    uc = np.zeros((h, w), np.float32)
    us = np.zeros((h, w), np.float32)
    modgrad[:-1, :-1] = norm
    uc[:-1, :-1], us[:-1, :-1] = _unit_field(gx, gy, norm <= rho)
    return img, modgrad, uc, us


def _classical(grey: np.ndarray, conf: LineConfig):
    h0, w0 = grey.shape
    img, modgrad, uc, us = classical_level_lines(grey, conf)
    h, w = img.shape
    if h < 2 or w < 2:
        return _empty()
    seeds = pseudo_order(modgrad, uc, us, conf.n_bins)
    raw = _run_core(modgrad, uc, us, seeds, conf, conf.refine != "none", conf.refine == "adv", (h, w))
    sx, sy = w0 / w, h0 / h

    def to_px(pts):  # 2x2 gradient at index i sits at COLMAP i + 1 of the scaled grid
        return (pts + 1.0) * np.array([sx, sy])

    return _finish(raw, to_px, conf)


def _gaussian_blur(x: torch.Tensor, sigma: float) -> torch.Tensor:
    """Separable Gaussian blur of an H x W tensor, replicate borders.

    A sum of shifted slices: for a one-channel image this is ~20x faster on the CPU
    than ``conv2d`` with a 1-channel kernel, and it runs on any device.
    """
    if sigma <= 0:
        return x
    k = _gaussian_taps(sigma).tolist()
    half = len(k) // 2
    h, w = x.shape
    xp = F.pad(x[None, None], (half, half, 0, 0), mode="replicate")[0, 0]
    out = sum(k[i] * xp[:, i : i + w] for i in range(2 * half + 1))
    yp = F.pad(out[None, None], (0, 0, half, half), mode="replicate")[0, 0]
    return sum(k[i] * yp[i : i + h] for i in range(2 * half + 1))


def df_level_lines(grey: torch.Tensor, distance_field: torch.Tensor, conf: LineConfig):
    """Tensor ops of the fast LSD, on the inputs' device.

    Args:
        grey: H x W float grey image in [0, 255].
        distance_field: H x W distance to the nearest line in pixels.

    Returns:
        modgrad, cos, sin of the level-line angle ((H-1) x (W-1), aligned with the 2x2
        gradient grid, whose index i lies at COLMAP coordinate i + 1; cos = sin = 0 where
        undefined) and seeds S x 2 (x, y) in visiting order.
    """
    r = conf.df_radius
    d = torch.nan_to_num(distance_field.float(), nan=r, posinf=r, neginf=r).clamp_(0, r)
    g = _gaussian_blur(grey.float(), conf.df_sigma)
    da = g[1:, 1:] - g[:-1, :-1]
    bc = g[:-1, 1:] - g[1:, :-1]
    gx, gy = da + bc, da - bc
    # DF at the 2x2 gradient centres
    dc = 0.25 * (d[1:, 1:] + d[:-1, :-1] + d[1:, :-1] + d[:-1, 1:])
    modgrad = (r - dc).clamp_(min=0)
    # gradient norm sqrt((gx^2 + gy^2) / 4) <= df_min_gradient
    undefined = (dc > conf.df_max_distance) | (gx * gx + gy * gy <= 4.0 * conf.df_min_gradient**2)
    uc, us = _unit_field(gx, gy, undefined)
    s = conf.df_seed_stride
    dg = dc[::s, ::s]
    k = max(int(conf.df_seed_fraction * dg.numel()), 1)
    vals = dg.masked_fill(undefined[::s, ::s], float("inf")).reshape(-1)
    top = torch.topk(vals, min(k, vals.numel()), largest=False, sorted=True)
    idx = top.indices[torch.isfinite(top.values)]
    gw = dg.shape[1]
    seeds = torch.stack([(idx % gw) * s, (idx // gw) * s], dim=1)
    return modgrad, uc, us, seeds


def _gaussian_taps(sigma: float) -> np.ndarray:
    if sigma <= 0:
        return np.ones(1, np.float32)
    half = max(int(math.ceil(3 * sigma)), 1)
    t = np.arange(-half, half + 1, dtype=np.float64)
    k = np.exp(-0.5 * (t / sigma) ** 2)
    return (k / k.sum()).astype(np.float32)


def df_level_lines_cpu(grey: np.ndarray, distance_field: np.ndarray, conf: LineConfig):
    """``df_level_lines`` for CPU inputs as one fused numba pass (same field; seeds
    ordered by DF up to 1/4096 of ``df_max_distance``): no intermediate tensors."""
    taps = _gaussian_taps(conf.df_sigma)
    g = np.ascontiguousarray(grey, np.float32)
    if len(taps) > 1:  # the same separable kernel and replicate border as the tensor path
        g = cv2.sepFilter2D(g, cv2.CV_32F, taps, taps, borderType=cv2.BORDER_REPLICATE)
    return df_field(
        g,
        np.ascontiguousarray(distance_field, np.float32),
        np.ones(1, np.float32),
        float(conf.df_radius),
        float(conf.df_max_distance),
        float(conf.df_min_gradient),
        int(conf.df_seed_stride),
        float(conf.df_seed_fraction),
        4096,
    )


def _df_mode(grey: torch.Tensor, distance_field: torch.Tensor, conf: LineConfig):
    h, w = grey.shape
    if h < 3 or w < 3:
        return _empty()
    if grey.device.type == "cpu" and distance_field.device.type == "cpu":
        modgrad, uc, us, seeds = df_level_lines_cpu(grey.numpy(), distance_field.float().numpy(), conf)
    else:  # tensor ops on the model's device; only the growing runs on the CPU
        modgrad, uc, us, seeds = (t.cpu().numpy() for t in df_level_lines(grey, distance_field, conf))
    raw = _run_core(
        modgrad,
        uc,
        us,
        seeds,
        conf,
        conf.refine != "none",
        conf.df_validate,
        (h, w),
    )
    return _finish(raw, lambda pts: pts + 1.0, conf)


def distance_field_from_segments(
    shape: tuple[int, int], segments: np.ndarray, radius: float = 5.0
) -> np.ndarray:
    """Distance (px) of every pixel centre to the nearest of the segments, clipped at radius.

    Args:
        shape: (H, W) of the image.
        segments: L x 2 x 2 endpoints (x, y) in integer-centre pixels (OpenCV's convention;
            subtract 0.5 from plloc's COLMAP coordinates).

    Returns:
        H x W float32 in [0, radius], rasterised with 1-px lines and an L2 distance transform.
    """
    mask = np.full(shape, 255, np.uint8)
    for seg in np.asarray(segments, np.float64).reshape(-1, 2, 2):
        a, b = (tuple(int(v) for v in np.round(p)) for p in seg)
        cv2.line(mask, a, b, 0, 1)
    return np.minimum(cv2.distanceTransform(mask, cv2.DIST_L2, 5), radius).astype(np.float32)


def detect_lines(
    image: np.ndarray | torch.Tensor,
    distance_field: np.ndarray | torch.Tensor | None = None,
    **options,
) -> tuple[np.ndarray, np.ndarray]:
    """Detect line segments.

    Args:
        image: H x W or H x W x 3 (RGB) array (uint8, uint16 or float in [0, 1]) or tensor.
        distance_field: optional H x W distance-to-line map in pixels (the network's DF
            head output); given, the paper's fast LSD runs on its device; absent, the
            classical LSD runs on the image.
        **options: fields of ``LineConfig``. Filters: ``min_length`` (px, default 0: every
            segment is kept) and ``max_lines`` (the longest; default: all).

    Returns:
        lines: L x 2 x 2 float32 endpoints (x, y), COLMAP pixel convention (centre of the
            top-left pixel at (0.5, 0.5)).
        scores: L float32, sqrt of the length in pixels; lines sorted by decreasing score.

    ``Extractor.extract`` runs this with ``min_length=ExtractorConfig.min_line_length``
    (15 px of the original image) and ``max_lines=3000``, so ``f.lines`` holds fewer
    segments than a call with the defaults on the same image and distance field (which
    also keeps the many short ones); pass ``min_length=15`` to compare like with like.
    """
    conf = LineConfig.from_dict(options)
    if distance_field is None:
        grey = to_grey_uint8(image)
        h, w = grey.shape
        if min(h, w) < 2 or grey.max() == grey.min():
            return _empty()
        s = 1.0
        if max(h, w) > conf.max_side:
            s = conf.max_side / max(h, w)
            warnings.warn(
                f"Image of {w}x{h} px resized by {s:.3f} for line detection (max_side).", stacklevel=2
            )
            grey = cv2.resize(grey, None, fx=s, fy=s, interpolation=cv2.INTER_AREA)
        lines, scores = _classical(grey, conf)
        if s != 1.0:
            lines = (lines * np.array([w / grey.shape[1], h / grey.shape[0]])).astype(np.float32)
        return lines, scores

    df = torch.as_tensor(distance_field)
    if df.ndim == 4 and df.shape[:2] == (1, 1):
        df = df[0, 0]
    if df.ndim == 3 and df.shape[0] == 1:
        df = df[0]
    if isinstance(image, torch.Tensor) and image.ndim == 2 and image.dtype.is_floating_point:
        grey = image.to(df.device, torch.float32) * 255.0
    else:
        grey = rgb_to_grey(to_float_rgb(image)).to(df.device)
    if df.shape != grey.shape:
        raise ValueError(
            f"distance_field has shape {tuple(df.shape)} but the image is {tuple(grey.shape)}: "
            "pass the DF at the image's resolution."
        )
    h, w = grey.shape
    s = 1.0
    if max(h, w) > conf.max_side:
        s = conf.max_side / max(h, w)
        warnings.warn(f"Image of {w}x{h} px resized by {s:.3f} for line detection (max_side).", stacklevel=2)
        size = (max(int(round(h * s)), 1), max(int(round(w * s)), 1))
        grey = F.interpolate(grey[None, None], size=size, mode="area")[0, 0]
        df = F.interpolate(df[None, None].float(), size=size, mode="area")[0, 0] * s
    lines, scores = _df_mode(grey, df, conf)
    if s != 1.0:
        lines = (lines * np.array([w / grey.shape[1], h / grey.shape[0]])).astype(np.float32)
    return lines, scores
