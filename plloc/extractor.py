"""Point + line extraction with a UPAL (or ALIKED) network.

``load_model`` returns an ``Extractor``; ``Extractor.extract`` runs the network once and
derives keypoints (DKD), descriptors (SDDH), lines (fast LSD on the distance field, or
classical LSD for point-only checkpoints) and per-endpoint line descriptors from the
same feature map. All outputs are in original-image pixels, COLMAP convention (centre
of the top-left pixel at (0.5, 0.5)).

On CPUs with bf16 hardware (AVX512-BF16 or AMX) the dense network runs under
``torch.autocast`` (bf16) with channels_last memory (2.5-4x faster than fp32 on an AMX
Xeon); keypoint scores, soft-argmax and descriptor sampling stay in fp32. Elsewhere
``precision="auto"`` runs fp32 (emulated bf16 is slower than fp32); ``precision="fp32"`` or
``"bf16"`` force either.
"""

from __future__ import annotations

import contextlib
import functools
import logging
import time
import warnings
from dataclasses import asdict, dataclass, replace
from pathlib import Path

import numpy as np
import torch

from .config import (
    DEFAULT_MAX_SIDE,
    check_choice,
    check_range,
    check_types,
    check_working_side,
    config_from_dict,
    option,
)
from .image import resize_max_side, rgb_to_grey, to_float_rgb, to_grey_uint8
from .lines.detect import LineConfig, detect_lines
from .models.upal import UPAL, dkd
from .models.weights import embedded_name, load_network, state_dict_digest
from .types import Features

logger = logging.getLogger(__name__)

MIN_SIDE = 8


@dataclass(frozen=True)
class ExtractorConfig:
    """Extraction options (the CLI's flags and defaults are built from these fields)."""

    max_keypoints: int = option(2048, "keypoints kept per image (highest scores)")
    max_lines: int = option(3000, "line segments kept per image (longest)")
    resize: int | None = option(
        None, "long side (px) the network sees; outputs stay in original pixels (default: full size)"
    )
    max_side: int = option(
        DEFAULT_MAX_SIDE, "larger images are resized to this long side (the working resolution, plloc.config)"
    )
    nms_radius: int | None = option(None, "keypoint NMS radius (default 2, chosen on castle-P19)")
    detection_threshold: float = option(0.0, "minimum keypoint score")
    min_line_length: float = option(15.0, "shortest line segment kept (px, original image)")
    precision: str = option(
        "auto",
        "auto: bf16 autocast where the CPU (AVX512-BF16 / AMX) or GPU has bf16 hardware",
        choices=("auto", "fp32", "bf16"),
    )

    def __post_init__(self):
        check_types(self)
        check_choice(self.precision, ("auto", "fp32", "bf16"), "precision")
        check_range(self.max_keypoints, "max_keypoints", 0)
        check_range(self.max_lines, "max_lines", 0)
        check_working_side(self.resize, "resize", allow_none=True)
        check_working_side(self.max_side, "max_side")
        check_range(self.nms_radius, "nms_radius", 1, 16, allow_none=True)
        check_range(self.min_line_length, "min_line_length", 0.0, 1e6)
        # the score map is a sigmoid: a threshold of 1 or more keeps nothing
        check_range(self.detection_threshold, "detection_threshold", 0.0, 0.999)

    @classmethod
    def from_dict(cls, options: dict) -> ExtractorConfig:
        return config_from_dict(cls, options, "extractor")

    def to_dict(self) -> dict:
        return asdict(self)


class _Clock:
    """Milliseconds between calls, into a dict (does nothing without one)."""

    def __init__(self, out: dict | None, device: torch.device):
        self.out, self.device = out, device
        self.t = time.perf_counter()

    def __call__(self, name: str) -> None:
        if self.out is None:
            return
        if self.device.type == "cuda":
            torch.cuda.synchronize()
        now = time.perf_counter()
        self.out[name] = self.out.get(name, 0.0) + (now - self.t) * 1e3
        self.t = now


