"""Stage files (HDF5): layouts, identity, validation, resume and atomic commit.

This module is the only one that touches h5py. Every output a stage builds (features.h5,
matches.h5, lines.h5, the training pseudo-GT cache) goes through ``stage_file``: it is
built in ``<output>.partial`` and renamed onto ``output`` only when the stage finishes,
so a killed run never leaves a corrupt output and a rerun resumes from the partial file.

**Identity.** A stage file records, in its root attribute ``identity`` (JSON), everything
its content is a function of: the stage's options, the sha256 of the weights, the
identity of its input files. A file is reused or extended only when that record equals
the current one; otherwise the stage refuses with a message naming the flag that
recomputes it. Entries carry their own content digests: each image group of
features.h5 has ``digest`` (of its arrays) and ``image_sha256`` (of the image file it was
extracted from); each pair of matches.h5 records the digests of the two feature groups it
was matched from (``features0``, ``features1``) and of the geometry that guided it.

features.h5 layout (schema 2):
* root attributes: ``schema_version`` (2), ``plloc_version``, ``identity`` (JSON:
  extractor and line options, checkpoint kind, weights sha256), ``weights_file``;
* one group per image, named by its path relative to the image folder (``/`` nests
  groups), with datasets ``keypoints`` (N x 2 float32), ``keypoint_scores`` (N),
  ``descriptors`` (N x D float32, L2-normalised), ``lines`` (L x 2 x 2 float32),
  ``line_scores`` (L), ``line_descriptors`` (L x 2 x D) and attributes ``image_size``
  (w, h), ``digest``, ``image_sha256``, ``complete`` (set last).

matches.h5 layout (schema 2):
* root attributes as features.h5 (``identity``: matcher options and the identity digest
  of the features file);
* one group per pair at ``<name0>/<name1>``, each name escaped with ``escape_name``
  (``%`` -> ``%25``, ``/`` -> ``%2F``: injective, so ``a/b.png`` and ``a|b.png`` stay
  apart), datasets ``point_matches`` (K x 2 int32), ``point_scores`` (K float32),
  ``line_matches`` (M x 2 int32), ``line_scores`` (M), ``line_flips`` (M bool), attributes
  ``features0``, ``features1``, ``geometry`` and ``complete``.

Coordinates: original-image pixels, COLMAP convention (top-left pixel centre (0.5, 0.5)).
"""

from __future__ import annotations

import hashlib
import json
import logging
import os
import re
import shutil
import threading
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path

import h5py
import numpy as np

from . import __version__
from .types import FEATURE_FIELDS, MATCH_FIELDS, Features, Matches

logger = logging.getLogger(__name__)

SCHEMA_VERSION = 2


# ---- identity ----------------------------------------------------------------------------


def digest(obj) -> str:
    """sha256 of an object's canonical JSON (sorted keys)."""
    return hashlib.sha256(json.dumps(obj, sort_keys=True, default=str).encode()).hexdigest()


def array_digest(*arrays: np.ndarray) -> str:
    """sha256 over the dtype, shape and bytes of arrays."""
    h = hashlib.sha256()
    for a in arrays:
        a = np.ascontiguousarray(a)
        h.update(f"{a.dtype.str}{a.shape}".encode())
        h.update(a.tobytes())
    return h.hexdigest()


