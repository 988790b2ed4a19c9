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


# ---- array caches (training pseudo ground truth) ----------------------------------
# One flat dataset per name; '/' in names is stored as '|' (HDF5 would nest groups).


def _key(name: str) -> str:
    return name.replace("/", "|")


def array_names(path: str | Path) -> list[str]:
    """Names of the complete arrays in an array cache file."""
    try:
        with h5py.File(path, "r") as h5:
            return [k.replace("|", "/") for k in h5 if h5[k].attrs.get("complete", False)]
    except OSError:
        return []  # unreadable (killed mid-write): treated as empty, rebuilt


def append_array(path: str | Path, name: str, array: np.ndarray, attrs: dict | None = None) -> None:
    """Add one array to a cache file (created if needed); marked complete last."""
    try:
        h5 = h5py.File(path, "a")
    except OSError:
        Path(path).unlink()  # corrupt partial file from a killed run
        h5 = h5py.File(path, "a")
    with h5:
        key = _key(name)
        if key in h5:
            del h5[key]
        ds = h5.create_dataset(key, data=array, compression="gzip", compression_opts=1)
        for k, v in (attrs or {}).items():
            ds.attrs[k] = v
        ds.attrs["complete"] = True


def read_arrays(path: str | Path) -> dict[str, np.ndarray]:
    """All complete arrays of a cache file."""
    with h5py.File(path, "r") as h5:
        return {k.replace("|", "/"): h5[k][()] for k in h5 if h5[k].attrs.get("complete", False)}


# ---- matches.h5 -----------------------------------------------------------------------
# matches.h5 layout (schema 1): root attributes as features.h5 (schema_version,
# plloc_version, config JSON); one group per pair at "<name0>/<name1>" where each name
# has '/' replaced by '|' (so every pair is exactly two levels deep); datasets
# point_matches (K x 2 int32: index into name0's keypoints, into name1's), point_scores
# (K float32), line_matches (M x 2 int32), line_scores (M float32), line_flips (M bool:
# endpoint 0 of name0's line corresponds to endpoint 1 of name1's); attribute complete.
MATCH_FIELDS = ("point_matches", "point_scores", "line_matches", "line_scores", "line_flips")


def pair_key(name0: str, name1: str) -> str:
    return f"{_key(name0)}/{_key(name1)}"


def write_matches(h5: h5py.File, name0: str, name1: str, matches: dict[str, np.ndarray]) -> None:
    key = pair_key(name0, name1)
    if key in h5:
        del h5[key]
    grp = h5.create_group(key)
    for f in MATCH_FIELDS:
        grp.create_dataset(f, data=np.ascontiguousarray(matches[f]))
    grp.attrs["complete"] = True


def list_pairs(h5: h5py.File) -> list[tuple[str, str]]:
    """Complete pairs in an open matches file."""
    out = []
    for a in h5:
        if not isinstance(h5[a], h5py.Group):
            continue
        for b in h5[a]:
            if h5[a][b].attrs.get("complete", False):
                out.append((a.replace("|", "/"), b.replace("|", "/")))
    return out


def read_matches(path: str | Path, name0: str, name1: str) -> dict[str, np.ndarray]:
    """Matches of a pair; also finds the pair stored as (name1, name0) and swaps it
    (columns swapped, flips unchanged)."""
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"Matches file not found: {path}. Run `plloc match` first.")
    with h5py.File(path, "r") as h5:
        for a, b, swap in ((name0, name1, False), (name1, name0, True)):
            key = pair_key(a, b)
            if key in h5 and h5[key].attrs.get("complete", False):
                out = {f: h5[key][f][()] for f in MATCH_FIELDS}
                if swap:
                    out["point_matches"] = out["point_matches"][:, ::-1].copy()
                    out["line_matches"] = out["line_matches"][:, ::-1].copy()
                return out
    raise KeyError(f"No matches for the pair ({name0}, {name1}) in {path}.")