def resolve_device(device: str | torch.device = "auto") -> torch.device:
    if str(device) == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    dev = torch.device(device)
    if dev.type == "cuda" and not torch.cuda.is_available():
        raise ValueError("device='cuda' was asked for but CUDA is not available; use 'cpu' or 'auto'.")
    return dev


# The bf16 arithmetic's name in feature files. "bf16-2": since 2026-12-20 the deformable
# convolutions sample at fp32 positions (their bf16 positions had cost 0.015 of the castle-P19
# precision), so features of the first bf16 path ("bf16") are not taken for today's.
BF16_NUMERICS = "bf16-2"


def cpu_supports_bf16() -> bool:
    """Whether oneDNN can run bf16 on this CPU at all (natively or emulated on AVX-512)."""
    try:
        return bool(torch.backends.mkldnn.is_available()) and bool(
            torch.ops.mkldnn._is_mkldnn_bf16_supported()
        )
    except (AttributeError, RuntimeError):
        return False


def _cpu_flags() -> set[str]:
    try:
        with open("/proc/cpuinfo") as f:
            for line in f:
                if line.startswith("flags"):
                    return set(line.split(":", 1)[1].split())
    except OSError:
        pass
    return set()


@functools.lru_cache(maxsize=1)
def cpu_has_native_bf16() -> bool:
    """Whether the CPU computes bf16 in hardware (AVX512-BF16 or AMX-BF16).

    Without it oneDNN still runs bf16 by emulation on AVX-512, but slower than fp32
    (measured: the network at 800 x 800 took 6.3 s in emulated bf16 vs 3.7 s in fp32 on an
    AVX-512 Xeon without BF16), so ``precision="auto"`` uses bf16 only when this is true.
    """
    if not cpu_supports_bf16():
        return False
    probes = [getattr(torch.cpu, n, None) for n in ("_is_avx512_bf16_supported", "_is_amx_tile_supported")]
    probes = [p for p in probes if p is not None]
    if probes:
        try:
            return any(bool(p()) for p in probes)
        except RuntimeError:
            pass
    return bool({"avx512_bf16", "amx_bf16"} & _cpu_flags())


