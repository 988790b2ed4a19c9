"""Extraction stage: a folder of images -> features.h5 (resumable, atomic, content-identified).

The output is built in ``<output>.partial`` and renamed onto ``output`` only when every
image is done (``plloc.io.stage_file``), so a killed run never leaves a corrupt
``output``; a rerun resumes. The file records the extractor's options and the sha256 of
its weights: reusing it with other weights or options is refused unless ``overwrite``.
Each image's features record the sha256 of the image file they came from: an image
whose content changed is extracted again.

Features are also kept in a content-addressed cache shared by every output folder
(``plloc.cache``: image sha256 + weights sha256 + options and code digest), so an image
already extracted with the same weights and options is copied, not extracted again.
"""

from __future__ import annotations

import logging
import time
import warnings
from pathlib import Path

from tqdm import tqdm

from .cache import FeatureCache
from .extractor import Extractor
from .image import IMAGE_EXTENSIONS, read_image
from .io import feature_entries, file_sha256, stage_file, storable_name, write_features
from .runtime import HeapTrimmer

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


def check_features_match_images(
    entries: dict, image_dir: str | Path, names, features, flag: str = "--images"
) -> None:
    """Refuse features extracted from other image content than the files in ``image_dir``
    (``entries``: ``plloc.io.feature_entries``; each group records the sha256 of its image
    file). Groups without that record (converted from hloc) cannot be checked and pass."""
    image_dir = Path(image_dir)
    changed = [
        n
        for n in names
        if n in entries
        and entries[n]["image_sha256"]
        and (image_dir / n).is_file()
        and entries[n]["image_sha256"] != file_sha256(image_dir / n)
    ]
    if changed:
        raise ValueError(
            f"{features} holds features of {len(changed)} image(s) whose files in {image_dir} have other "
            f"content than the images they were extracted from: {changed[:5]}. Extract these images "
            f"again (`plloc extract` resumes and re-extracts changed images) or give the right {flag}."
        )


def features_identity(extractor: Extractor) -> dict:
    """What every features file of this extractor is a function of."""
    return {"stage": "features", **extractor.describe()}


def run(
    extractor: Extractor,
    image_dir: str | Path,
    output: str | Path,
    names: list[str] | None = None,
    overwrite: bool = False,
    pool=None,
    cache: bool | str | Path = True,
    stats: dict | None = None,
) -> Path:
    """Extract features of every image under ``image_dir`` into ``output``.

    Args:
        extractor: a loaded model (``plloc.load_model``).
        image_dir: folder searched recursively for images.
        output: the features.h5 path (layout in ``plloc.io``).
        names: relative image paths to extract (default: all images found).
        overwrite: recompute everything instead of resuming.
        pool: a ``plloc.distributed.RayPool`` to fan the images out over its workers
            (the model must come from ``plloc.load_model``).
        cache: take the features of images extracted before with the same weights and
            options from the feature cache and add new ones to it (``plloc.cache``);
            a folder: use that cache folder; False: neither read nor write it.
            ``overwrite`` extracts again without reading it.
        stats: a dict that receives how many images were ``done`` already (in ``output``),
            taken from the ``cached`` features (in ``cache_seconds``), ``extracted`` (in
            ``extract_seconds``) and ``failed``.

    Returns:
        ``output``. Images that cannot be read are skipped with a warning (and retried
        by the next run).
    """
    image_dir, output = Path(image_dir), Path(output)
    names = list_image_files(image_dir) if names is None else names
    missing = [n for n in names if not (image_dir / n).is_file()]
    if missing:
        raise FileNotFoundError(f"{len(missing)} image(s) not found in {image_dir}: {missing[:5]}")
    if output.resolve() in {(image_dir / n).resolve() for n in names}:
        raise ValueError(
            f"The output {output} is one of the images to extract; give another output path (-o)."
        )
    failed = []
    identity = features_identity(extractor)
    if pool is not None and extractor.spec is None:
        raise ValueError(
            "Distributed extraction needs a model from plloc.load_model (its workers load it too)."
        )
    with stage_file(output, identity, "features", overwrite, weights_file=extractor.weights_file) as h5:
        from .shards import merge_shards

        merge_shards(h5, output, identity)  # what the workers of a killed run finished
        stored = feature_entries(h5, verify=True)  # changed / corrupt groups are redone
        sha = {n: file_sha256(image_dir / n) for n in names}
        changed = [n for n in names if n in stored and stored[n]["image_sha256"] != sha[n]]
        if changed:
            logger.warning(
                "%d image(s) changed since they were extracted; extracting them again: %s",
                len(changed),
                changed[:5],
            )
        todo = [n for n in names if n not in stored or n in changed]
        done_before = len(names) - len(todo)
        fc = None
        if cache is not False and cache is not None:
            fc = FeatureCache(identity, None if cache is True else cache)
        cached, t_cache = [], time.perf_counter()
        if fc is not None and not overwrite:
            for name in todo:
                feats = fc.get(sha[name])
                if feats is not None:
                    write_features(h5, name, feats, image_sha256=sha[name])
                    cached.append(name)
            if cached:
                h5.flush()
                todo = [n for n in todo if n not in set(cached)]
        cache_seconds = time.perf_counter() - t_cache
        logger.info(
            "Extracting %d images (%d already done) into %s; %d from the feature cache (%s)",
            len(todo),
            done_before,
            output,
            len(cached),
            fc.root if fc is not None else "off",
        )
        t_extract = time.perf_counter()
        if pool is not None and todo:
            for name in todo:  # stale groups are replaced by the workers' ones
                if name in h5:
                    del h5[name]
            pool.extract(extractor.spec, image_dir, todo, output)
            merge_shards(h5, output, identity)
            done = feature_entries(h5)
            failed = [n for n in todo if n not in done]  # unreadable: the workers skipped them
            if fc is not None:
                from .io import read_features_from

                for name in todo:
                    if name in done:
                        fc.put(sha[name], read_features_from(h5, name))
            extracted = len(todo) - len(failed)
            todo = []
        else:
            extracted = 0
        trim = HeapTrimmer(16)
        for name in tqdm(todo, desc="extract", unit="img", disable=not todo):
            trim.step()
            try:
                image = read_image(image_dir / name)
            except (FileNotFoundError, ValueError) as e:
                logger.warning("Skipping %s: %s", name, e)
                failed.append(name)
                if storable_name(name) and name in h5:  # stale features of an image that no longer reads
                    del h5[name]
                continue
            with warnings.catch_warnings(record=True) as caught:  # said with the image's name
                warnings.simplefilter("always")
                feats = extractor.extract(image)
            for w in caught:
                logger.warning("%s: %s", name, w.message)
            write_features(h5, name, feats, image_sha256=sha[name])
            h5.flush()
            extracted += 1
            if fc is not None:
                fc.put(sha[name], feats)
        if stats is not None:
            stats.update(
                done=done_before,
                cached=len(cached),
                extracted=extracted,
                extract_seconds=time.perf_counter() - t_extract,
                cache_seconds=cache_seconds,
                failed=len(failed),
            )
        if names and len(failed) == len(names):  # nothing to commit: an empty file is no result
            raise ValueError(
                f"None of the {len(names)} image(s) in {image_dir} could be read (see the warnings above); "
                "fix or replace them."
            )
    if failed:
        logger.warning("%d image(s) could not be read: %s", len(failed), failed[:5])
    return output