def file_sha256(path: str | Path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for chunk in iter(lambda: f.read(1 << 20), b""):
            h.update(chunk)
    return h.hexdigest()


def code_identity(modules, distributions=("plloc",)) -> dict:
    """What computed a cached result besides its inputs: the sha256 of the source files of
    ``modules`` and the installed versions of ``distributions`` (None when absent), so a
    result of other code is not reused."""
    import importlib.metadata as md

    def version(dist: str) -> str | None:
        try:
            return md.version(dist)
        except md.PackageNotFoundError:
            return None

    return {
        "sources": {m.__name__: file_sha256(m.__file__) for m in modules},
        "versions": {d: version(d) for d in distributions},
    }


def read_text(path: str | Path, what: str = "file") -> str:
    """A UTF-8 text file; one that is not (a binary file, another encoding) raises ValueError
    naming it and the fix."""
    path = Path(path)
    try:
        return path.read_text(encoding="utf-8")
    except UnicodeDecodeError as e:
        raise ValueError(
            f"{what.capitalize()} {path} is not UTF-8 text (byte 0x{e.object[e.start]:02x} at offset "
            f"{e.start}): give the text file it should be, saved as UTF-8."
        ) from None


def load_checkpoint(path: str | Path, what: str, fix: str) -> dict:
    """A torch checkpoint (a dict) loaded safely (``weights_only=True``): a file that is not
    one, or that holds Python objects (a malicious pickle), raises one ValueError naming
    ``what`` and ``fix`` (never torch's advice to retry with ``weights_only=False``)."""
    import torch

    from .models.weights import unreadable_checkpoint_reason

    path = Path(path)
    try:
        ckpt = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as e:  # noqa: BLE001 - torch raises many types for bad files
        why = unreadable_checkpoint_reason(path, e)[:160]
        raise ValueError(f"Cannot load {what} {path}: {why}; {fix}.") from None
    if not isinstance(ckpt, dict) or not isinstance(ckpt.get("model"), dict):
        raise ValueError(f"{what} {path} is not a plloc checkpoint (no 'model' state dict); {fix}.")
    return ckpt


class StageMismatch(ValueError):
    """A stored stage file was produced from other inputs or options than the current ones."""


# ---- opening, resuming, committing ------------------------------------------------------


def open_h5(path: str | Path, mode: str = "r") -> h5py.File:
    """Open an HDF5 file; unreadable or truncated files raise ValueError naming them."""
    path = Path(path)
    if mode == "r" and not path.is_file():
        raise FileNotFoundError(f"File not found: {path}.")
    try:
        return h5py.File(path, mode)
    except OSError as e:
        raise ValueError(
            f"Cannot read {path}: it is truncated or not an HDF5 file ({str(e).split(',')[0]}). "
            "Delete it or rerun the stage that wrote it with --overwrite."
        ) from None


def read_identity(h5: h5py.File) -> dict | None:
    raw = h5.attrs.get("identity")
    return None if raw is None else json.loads(raw)


def _describe_difference(stored: dict | None, current: dict) -> str:
    if stored is None:
        return "it records no identity (written by another tool or an older plloc)"
    keys = sorted(k for k in set(stored) | set(current) if stored.get(k) != current.get(k))
    return "differs in " + ", ".join(keys[:6]) if keys else "differs"


def check_header(h5: h5py.File, identity: dict, what: str, flag: str = "--overwrite") -> None:
    """Refuse (StageMismatch) a stage file whose schema or identity is not the current one."""
    version = h5.attrs.get("schema_version")
    if version != SCHEMA_VERSION:
        raise StageMismatch(
            f"{h5.filename} has {what} of schema {version}, this plloc writes schema {SCHEMA_VERSION}; "
            f"pass {flag} to recompute it, or choose another output."
        )
    stored = read_identity(h5)
    if stored != identity:
        raise StageMismatch(
            f"{h5.filename} holds {what} computed with other inputs or options "
            f"({_describe_difference(stored, identity)}); pass {flag} to recompute it, "
            "or choose another output."
        )


def write_header(h5: h5py.File, identity: dict, **extra) -> None:
    h5.attrs["schema_version"] = SCHEMA_VERSION
    h5.attrs["plloc_version"] = __version__
    h5.attrs["identity"] = json.dumps(identity, sort_keys=True)
    for k, v in extra.items():
        h5.attrs[k] = v


def partial_path(output: Path) -> Path:
    return output.with_name(output.name + ".partial")


_HELD_LOCKS = threading.local()  # the outputs this thread holds a lock on (re-entry)


@contextmanager
def output_lock(output: str | Path) -> Iterator[None]:
    """Hold an exclusive lock on building ``output`` (``<output>.lock``, an advisory flock):
    a second process (or thread) building the same file waits until the first is done, then
    finds its result, instead of both resuming the same partial file. Re-entrant within a
    thread. Without a lock (no fcntl, a folder where no lock file can be made, a file system
    without flock) the block runs unlocked."""
    output = Path(output).absolute()
    held = _HELD_LOCKS.__dict__.setdefault("paths", set())
    if output in held:
        yield
        return
    fd = None
    try:
        import fcntl

        output.parent.mkdir(parents=True, exist_ok=True)
        # read-only descriptor: flock needs no write access, so another user's lock file works
        fd = os.open(output.with_name(output.name + ".lock"), os.O_RDONLY | os.O_CREAT, 0o666)
    except ImportError:  # not POSIX
        pass
    except OSError as e:  # a read-only folder (e.g. a finished cache shared read-only)
        logger.debug("No lock for %s (%s).", output, e)
    if fd is not None:
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            logger.warning("Waiting for another process that is writing %s ...", output)
            fcntl.flock(fd, fcntl.LOCK_EX)
        except OSError as e:  # a file system without flock (some network mounts)
            logger.warning("Cannot lock %s (%s): do not run two processes on it at once.", output, e)
    held.add(output)
    try:
        yield
    finally:
        held.discard(output)
        if fd is not None:
            os.close(fd)  # releases the lock


def same_path(a: str | Path, b: str | Path) -> bool:
    """Whether two paths name one file (another spelling or a link included)."""
    a, b = Path(a), Path(b)
    return os.path.samefile(a, b) if a.exists() and b.exists() else a.resolve() == b.resolve()


def refuse_output_is_input(
    output: str | Path, *inputs: str | Path | None, action: str = "writing it"
) -> None:
    """ValueError when ``output`` is one of ``inputs`` (``same_path``): writing it would
    replace that input."""
    output = Path(output)
    for src in inputs:
        if src is None:
            continue
        src = Path(src)
        if same_path(output, src):
            raise ValueError(
                f"The output {output} is the input {src}: {action} would replace it. "
                "Give another output path (-o)."
            )


def _inside(path: Path, folder: Path) -> bool:
    """Whether ``path`` is ``folder`` or lies under it (links resolved)."""
    path, folder = path.resolve(), folder.resolve()
    return path == folder or folder in path.parents


def refuse_outputs_in_inputs(
    outputs: dict[str, str | Path | None],
    inputs: dict[str, str | Path | None],
    written: tuple[str, ...] = (),
) -> None:
    """The one rule of every command: an output is never one of its inputs. ValueError when an
    output (``label -> path``) is an input file or folder, or lies inside an input folder, or
    when an input lies at a name the command writes inside an output folder (``written``,
    e.g. ``model`` of a map folder)."""
    for olabel, out in outputs.items():
        if out is None:
            continue
        out = Path(out)
        for ilabel, src in inputs.items():
            if src is None:
                continue
            src = Path(src)
            if src.exists() and same_path(out, src):
                raise ValueError(
                    f"The output {out} ({olabel}) is the input {src} ({ilabel}): writing it would replace "
                    "that input. Give another output path."
                )
            if src.is_dir() and _inside(out, src):
                raise ValueError(
                    f"The output {out} ({olabel}) lies inside the input folder {src} ({ilabel}): writing "
                    f"there would change that input. Give an output outside {src}."
                )
            for name in written:
                if src.exists() and _inside(src, out / name):
                    raise ValueError(
                        f"The input {src} ({ilabel}) lies at {out / name}, which {olabel} {out} rewrites. "
                        "Give another output folder, or move the input out of it."
                    )


@contextmanager
def stage_file(
    output: str | Path, identity: dict, what: str, overwrite: bool = False, flag: str = "--overwrite", **extra
) -> Iterator[h5py.File]:
    """Open a stage output for building or resuming; commit it atomically on success.

    Resumes from ``<output>.partial`` (a killed run) or from the finished ``output``
    (copied to the partial name, so ``output`` stays whole while the stage runs); either
    is refused when its identity is not ``identity`` (unless ``overwrite``, which starts
    afresh). When the block exits normally, the partial file is renamed onto ``output``;
    when it raises, the partial file stays for the next run to resume. Another process
    building the same output waits (``output_lock``).
    """
    output = Path(output)
    if output.is_dir():
        raise ValueError(
            f"The output {output} is a folder; give a file path, e.g. {output / (what + '.h5')}."
        )
    with output_lock(output):
        partial = partial_path(output)
        output.parent.mkdir(parents=True, exist_ok=True)
        if overwrite:
            partial.unlink(missing_ok=True)
        h5 = None
        if partial.exists():
            try:
                h5 = h5py.File(partial, "a")
            except OSError:
                logger.warning("Discarding unreadable partial file %s (killed mid-write).", partial)
                partial.unlink()
        if h5 is None and output.exists() and not overwrite:
            with open_h5(output) as old:
                check_header(old, identity, what, flag)
            # copied, not moved: a run killed while it adds to the file leaves the finished
            # output in place for other readers (the next run resumes from the partial copy)
            copying = partial.with_name(partial.name + ".copying")
            shutil.copyfile(output, copying)
            os.replace(copying, partial)
            h5 = h5py.File(partial, "a")
        if h5 is not None:
            try:
                check_header(h5, identity, what, flag)
            except StageMismatch:
                h5.close()
                raise
        else:
            h5 = h5py.File(partial, "w")
            write_header(h5, identity, **extra)
        try:
            yield h5
        finally:
            h5.close()
        os.replace(partial, output)


# ---- features.h5 ---------------------------------------------------------------------------


def storable_name(name: str) -> bool:
    """Whether an image name can key an HDF5 group (UTF-8: a file name of bytes that are
    not UTF-8 cannot; ``plloc.image.read_image`` refuses such files)."""
    try:
        name.encode("utf-8")
    except UnicodeEncodeError:
        return False
    return True


def features_digest(feats: Features) -> str:
    return array_digest(*(getattr(feats, k) for k in FEATURE_FIELDS), np.asarray(feats.image_size))


def write_features(h5: h5py.File, name: str, feats: Features, image_sha256: str = "") -> str:
    """Write (or replace) one image's features into an open file; returns its digest."""
    if name in h5:
        del h5[name]
    grp = h5.create_group(name)
    for key in FEATURE_FIELDS:
        grp.create_dataset(key, data=np.ascontiguousarray(getattr(feats, key)))
    d = features_digest(feats)
    grp.attrs["image_size"] = np.asarray(feats.image_size, np.int64)
    grp.attrs["digest"] = d
    grp.attrs["image_sha256"] = image_sha256
    grp.attrs["complete"] = True
    return d


def _is_features_group(obj) -> bool:
    return (
        isinstance(obj, h5py.Group)
        and bool(obj.attrs.get("complete", False))
        and all(k in obj and isinstance(obj[k], h5py.Dataset) for k in FEATURE_FIELDS)
        and "digest" in obj.attrs
    )


def _group_digest(grp: h5py.Group) -> str:
    """The digest of a group's stored arrays, computed as ``write_features`` did."""
    w, h = (int(v) for v in grp.attrs["image_size"])
    return array_digest(*(grp[k][()] for k in FEATURE_FIELDS), np.asarray((w, h)))


def feature_entries(h5: h5py.File, verify: bool = False) -> dict[str, dict]:
    """Complete image groups: name -> {"digest", "image_sha256"}. A group that lacks a
    dataset or its completion mark is not listed (a rerun recomputes it); with ``verify``,
    neither is one whose arrays no longer match their stored digest (changed or corrupt
    data: a warning names it, and a resumed extraction redoes it)."""
    out: dict[str, dict] = {}
    corrupt: list[str] = []

    def visit(name, obj):
        if _is_features_group(obj):
            if verify and _group_digest(obj) != str(obj.attrs["digest"]):
                corrupt.append(name)
                return
            out[name] = {
                "digest": str(obj.attrs["digest"]),
                "image_sha256": str(obj.attrs.get("image_sha256", "")),
            }

    h5.visititems(visit)
    if corrupt:
        logger.warning(
            "%s: the features of %d image(s) do not match their stored digest (changed or corrupt "
            "data): %s; they are extracted again.", h5.filename, len(corrupt), corrupt[:5],
        )  # fmt: skip
    return dict(sorted(out.items()))


def list_images(h5: h5py.File) -> list[str]:
    """Names of the complete image groups in an open features file."""
    return list(feature_entries(h5))


def hloc_layout_hint(h5: h5py.File) -> str:
    """For a features file in hloc's layout (no plloc schema attribute, image groups with
    ``keypoints`` and ``descriptors`` datasets, as ``plloc convert --from hloc`` reads): a
    sentence saying so and how to convert it; "" otherwise."""
    if "schema_version" in h5.attrs:
        return ""

    def visit(name, obj):
        if isinstance(obj, h5py.Group) and all(
            isinstance(obj.get(k), h5py.Dataset) for k in ("keypoints", "descriptors")
        ):
            return True
        return None

    if not h5.visititems(visit):
        return ""
    return (
        f"{h5.filename} is a features file in hloc's layout, not plloc's: convert it first with "
        f"`plloc convert {h5.filename} --from hloc -o FEATURES.h5` (add --lines PLLOC_FEATURES.h5 to "
        "keep plloc's lines) and pass FEATURES.h5."
    )


def _group(h5: h5py.File, name: str) -> h5py.Group:
    obj = h5.get(name)
    if obj is None or not isinstance(obj, h5py.Group) or "keypoints" not in obj:
        names = list_images(h5)
        hint = f" It holds {len(names)} images, e.g. {names[:3]}." if names else " It holds no image."
        if not names:
            hint = f"{hint} {hloc_layout_hint(h5)}".rstrip()
        raise KeyError(f"No features for image '{name}' in {h5.filename}.{hint}")
    if not _is_features_group(obj):
        hint = hloc_layout_hint(h5)
        if hint:
            raise ValueError(hint)
        raise ValueError(
            f"{h5.filename}: the features of '{name}' are incomplete (a killed or older run); "
            "rerun `plloc extract` on the same output to repair it."
        )
    return obj


def validate_features(feats: Features, where: str) -> Features:
    """Shapes agree and coordinates are finite; ValueError naming ``where`` otherwise."""
    n, lcount = len(feats.keypoints), len(feats.lines)
    problems = []
    if feats.keypoints.ndim != 2 or feats.keypoints.shape[1:] != (2,):
        problems.append(f"keypoints of shape {feats.keypoints.shape} (want N x 2)")
    if feats.keypoint_scores.shape != (n,):
        problems.append(f"{feats.keypoint_scores.shape} scores for {n} keypoints")
    if feats.descriptors.ndim != 2 or len(feats.descriptors) != n:
        problems.append(f"descriptors of shape {feats.descriptors.shape} for {n} keypoints")
    if feats.lines.ndim != 3 or feats.lines.shape[1:] != (2, 2):
        problems.append(f"lines of shape {feats.lines.shape} (want L x 2 x 2)")
    if feats.line_scores.shape != (lcount,):
        problems.append(f"{feats.line_scores.shape} line scores for {lcount} lines")
    ld = feats.line_descriptors
    if ld.ndim != 3 or ld.shape[:2] != (lcount, 2) or ld.shape[2] != feats.descriptors.shape[-1]:
        problems.append(f"line descriptors of shape {ld.shape} for {lcount} lines")
    if not problems:
        if not np.isfinite(feats.keypoints).all():
            problems.append(f"{int((~np.isfinite(feats.keypoints)).any(1).sum())} keypoints with NaN/inf")
        if not np.isfinite(feats.lines).all():
            problems.append("lines with NaN/inf endpoints")
        if not np.isfinite(feats.descriptors).all() or not np.isfinite(ld).all():
            problems.append("descriptors with NaN/inf")
    if problems:
        raise ValueError(f"{where}: invalid features ({'; '.join(problems)}). Re-extract them.")
    return feats


def read_features_from(h5: h5py.File, name: str) -> Features:
    """One image's features from an open file, validated (ValueError naming the file and
    the image when corrupt)."""
    grp = _group(h5, name)
    data = {key: grp[key][()] for key in FEATURE_FIELDS}
    w, h = (int(v) for v in grp.attrs["image_size"])
    feats = validate_features(Features(**data, image_size=(w, h)), f"{h5.filename} '{name}'")
    # integrity on read: the arrays must be those the digest was taken of (a flipped byte, a
    # hand-edited keypoint), or matches and maps would be built on them without a word
    if array_digest(*data.values(), np.asarray((w, h))) != str(grp.attrs["digest"]):
        raise ValueError(
            f"{h5.filename}: the features of '{name}' do not match their stored digest (the file was "
            "changed or is corrupt). Extract them again: rerun `plloc extract` on it (it redoes them), "
            "or pass --overwrite."
        )
    return feats


def read_features(path: str | Path, name: str) -> Features:
    """Read one image's features from a features.h5 file."""
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"Features file not found: {path}. Run `plloc extract` first.")
    with open_h5(path) as h5:
        return read_features_from(h5, name)