class Extractor:
    """A loaded network plus extraction options. Build with ``plloc.load_model``."""

    def __init__(
        self,
        net: UPAL,
        config: ExtractorConfig | None = None,
        device: str | torch.device = "auto",
        kind: str = "plloc",
        line_options: dict | None = None,
        weights_sha256: str | None = None,
        weights_file: str = "",
        spec: dict | None = None,
    ):
        self.device = resolve_device(device)
        self.kind = kind
        # what the features are a function of: the weights' content, not their file name
        self.weights_sha256 = weights_sha256 or state_dict_digest(net)
        self.weights_file = weights_file
        self.spec = spec  # how to load it again (distributed workers): load_model's arguments
        self.config = config or ExtractorConfig()
        self.line_config = LineConfig.from_dict(line_options or {})
        self.net = net.to(self.device).eval().fused()  # BN folded into the convolutions
        self.use_bf16 = self._want_bf16(self.config.precision)
        if self.device.type == "cpu":  # oneDNN's fast layout, in fp32 too (1.8x here)
            self.net = self.net.to(memory_format=torch.channels_last)

    def _want_bf16(self, precision: str) -> bool:
        if precision == "fp32":
            return False
        if self.device.type == "cuda":
            return precision == "bf16" or torch.cuda.is_bf16_supported()
        if precision == "auto":
            return cpu_has_native_bf16()
        if not cpu_supports_bf16():
            warnings.warn("This CPU has no bf16 support; running in fp32.", stacklevel=2)
            return False
        if not cpu_has_native_bf16():
            warnings.warn(
                "This CPU has no bf16 hardware (AVX512-BF16 / AMX): bf16 is emulated and slower "
                "than fp32; precision='auto' would choose fp32.",
                stacklevel=2,
            )
        return True

    @property
    def has_distance_field(self) -> bool:
        return self.net.has_distance_field

    @property
    def nms_radius(self) -> int:
        if self.config.nms_radius is not None:
            return self.config.nms_radius
        # 2 for both kinds: on castle-P19 (validation) the embedded UPAL weights gave a higher
        # epipolar precision, pose AUC and keypoint accuracy at 2 than at the spec's 3.
        return 2

    def _autocast(self):
        if not self.use_bf16:
            return contextlib.nullcontext()
        return torch.autocast(self.device.type, dtype=torch.bfloat16)

    def _network_input(self, rgb: torch.Tensor, resize: int | None):
        """(rgb resized to ``resize`` px on its long side, the network's input batch on the
        device in its memory format, the (sx, sy) scale from network pixels to input pixels)."""
        _, h0, w0 = rgb.shape
        if resize is not None and max(h0, w0) != resize:
            rgb = resize_max_side(rgb, resize)
        _, h, w = rgb.shape
        x = rgb[None].to(self.device)
        if self.device.type == "cpu":
            x = x.contiguous(memory_format=torch.channels_last)
        return rgb, x, (w0 / w, h0 / h)

    @torch.inference_mode()
    def extract(
        self,
        image: np.ndarray | torch.Tensor | str | Path,
        max_keypoints: int | None = None,
        max_lines: int | None = None,
        resize: int | None = None,
        timings: dict | None = None,
    ) -> Features:
        """Extract keypoints, descriptors, lines and line descriptors from one image.

        Args:
            image: an image file path (read with ``plloc.read_image``: RGB, so
                ``extract(path)`` equals ``extract(plloc.read_image(path))``), an H x W x 3
                RGB / H x W grey array (uint8, uint16, float in [0, 1]; OpenCV's
                ``cv2.imread`` gives BGR: convert it, or pass the path) or a tensor (H x W,
                3 x H x W, 1 x 3 x H x W; uint8, uint16 or float in [0, 1]). Values outside
                those ranges are refused, not clipped.
            max_keypoints, max_lines, resize: override the extractor's config.
            timings: a dict that receives the milliseconds of each stage (profiling).

        Returns:
            ``Features`` in original-image pixels, COLMAP convention: at most
            ``max_keypoints`` keypoints (highest scores, above ``detection_threshold``, NMS
            radius ``nms_radius``) and at most ``max_lines`` segments (longest first), each
            at least ``min_line_length`` px long (15 px by default; ``plloc.detect_lines``
            keeps every length unless told, so it returns more, shorter segments).
        """
        if isinstance(image, (str, Path)):
            from .image import read_image

            image = read_image(image)
        clock = _Clock(timings, self.device)
        c = self.config
        overrides = {"max_keypoints": max_keypoints, "max_lines": max_lines, "resize": resize}
        overrides = {  # (an integral float, e.g. 640.0, is the integer it spells)
            k: int(v) if isinstance(v, float) and v.is_integer() else v
            for k, v in overrides.items()
            if v is not None
        }
        if overrides:  # validated like the config (a bad value raises ValueError naming it)
            c = replace(c, **overrides)
        max_keypoints, max_lines, resize = c.max_keypoints, c.max_lines, c.resize
        rgb = to_float_rgb(image)
        _, h0, w0 = rgb.shape
        if min(h0, w0) < MIN_SIDE:
            warnings.warn(
                f"Image of {w0}x{h0} px is too small to extract features (< {MIN_SIDE} px).", stacklevel=3
            )
            return Features.empty((w0, h0))
        if resize is None and max(h0, w0) > c.max_side:
            warnings.warn(f"Image of {w0}x{h0} px is resized to {c.max_side} px (max_side).", stacklevel=3)
            resize = c.max_side
        rgb, x, (sx, sy) = self._network_input(rgb, resize)
        _, h, w = rgb.shape
        clock("image")
        with self._autocast():
            dense = self.net.forward_dense(x)
        # one image's Fn: a C x H x W map, or a fast model's lazily sampled one (LazyFeatures)
        feats = dense.features[0] if isinstance(dense.features, torch.Tensor) else dense.features
        heat = dense.heatmap[0].float()
        clock("network")

        kpts, scores, _ = dkd(heat, max_keypoints, self.nms_radius, c.detection_threshold)
        clock("dkd")

        df = dense.distance_field
        line_conf = replace(self.line_config, min_length=c.min_line_length / max(sx, sy), max_lines=max_lines)
        if df is not None:
            grey = rgb_to_grey(rgb).to(self.device)
            lines, lscores = detect_lines(grey / 255.0, df[0, 0], **line_conf.to_dict())
        else:
            lines, lscores = detect_lines(to_grey_uint8(rgb), **line_conf.to_dict())
        clock("lines")
        if max_lines == 0:
            lines, lscores = lines[:0], lscores[:0]
        ends = torch.from_numpy(lines.reshape(-1, 2)).to(self.device) - 0.5
        ends[:, 0].clamp_(0, w - 1)
        ends[:, 1].clamp_(0, h - 1)
        # one SDDH pass for keypoints and line endpoints (each point is described alone)
        all_desc = self.net.descriptor_branch(feats, torch.cat([kpts.float(), ends.float()]))
        desc, ldesc = all_desc[: len(kpts)], all_desc[len(kpts) :].view(len(lines), 2, all_desc.shape[1])
        clock("descriptors")

        scale = np.array([sx, sy], np.float32)
        out = Features(
            keypoints=((kpts.cpu().numpy() + 0.5) * scale).astype(np.float32),
            keypoint_scores=scores.cpu().numpy().astype(np.float32),
            descriptors=desc.cpu().numpy().astype(np.float32),
            lines=(lines * scale).astype(np.float32),
            line_scores=lscores.astype(np.float32),
            line_descriptors=ldesc.cpu().numpy().astype(np.float32),
            image_size=(w0, h0),
            distance_field=None if df is None else df[0, 0].cpu().numpy().astype(np.float32),
        )
        clock("outputs")
        return out

    def describe(self) -> dict:
        """What produced the features (stored in feature files)."""
        return {
            "kind": self.kind,
            "extractor": self.config.to_dict(),
            "nms_radius": self.nms_radius,  # the resolved default, so a changed default is seen
            # the resolved arithmetic: precision="auto" is bf16 on one CPU and fp32 on another,
            # and their features differ (so do a GPU's): a cache from the other is not reused
            "numerics": BF16_NUMERICS if self.use_bf16 else "fp32",
            "device": self.device.type,
            "lines": self.line_config.to_dict(),
            "distance_field": self.has_distance_field,
            "weights_sha256": self.weights_sha256,
        }


