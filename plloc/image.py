"""Image reading and normalisation shared by the network and the line detector.

Accepted inputs: H x W (grey) or H x W x {1, 3, 4} numpy arrays in uint8, uint16 or
float ([0, 1]); torch tensors H x W, C x H x W or 1 x C x H x W, float in [0, 1].
Colour arrays are RGB; RGBA drops alpha. Anything else raises ``ValueError``.
"""

from __future__ import annotations

import logging
import os
from pathlib import Path

import cv2
import numpy as np
import torch

logger = logging.getLogger(__name__)

IMAGE_EXTENSIONS = (".png", ".jpg", ".jpeg", ".bmp", ".tif", ".tiff", ".ppm", ".pgm", ".webp")


def read_image(path: str | Path) -> np.ndarray:
    """Read an image file as RGB (H x W x 3) or grey (H x W), keeping its bit depth."""
    path = Path(path)
    if path.is_dir():
        raise ValueError(f"{path} is a folder; give an image file (commands that take folders say so).")
    if not path.is_file():
        raise FileNotFoundError(f"Image not found: {path}. Check the path.")
    try:
        str(path).encode("utf-8")
    except UnicodeEncodeError:  # bytes that are not UTF-8 (os.fsdecode's surrogates)
        # feature files key images by name in UTF-8 (HDF5): such a name cannot be stored
        raise ValueError(
            f"Image {repr(os.fsencode(path))[2:-1]} has a file name that is not UTF-8 (archives from Windows "
            "often hold such names): rename it, e.g. `convmv -f cp1252 -t utf-8 --notest FILE`."
        ) from None
    # bytes + imdecode, never cv2.imread(path): OpenCV crashes on some names (bytes that are
    # not UTF-8, e.g. from a Windows archive) and cannot open others (non-ASCII on Windows)
    try:
        data = np.fromfile(path, np.uint8)
    except OSError as e:
        raise ValueError(f"Cannot read image {path}: {e.strerror or e}; check its permissions.") from None
    check_image_header(data, path)
    img = cv2.imdecode(data, cv2.IMREAD_UNCHANGED) if data.size else None
    if img is None:
        raise ValueError(
            f"Cannot decode image {path}: the file is empty, truncated or not an image "
            f"OpenCV can read ({', '.join(IMAGE_EXTENSIONS)})."
        )
    if _is_truncated(path):
        # libjpeg / libpng decode a cut file into a partly grey image with only a warning
        raise ValueError(f"Image {path} is truncated (the file ends before its end marker); replace it.")
    if img.ndim == 3:
        code = cv2.COLOR_BGRA2RGBA if img.shape[2] == 4 else cv2.COLOR_BGR2RGB
        if img.shape[2] in (3, 4):
            img = cv2.cvtColor(img, code)
    return img


# The largest image decoded (pixels): 200 MP holds any phone, DSLR or medium-format photo;
# its decoded 8-bit RGB alone is 600 MB (and the float copy the network's resize starts from
# 2.4 GB), so larger files are refused before anything is allocated.
MAX_IMAGE_PIXELS = 200_000_000


def image_header_size(data: np.ndarray) -> tuple[int, int] | None:
    """(width, height) read from a PNG or JPEG header without decoding; None for other
    formats or a header that cannot be parsed."""
    b = data[:1 << 16].tobytes()
    if b[:8] == b"\x89PNG\r\n\x1a\n" and len(b) >= 24:
        return int.from_bytes(b[16:20], "big"), int.from_bytes(b[20:24], "big")
    if b[:2] != b"\xff\xd8":
        return None
    k = 2
    while k + 9 < len(b):
        if b[k] != 0xFF:
            return None
        marker = b[k + 1]
        if marker in (0xD8, 0x01) or 0xD0 <= marker <= 0xD7:  # markers without a length
            k += 2
            continue
        length = int.from_bytes(b[k + 2 : k + 4], "big")
        if 0xC0 <= marker <= 0xCF and marker not in (0xC4, 0xC8, 0xCC):  # start of frame
            return int.from_bytes(b[k + 7 : k + 9], "big"), int.from_bytes(b[k + 5 : k + 7], "big")
        k += 2 + length
    return None


def check_image_header(data: np.ndarray, path: Path) -> None:
    """Refuse, before decoding, an image larger than ``MAX_IMAGE_PIXELS``."""
    size = image_header_size(data)
    if size is not None and size[0] * size[1] > MAX_IMAGE_PIXELS:
        raise ValueError(
            f"Image {path} is {size[0]} x {size[1]} px ({size[0] * size[1] / 1e6:.0f} MP): larger than the "
            f"{MAX_IMAGE_PIXELS // 1_000_000} MP plloc decodes (its pixels alone would take "
            f"{3 * size[0] * size[1] / 1e9:.1f} GB). Downscale the file first (e.g. to 4096 px on its "
            "long side)."
        )


def _is_truncated(path: Path) -> bool:
    """JPEG files end with the EOI marker (FF D9), PNG files with an IEND chunk; a file cut
    short (an interrupted copy or download) lacks them."""
    suffix = path.suffix.lower()
    if suffix not in (".jpg", ".jpeg", ".png"):
        return False
    size = path.stat().st_size
    with open(path, "rb") as f:
        f.seek(max(size - 4096, 0))
        tail = f.read()
    if suffix == ".png":
        return b"IEND" not in tail[-64:]
    return b"\xff\xd9" not in tail