class _StageReader:
    """A stage file opened for reading, its schema checked; a context manager."""

    what, producer = "stage", "the stage that wrote it"

    def __init__(self, path: str | Path):
        self.path = Path(path)
        if not self.path.is_file():
            raise FileNotFoundError(
                f"{self.what.capitalize()} file not found: {self.path}. Run {self.producer} first."
            )
        self.h5 = open_h5(self.path)
        if self.h5.attrs.get("schema_version") != SCHEMA_VERSION:
            v = self.h5.attrs.get("schema_version")
            hint = hloc_layout_hint(self.h5) if self.what == "features" else ""
            self.h5.close()
            if hint:
                raise StageMismatch(hint)
            raise StageMismatch(
                f"{self.path} is a {self.what} file of schema {v}, this plloc reads schema {SCHEMA_VERSION}: "
                f"rerun {self.producer} with --overwrite."
            )
        self.identity = read_identity(self.h5) or {}

    def close(self) -> None:
        self.h5.close()

    def __enter__(self):
        return self

    def __exit__(self, *exc) -> None:
        self.close()


class FeatureFile(_StageReader):
    """A features.h5 opened for reading: ``names``, ``entries`` (digests), ``identity``,
    ``read(name)`` (validated, with a small cache). Use as a context manager."""

    what, producer = "features", "`plloc extract`"

    def __init__(self, path: str | Path, cache_size: int = 64):
        super().__init__(path)
        self.entries = feature_entries(self.h5)
        self.names = list(self.entries)
        self._cache: dict[str, Features] = {}
        self._cache_size = cache_size

    @property
    def identity_digest(self) -> str:
        return digest(self.identity)

    def digest(self, name: str) -> str:
        if name not in self.entries:
            _group(self.h5, name)  # raises the KeyError / ValueError that names the problem
        return self.entries[name]["digest"]

    def verify(self, names) -> None:
        """Refuse (ValueError naming them) images whose stored arrays no longer match their
        digest: a stage that reuses the file by its recorded digests checks the data first."""
        ent = self.entries
        bad = [n for n in names if n in ent and _group_digest(self.h5[n]) != ent[n]["digest"]]
        if bad:
            raise ValueError(
                f"{self.path}: the features of {len(bad)} image(s) do not match their stored digest (the "
                f"file was changed or is corrupt): {bad[:5]}. Extract them again (`plloc extract` on the "
                "file redoes them) or pass --overwrite."
            )

    def read(self, name: str) -> Features:
        if name not in self._cache:
            if len(self._cache) >= self._cache_size:
                self._cache.clear()
            self._cache[name] = read_features_from(self.h5, name)
        return self._cache[name]