def load_model(
    weights: str | Path | None = None,
    device: str | torch.device = "auto",
    **options,
) -> Extractor:
    """Load a point-line model ready for ``.extract``.

    Args:
        weights: a plloc checkpoint, the official ``upal.tar`` or an ALIKED ``.pth``, or
            an embedded model: None / "default" (the default, today "upal"), "upal" (the
            paper's architecture) or "fast" (the same keypoints and descriptors with a
            distance-field head of 21x fewer multiply-adds; a file of such a name: "./fast").
        device: "auto" (CUDA when available), "cpu" or "cuda".
        **options: ``ExtractorConfig`` fields (max_keypoints, resize, precision, ...);
            ``line_options`` (a dict of ``LineConfig`` fields) tunes the line detector.
    """
    line_options = options.pop("line_options", None)
    config = ExtractorConfig.from_dict(options)
    net, kind, _, sha = load_network(weights, with_sha256=True)
    embedded = embedded_name(weights)
    if embedded is None:
        name = Path(weights).name
    else:  # "embedded" for the paper's model (the name feature files have always recorded)
        name = "embedded" if embedded == "upal" else f"embedded:{embedded}"
    spec = {
        "weights": embedded if embedded is not None else str(Path(weights).resolve()),
        "device": str(device),
        "options": {**config.to_dict(), "line_options": line_options},
    }
    return Extractor(
        net,
        config,
        device=device,
        kind=kind,
        line_options=line_options,
        weights_sha256=sha,
        weights_file=name,
        spec=spec,
    )