def _check_array(image: np.ndarray) -> np.ndarray:
    if image.ndim == 3 and image.shape[2] == 1:
        image = image[..., 0]
    if image.ndim == 3 and image.shape[2] == 4:
        image = image[..., :3]
    if not (image.ndim == 2 or (image.ndim == 3 and image.shape[2] == 3)):
        raise ValueError(f"Unsupported image shape {image.shape}: pass H x W (grey) or H x W x 3 (RGB).")
    if image.size == 0:
        raise ValueError(f"Empty image of shape {image.shape}.")
    return image


# Float images are in [0, 1]; bicubic / Lanczos resampling overshoots by a few percent (clamped).
# Beyond these bounds the values are on another scale: 0-255, or mean / std normalised.
FLOAT_RANGE = (-0.25, 1.25)


def _check_float_range(lo: float, hi: float, what: str) -> None:
    if lo < FLOAT_RANGE[0]:  # (first: a normalised image also reaches past 1)
        raise ValueError(
            f"{what} must be in [0, 1], got values down to {lo:g}: pass the image itself, not one "
            "normalised by a mean and standard deviation."
        )
    if hi > FLOAT_RANGE[1]:
        raise ValueError(
            f"{what} must be in [0, 1], got values up to {hi:g}: divide 8-bit values by 255 (or pass uint8)."
        )


def _check_8bit(lo: int, hi: int, what: str) -> None:
    """Integer images other than uint8 / uint16 are read as 8-bit values; refuse others."""
    if lo < 0 or hi > 255:
        raise ValueError(
            f"{what} must hold 8-bit values (0-255), got {lo}-{hi}: pass uint8, uint16 (0-65535) or "
            "float in [0, 1]."
        )


def to_float_rgb(image: np.ndarray | torch.Tensor) -> torch.Tensor:
    """Convert any accepted input to a float32 tensor 3 x H x W in [0, 1] (CPU)."""
    if isinstance(image, torch.Tensor):
        t = image.detach().to("cpu")
        if t.dtype == torch.uint8:
            t = t.float() / 255.0
        elif t.dtype == torch.uint16:
            t = t.float() / 65535.0
        elif t.dtype == torch.bool:
            t = t.float()
        elif not t.is_floating_point():  # the integer rule of arrays: 8-bit values
            if t.numel():
                _check_8bit(int(t.min()), int(t.max()), f"A {t.dtype} image tensor")
            t = t.float() / 255.0
        else:
            t = t.float()
        if t.ndim == 4:
            if t.shape[0] != 1:
                raise ValueError(f"Pass one image at a time, got a batch of shape {tuple(t.shape)}.")
            t = t[0]
        if t.ndim == 2:
            t = t[None]
        if t.ndim != 3 or t.shape[0] not in (1, 3, 4):
            raise ValueError(
                f"Unsupported tensor shape {tuple(image.shape)}: pass H x W, 3 x H x W or 1 x 3 x H x W."
            )
        t = t[:3] if t.shape[0] >= 3 else t.expand(3, -1, -1)
        if not torch.isfinite(t).all():
            raise ValueError("The image tensor holds NaN or inf values.")
        _check_float_range(float(t.min()), float(t.max()), "Float image tensors")
        return t.clamp(0, 1).contiguous()
    image = _check_array(np.asarray(image))
    if image.dtype == np.uint8:
        arr = image.astype(np.float32) / 255.0
    elif image.dtype == np.uint16:
        arr = image.astype(np.float32) / 65535.0
    elif np.issubdtype(image.dtype, np.floating):
        arr = image.astype(np.float32)
        if not np.isfinite(arr).all():
            raise ValueError("The image holds NaN or inf values.")
        _check_float_range(float(arr.min()), float(arr.max()), "Float images")
    elif image.dtype == np.bool_:
        arr = image.astype(np.float32)
    elif np.issubdtype(image.dtype, np.integer):
        _check_8bit(int(image.min()), int(image.max()), f"An {image.dtype} image")
        arr = image.astype(np.float32) / 255.0
    else:
        raise ValueError(f"Unsupported image dtype {image.dtype}.")
    t = torch.from_numpy(np.ascontiguousarray(arr))
    t = t[None].expand(3, -1, -1) if t.ndim == 2 else t.permute(2, 0, 1)
    return t.clamp(0, 1).contiguous()


def rgb_to_grey(rgb: torch.Tensor) -> torch.Tensor:
    """3 x H x W in [0, 1] -> H x W grey in [0, 255] (ITU-R 601 weights, as OpenCV)."""
    w = rgb.new_tensor([0.299, 0.587, 0.114]).view(3, 1, 1)
    return (rgb * w).sum(0) * 255.0


def to_grey_uint8(image: np.ndarray | torch.Tensor) -> np.ndarray:
    """Any accepted input -> H x W uint8 grey."""
    if isinstance(image, np.ndarray) and image.dtype == np.uint8:
        img = _check_array(image)
        if img.ndim == 2:
            return np.ascontiguousarray(img)
        return cv2.cvtColor(np.ascontiguousarray(img), cv2.COLOR_RGB2GRAY)
    grey = rgb_to_grey(to_float_rgb(image))
    return np.clip(grey.round(), 0, 255).to(torch.uint8).numpy()


def resize_max_side(image: torch.Tensor, max_side: int) -> torch.Tensor:
    """Resize a C x H x W tensor so that its longer side is ``max_side`` (area filter)."""
    c, h, w = image.shape
    s = max_side / max(h, w)
    nh, nw = max(int(round(h * s)), 1), max(int(round(w * s)), 1)
    arr = image.permute(1, 2, 0).numpy()
    interp = cv2.INTER_AREA if s < 1 else cv2.INTER_LINEAR
    out = cv2.resize(arr, (nw, nh), interpolation=interp)
    if out.ndim == 2:
        out = out[..., None]
    return torch.from_numpy(np.ascontiguousarray(out)).permute(2, 0, 1).contiguous()