# ---- matches.h5 --------------------------------------------------------------------------


def escape_name(name: str) -> str:
    """Injective escape of an image name into one HDF5 path component."""
    return name.replace("%", "%25").replace("/", "%2F")


def unescape_name(key: str) -> str:
    return key.replace("%2F", "/").replace("%25", "%")


def pair_key(name0: str, name1: str) -> str:
    return f"{escape_name(name0)}/{escape_name(name1)}"


def write_matches(h5: h5py.File, name0: str, name1: str, matches: Matches, identity: dict) -> None:
    """Write one pair; ``identity``: {"features0", "features1", "geometry"} digests."""
    key = pair_key(name0, name1)
    if key in h5:
        del h5[key]
    grp = h5.create_group(key)
    for f in MATCH_FIELDS:
        grp.create_dataset(f, data=np.ascontiguousarray(getattr(matches, f)))
    for k, v in identity.items():
        grp.attrs[k] = v
    grp.attrs["complete"] = True


def match_entries(h5: h5py.File) -> dict[tuple[str, str], dict]:
    """Complete pairs of an open matches file: (name0, name1) -> their identity attrs."""
    out = {}
    for a, ga in h5.items():
        if not isinstance(ga, h5py.Group):
            continue
        for b, gb in ga.items():
            if (
                isinstance(gb, h5py.Group)
                and gb.attrs.get("complete", False)
                and all(f in gb for f in MATCH_FIELDS)
            ):
                ident = {k: str(gb.attrs.get(k, "")) for k in ("features0", "features1", "geometry")}
                out[unescape_name(a), unescape_name(b)] = ident
    return out


