"""Feature cache shared by every output folder: extract an image once.

``plloc triangulate`` / ``reconstruct`` / ``extract`` into a new folder would extract every
image again; with the cache they copy the features of an image already extracted with the
same weights and options from any earlier run. The cache is content-addressed: an entry is
found by the digest of

* the sha256 of the image file's bytes,
* the sha256 of the network's weights,
* a digest of the extraction options (``Extractor.describe()``: extractor and line options,
  resolved NMS radius, arithmetic, device) and of the code that computes features (the
  sha256 of plloc's extraction modules and the versions of torch, numpy, OpenCV, numba),

and the entry records that identity (compared again on read) and the digest of its arrays
(a damaged entry is recomputed), so nothing is reused that the current inputs would not
produce. Renaming or moving an image, or writing into another folder, still hits.

Where: ``$PLLOC_FEATURE_CACHE`` if set, else ``<plloc cache>/features``
(``plloc.runtime.cache_dir()``: ``$PLLOC_CACHE_DIR``, ``$XDG_CACHE_HOME/plloc`` or
``~/.cache/plloc``). One small HDF5 file per image (about 4 MB for 2048 keypoints and 3000
lines); delete the folder to reclaim the space. Off with ``--no-cache`` (``cache=False``).
"""

from __future__ import annotations

import functools
import importlib
import logging
import os
import pkgutil
from pathlib import Path

import numpy as np

from .io import code_identity, digest, features_digest, read_arrays_file, validate_features, write_arrays
from .types import FEATURE_FIELDS, Features

logger = logging.getLogger(__name__)

CACHE_ENV = "PLLOC_FEATURE_CACHE"
CACHE_VERSION = 1


def feature_cache_dir() -> Path:
    """The feature cache folder (``$PLLOC_FEATURE_CACHE``, else ``cache_dir()/features``)."""
    if os.environ.get(CACHE_ENV):
        return Path(os.environ[CACHE_ENV])
    from .runtime import cache_dir

    return cache_dir() / "features"


@functools.cache
def extraction_code_identity() -> dict:
    """The sha256 of plloc's modules between an image and its features (image reading,
    the network, the line detector, the extractor) and the versions of the libraries they
    run on: features computed by other code are not taken from the cache."""
    from . import extractor, image, models, types
    from .lines import _lsd_core, detect

    mods = [extractor, image, types, detect, _lsd_core, models]
    for info in pkgutil.walk_packages(models.__path__, models.__name__ + "."):
        mods.append(importlib.import_module(info.name))
    dists = ("plloc", "torch", "numpy", "opencv-python-headless", "opencv-python", "numba")
    return code_identity(sorted(mods, key=lambda m: m.__name__), dists)


class FeatureCache:
    """The cache entries of one extractor (``identity``: ``plloc.extract.features_identity``).

    ``get(image_sha256)`` returns the cached ``Features`` or None; ``put(image_sha256, f)``
    stores them. Both are best effort: an unreadable or unwritable cache is a miss, never
    an error.
    """

    def __init__(self, identity: dict, root: str | Path | None = None):
        self.root = Path(root) if root is not None else feature_cache_dir()
        self.weights_sha256 = str(identity.get("weights_sha256", ""))
        self.options = digest({"identity": identity, "code": extraction_code_identity()})
        self.hits = self.misses = 0

    def entry_identity(self, image_sha256: str) -> dict:
        return {
            "plloc_feature_cache": CACHE_VERSION,
            "image_sha256": image_sha256,
            "weights_sha256": self.weights_sha256,
            "options": self.options,
        }

    def path(self, image_sha256: str) -> Path:
        key = digest(self.entry_identity(image_sha256))
        return self.root / key[:2] / f"{key}.h5"

    def get(self, image_sha256: str) -> Features | None:
        path = self.path(image_sha256)
        if not path.is_file():
            self.misses += 1
            return None
        try:
            data, identity, attrs = read_arrays_file(path)
            if identity != self.entry_identity(image_sha256):
                raise ValueError("its identity is not the requested one")
            w, h = (int(v) for v in data["image_size"])
            feats = Features(**{k: data[k] for k in FEATURE_FIELDS}, image_size=(w, h))
            validate_features(feats, str(path))
            if features_digest(feats) != str(attrs.get("features_digest")):
                raise ValueError("its arrays do not match their digest")
        except (OSError, ValueError, KeyError, TypeError) as e:
            logger.warning("Ignoring the damaged feature cache entry %s (%s); extracting again.", path, e)
            self.misses += 1
            return None
        self.hits += 1
        return feats

    def put(self, image_sha256: str, feats: Features) -> None:
        if not image_sha256:
            return
        path = self.path(image_sha256)
        arrays = {k: np.ascontiguousarray(getattr(feats, k)) for k in FEATURE_FIELDS}
        arrays["image_size"] = np.asarray(feats.image_size, np.int64)
        try:
            write_arrays(
                path,
                arrays,
                self.entry_identity(image_sha256),
                features_digest=features_digest(feats),
            )
        except OSError as e:  # a read-only or full disk: the run goes on without the cache
            logger.warning("Cannot write the feature cache entry %s (%s).", path, e)
