"""Extraction stage: a folder of images -> features.h5 (resumable, atomic).

The output is built in ``<output>.partial`` and renamed onto ``output`` only when every
image is done, so a killed run never leaves a corrupt ``output``; a rerun reopens the
partial file (or the finished output) and skips images already extracted with the same
configuration.
"""

from __future__ import annotations

import logging
import os
import shutil
from pathlib import Path

import h5py
from tqdm import tqdm

from .extractor import Extractor
from .image import IMAGE_EXTENSIONS, read_image
from .io import list_images, read_config, write_features, write_header

logger = logging.getLogger(__name__)


def list_image_files(image_dir: str | Path) -> list[str]:
    """Image paths under ``image_dir`` (recursive), relative, with ``/`` separators."""
    root = Path(image_dir)
    if not root.is_dir():
        raise FileNotFoundError(f"Image folder not found: {root}.")
    names = sorted(
        p.relative_to(root).as_posix()
        for p in root.rglob("*")
        if p.is_file() and p.suffix.lower() in IMAGE_EXTENSIONS
    )
    if not names:
        raise ValueError(f"No images ({', '.join(IMAGE_EXTENSIONS)}) found under {root}.")
    return names


def _try_open(partial: Path) -> h5py.File | None:
    try:
        return h5py.File(partial, "a")
    except OSError:
        logger.warning("Discarding unreadable partial file %s (killed mid-write).", partial)
        partial.unlink()
        return None


def _open_resumable(output: Path, partial: Path, config: dict, overwrite: bool) -> h5py.File:
    """Open the file to append to: the partial file of a killed run, else a copy of the
    finished output, else a new file."""
    if overwrite:
        partial.unlink(missing_ok=True)
    h5 = _try_open(partial) if partial.exists() else None
    if h5 is None and output.exists() and not overwrite:
        shutil.copyfile(output, partial)
        h5 = _try_open(partial)
    if h5 is not None:
        stored = read_config(h5)
        if stored is not None and stored != config:
            h5.close()
            partial.unlink()
            raise ValueError(
                f"{output} was written with a different configuration; pass --overwrite "
                f"(overwrite=True) to recompute it, or choose another output.\n"
                f"stored: {stored}\ncurrent: {config}"
            )
        return h5
    h5 = h5py.File(partial, "w")
    write_header(h5, config)
    return h5


def run(
    extractor: Extractor,
    image_dir: str | Path,
    output: str | Path,
    names: list[str] | None = None,
    overwrite: bool = False,
    weights_id: str = "default",
) -> Path:
    """Extract features of every image under ``image_dir`` into ``output``.

    Args:
        extractor: a loaded model (``plloc.load_model``).
        image_dir: folder searched recursively for images.
        output: the features.h5 path (layout in ``plloc.io``).
        names: relative image paths to extract (default: all images found).
        overwrite: recompute everything instead of resuming.
        weights_id: identifies the weights in the stored config (reuse is refused when
            the config differs).

    Returns:
        ``output``.
    """
    image_dir, output = Path(image_dir), Path(output)
    names = list_image_files(image_dir) if names is None else names
    output.parent.mkdir(parents=True, exist_ok=True)
    partial = output.with_name(output.name + ".partial")
    config = {**extractor.describe(), "weights": weights_id}
    h5 = _open_resumable(output, partial, config, overwrite)
    failed = []
    try:
        done = set(list_images(h5))
        todo = [n for n in names if n not in done]
        logger.info("Extracting %d images (%d already done) into %s", len(todo), len(done), output)
        for name in tqdm(todo, desc="extract", unit="img", disable=not todo):
            try:
                image = read_image(image_dir / name)
            except (FileNotFoundError, ValueError) as e:
                logger.warning("Skipping %s: %s", name, e)
                failed.append(name)
                continue
            write_features(h5, name, extractor.extract(image))
            h5.flush()
    finally:
        h5.close()
    os.replace(partial, output)
    if failed:
        logger.warning("%d image(s) could not be read: %s", len(failed), failed[:5])
    return output