def list_pairs(h5: h5py.File) -> list[tuple[str, str]]:
    """Complete pairs in an open matches file."""
    return list(match_entries(h5))


def validate_matches(m: Matches, counts0: tuple[int, int], counts1: tuple[int, int], where: str) -> Matches:
    """Indices are within the two images' keypoint / line counts ((points, lines) each)."""
    problems = []
    for label, idx, n0, n1 in (
        ("point", m.point_matches, counts0[0], counts1[0]),
        ("line", m.line_matches, counts0[1], counts1[1]),
    ):
        if idx.ndim != 2 or idx.shape[1] != 2:
            problems.append(f"{label} matches of shape {idx.shape} (want K x 2)")
            continue
        if len(idx) and (idx.min() < 0 or idx[:, 0].max() >= n0 or idx[:, 1].max() >= n1):
            problems.append(f"{label} indices outside [0, {n0}) x [0, {n1})")
    if len(m.point_scores) != len(m.point_matches) or len(m.line_scores) != len(m.line_matches):
        problems.append("scores and matches of different lengths")
    if len(m.line_flips) != len(m.line_matches):
        problems.append("line flips and line matches of different lengths")
    if problems:
        raise ValueError(
            f"{where}: invalid matches ({'; '.join(problems)}): they do not belong to these features. "
            "Rerun `plloc match` with --overwrite."
        )
    return m


