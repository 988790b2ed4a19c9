"""Feature files (HDF5). This module is the only one that touches h5py.

features.h5 layout (schema 1):
* root attributes: ``schema_version`` (int), ``plloc_version`` (str), ``config`` (JSON);
* one group per image, named by its path relative to the image folder (``/`` nests
  groups), with datasets ``keypoints`` (N x 2 float32), ``keypoint_scores`` (N),
  ``descriptors`` (N x 128 float32, L2-normalised), ``lines`` (L x 2 x 2 float32),
  ``line_scores`` (L), ``line_descriptors`` (L x 2 x 128) and attribute ``image_size``
  (w, h). A group is complete once its ``complete`` attribute is set.
Coordinates: original-image pixels, COLMAP convention (top-left pixel centre (0.5, 0.5)).
"""

from __future__ import annotations

import json
from pathlib import Path

import h5py
import numpy as np

from . import __version__
from .types import FEATURE_FIELDS, Features

SCHEMA_VERSION = 1


def write_features(h5: h5py.File, name: str, feats: Features) -> None:
    """Write (or replace) one image's features into an open file."""
    if name in h5:
        del h5[name]
    grp = h5.create_group(name)
    for key in FEATURE_FIELDS:
        grp.create_dataset(key, data=np.ascontiguousarray(getattr(feats, key)))
    grp.attrs["image_size"] = np.asarray(feats.image_size, np.int64)
    grp.attrs["complete"] = True


def _group(h5: h5py.File, name: str, path) -> h5py.Group:
    if name not in h5 or not isinstance(h5[name], h5py.Group) or "keypoints" not in h5[name]:
        names = list_images(h5)
        hint = f" It holds {len(names)} images, e.g. {names[:3]}." if names else " It holds no image."
        raise KeyError(f"No features for image '{name}' in {path}.{hint}")
    return h5[name]


def read_features_from(h5: h5py.File, name: str) -> Features:
    grp = _group(h5, name, h5.filename)
    data = {key: grp[key][()] for key in FEATURE_FIELDS}
    w, h = (int(v) for v in grp.attrs["image_size"])
    return Features(**data, image_size=(w, h))


def read_features(path: str | Path, name: str) -> Features:
    """Read one image's features from a features.h5 file."""
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"Features file not found: {path}. Run `plloc extract` first.")
    with h5py.File(path, "r") as h5:
        return read_features_from(h5, name)


def list_images(h5: h5py.File) -> list[str]:
    """Names of the complete image groups in an open features file."""
    names: list[str] = []

    def visit(name, obj):
        if isinstance(obj, h5py.Group) and obj.attrs.get("complete", False):
            names.append(name)

    h5.visititems(visit)
    return sorted(names)


def write_header(h5: h5py.File, config: dict) -> None:
    h5.attrs["schema_version"] = SCHEMA_VERSION
    h5.attrs["plloc_version"] = __version__
    h5.attrs["config"] = json.dumps(config, sort_keys=True)


def read_config(h5: h5py.File) -> dict | None:
    raw = h5.attrs.get("config")
    return None if raw is None else json.loads(raw)