def _read_pair(h5: h5py.File, name0: str, name1: str) -> tuple[Matches, dict] | None:
    for a, b, swap in ((name0, name1, False), (name1, name0, True)):
        grp = h5.get(pair_key(a, b))
        if isinstance(grp, h5py.Group) and grp.attrs.get("complete", False):
            m = Matches(**{f: grp[f][()] for f in MATCH_FIELDS})
            ident = {k: str(grp.attrs.get(k, "")) for k in ("features0", "features1", "geometry")}
            if swap:
                m = m.swapped()
                ident["features0"], ident["features1"] = ident["features1"], ident["features0"]
            return m, ident
    return None


class MatchFile(_StageReader):
    """A matches.h5 opened for reading. ``get(name0, name1, counts0, counts1)`` returns
    validated ``Matches`` (also for a pair stored as (name1, name0), swapped); ``counts``
    are (keypoints, lines) of each image. Use as a context manager."""

    what, producer = "matches", "`plloc match`"

    def get(
        self,
        name0: str,
        name1: str,
        counts0: tuple[int, int] | None = None,
        counts1: tuple[int, int] | None = None,
        digests: tuple[str, str] | None = None,
    ) -> Matches:
        """``digests``: the current feature digests of the two images; matches computed
        from other features are refused."""
        found = _read_pair(self.h5, name0, name1)
        if found is None:
            raise KeyError(f"No matches for the pair ({name0}, {name1}) in {self.path}.")
        m, ident = found
        if digests is not None and (ident["features0"], ident["features1"]) != tuple(digests):
            raise StageMismatch(
                f"{self.path}: the matches of ({name0}, {name1}) were computed from other features "
                "than the current ones; rerun `plloc match` with --overwrite."
            )
        if counts0 is not None and counts1 is not None:
            validate_matches(m, counts0, counts1, f"{self.path} ({name0}, {name1})")
        return m


def read_matches(path: str | Path, name0: str, name1: str) -> Matches:
    """Matches of a pair (also found when stored as (name1, name0), then swapped)."""
    with MatchFile(path) as mf:
        return mf.get(name0, name1)


def feature_counts(f: Features) -> tuple[int, int]:
    return len(f.keypoints), len(f.lines)


# ---- small array files (lines.h5 tracks) -----------------------------------------------


def write_arrays(path: str | Path, arrays: dict[str, np.ndarray], identity: dict, **attrs) -> Path:
    """A small h5 of named datasets with a header, written to a temp file and renamed."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(path.name + ".tmp")
    with h5py.File(tmp, "w") as h5:
        write_header(h5, identity, **attrs)
        for k, v in arrays.items():
            if v.dtype.kind in "OUS":
                h5.create_dataset(k, data=np.asarray(v, dtype=object), dtype=h5py.string_dtype())
            else:
                h5[k] = v
    os.replace(tmp, path)
    return path


def read_arrays_file(path: str | Path) -> tuple[dict[str, np.ndarray], dict | None, dict]:
    """(datasets, identity, root attributes) of a file written by ``write_arrays``."""
    with open_h5(path) as h5:
        data = {}
        for k, ds in h5.items():
            v = ds[()]
            if v.dtype.kind == "O":
                v = np.array([x.decode() if isinstance(x, bytes) else x for x in v], dtype=object)
            data[k] = v
        return data, read_identity(h5), dict(h5.attrs)


# ---- array caches (training pseudo ground truth) ----------------------------------
# Content-addressed: one flat dataset per entry, keyed by its ``identity`` (a digest of
# everything the array is a function of), with ``identity``, ``name`` and, set last,
# ``complete`` attributes. Variants of one name (other options, another image file) sit
# side by side, so switching between them recomputes nothing. Files written when entries
# were keyed by escaped name stay readable: lookups go through the ``identity`` attribute.


def _array_index(h5: h5py.File) -> dict[str, str]:
    index = {}
    for k in h5:
        attrs = h5[k].attrs
        ident = attrs.get("identity")
        if attrs.get("complete", False) and ident is not None:
            index[str(ident)] = k
    return index


def array_index(path: str | Path) -> dict[str, str]:
    """Complete arrays of an array cache file: identity -> dataset key (entries without
    an identity cannot be matched to any input and are ignored)."""
    try:
        with h5py.File(path, "r") as h5:
            return _array_index(h5)
    except OSError:
        return {}  # unreadable (killed mid-write): treated as empty, rebuilt


def h5_readable(path: str | Path) -> bool:
    """Whether an HDF5 file opens (a run killed mid-write can leave one that does not)."""
    try:
        with h5py.File(path, "r"):
            return True
    except OSError:
        return False


def merge_arrays(src: str | Path, dst: str | Path) -> int:
    """Copy into ``dst`` the complete arrays of ``src`` whose identity ``dst`` lacks;
    returns how many."""
    with h5py.File(src, "r") as a, h5py.File(dst, "a") as b:
        have = _array_index(b)
        todo = {i: k for i, k in _array_index(a).items() if i not in have}
        for ident, key in todo.items():
            if ident in b:
                del b[ident]  # an incomplete leftover under that key
            a.copy(a[key], b, name=ident)
    return len(todo)


def append_array(path: str | Path, identity: str, array: np.ndarray, name: str = "") -> None:
    """Add one array to a cache file (created if needed) under its identity; marked
    complete last. (A file a killed run left unreadable is the caller's to drop: see
    ``h5_readable``.)"""
    if not re.fullmatch(r"[0-9a-f]{16,128}", identity):
        raise ValueError(f"an array cache identity must be a hex digest, not {identity!r}")
    with h5py.File(path, "a") as h5:
        if identity in h5:
            del h5[identity]
        ds = h5.create_dataset(identity, data=array, compression="gzip", compression_opts=1)
        ds.attrs["identity"] = identity
        ds.attrs["name"] = name
        ds.attrs["complete"] = True


def read_arrays(path: str | Path, identities: dict[str, str]) -> dict[str, np.ndarray]:
    """name -> the array stored with ``identities[name]``, for every name given."""
    with open_h5(path) as h5:
        index, out = _array_index(h5), {}
        for n, ident in identities.items():
            key = index.get(ident)
            if key is None:
                raise StageMismatch(f"{path}: no up-to-date entry for {n}; rebuild the cache.")
            out[n] = h5[key][()]
        return out
