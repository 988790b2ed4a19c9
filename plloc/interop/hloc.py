"""hloc's feature and match files, both ways.

hloc's layouts (what its ``triangulation``, ``localize_sfm`` and visualisation read):

* features.h5: one group per image (its relative path; ``/`` nests groups) with
  ``keypoints`` N x 2 float, pixel centre at **(0, 0)** (plloc: (0.5, 0.5), so 0.5 is
  subtracted on export and added on import), ``scores`` N, ``descriptors`` **D x N**,
  ``image_size`` (W, H); the keypoints dataset has an ``uncertainty`` attribute.
* matches.h5: one group per pair, ``name0.replace('/', '-')`` / ``name1.replace('/', '-')``
  (older files: one level, ``name0_name1`` with the same replacement), with ``matches0``
  (N0 ints: index into name1's keypoints, -1 = unmatched; int16 in hloc, so files with
  >= 32768 keypoints are written as int32 here, with a warning) and ``matching_scores0``
  (N0, float16).

hloc has no lines. Importing keeps plloc's lines: ``import_features(..., lines_from=F)``
takes every image's lines and line descriptors from a plloc features file, so SuperPoint /
ALIKED / DISK points and LightGlue matches from hloc go into ``plloc triangulate`` with
plloc's lines. Converted files are plloc stage files with their own identity (the sha256
of the source files), so they are never mistaken for an extraction of plloc's.
"""

from __future__ import annotations

import logging
from pathlib import Path

import numpy as np

from ..io import (
    FeatureFile,
    MatchFile,
    StageMismatch,
    file_sha256,
    open_h5,
    refuse_output_is_input,
    stage_file,
    write_features,
    write_matches,
)
from ..types import Features, Matches

logger = logging.getLogger(__name__)

INT16_MAX = 32767


def names_to_pair(name0: str, name1: str) -> str:
    return f"{name0.replace('/', '-')}/{name1.replace('/', '-')}"


def names_to_pair_old(name0: str, name1: str) -> str:
    return f"{name0.replace('/', '-')}_{name1.replace('/', '-')}"


def _refuse_output_is_input(output: Path, *inputs: str | Path | None) -> None:
    refuse_output_is_input(output, *inputs, action="converting")


# ---- export ---------------------------------------------------------------------------------


def export_features(features: str | Path, output: str | Path, as_half: bool = False) -> Path:
    """plloc features.h5 -> hloc features.h5 (points only)."""
    import h5py

    output = Path(output)
    _refuse_output_is_input(output, features)
    tmp = output.with_name(output.name + ".partial")
    with FeatureFile(features) as ff, h5py.File(tmp, "w") as out:
        dt = np.float16 if as_half else np.float32
        for name in ff.names:
            f = ff.read(name)
            grp = out.create_group(name)
            kp = grp.create_dataset("keypoints", data=(f.keypoints - 0.5).astype(dt))
            kp.attrs["uncertainty"] = 1.0
            grp.create_dataset("scores", data=f.keypoint_scores.astype(dt))
            grp.create_dataset("descriptors", data=np.ascontiguousarray(f.descriptors.T).astype(dt))
            grp.create_dataset("image_size", data=np.asarray(f.image_size, np.int64))
    tmp.replace(output)
    return output


def export_matches(matches: str | Path, features: str | Path, output: str | Path) -> Path:
    """plloc matches.h5 (+ its features.h5) -> hloc matches.h5 (point matches)."""
    import h5py

    output = Path(output)
    _refuse_output_is_input(output, matches, features)
    tmp = output.with_name(output.name + ".partial")
    wide = False
    with FeatureFile(features) as ff, MatchFile(matches) as mf, h5py.File(tmp, "w") as out:
        from ..io import match_entries

        for a, b in match_entries(mf.h5):
            fa, fb = ff.read(a), ff.read(b)
            try:
                m = mf.get(
                    a,
                    b,
                    (len(fa.keypoints), len(fa.lines)),
                    (len(fb.keypoints), len(fb.lines)),
                    digests=(ff.digest(a), ff.digest(b)),
                )
            except StageMismatch:
                raise StageMismatch(
                    f"{matches}: the matches of ({a}, {b}) were computed from other features than "
                    f"{features}; pass the features file they were matched from (--features), or rerun "
                    f"`plloc match` on {features}."
                ) from None
            dtype = np.int16
            if len(fb.keypoints) > INT16_MAX:
                dtype, wide = np.int32, True
            m0 = np.full(len(fa.keypoints), -1, dtype)
            s0 = np.zeros(len(fa.keypoints), np.float16)
            m0[m.point_matches[:, 0]] = m.point_matches[:, 1]
            s0[m.point_matches[:, 0]] = m.point_scores
            grp = out.require_group(names_to_pair(a, b))
            grp.create_dataset("matches0", data=m0)
            grp.create_dataset("matching_scores0", data=s0)
    if wide:
        logger.warning(
            "Some images have >= 32768 keypoints: their matches0 are int32, not hloc's int16 "
            "(hloc's readers cast them; hloc itself would have overflowed)."
        )
    tmp.replace(output)
    return output


# ---- import ---------------------------------------------------------------------------------


def _hloc_names(h5) -> list[str]:
    import h5py

    names = []

    def visit(name, obj):
        if isinstance(obj, h5py.Group) and "keypoints" in obj and isinstance(obj["keypoints"], h5py.Dataset):
            names.append(name)

    h5.visititems(visit)
    return sorted(names)


def read_hloc_features(grp, name: str, where: str) -> Features:
    """One hloc image group as plloc ``Features`` without lines (keypoints + 0.5)."""
    missing = [k for k in ("keypoints", "descriptors") if k not in grp]
    if missing:
        raise ValueError(f"{where} '{name}' has no {missing}: not an hloc features file.")
    kp = grp["keypoints"][()].astype(np.float32)
    desc = grp["descriptors"][()].astype(np.float32)
    if kp.ndim != 2 or kp.shape[1] != 2 or desc.ndim != 2 or desc.shape[1] != len(kp):
        raise ValueError(
            f"{where} '{name}': keypoints {kp.shape} and descriptors {desc.shape} do not fit hloc's "
            "layout (N x 2 and D x N)."
        )
    scores = grp["scores"][()].astype(np.float32) if "scores" in grp else np.ones(len(kp), np.float32)
    if "image_size" in grp:
        w, h = (int(v) for v in grp["image_size"][()])
    else:
        raise ValueError(f"{where} '{name}' has no image_size.")
    d = desc.T
    return Features(
        keypoints=kp + 0.5,
        keypoint_scores=scores,
        descriptors=np.ascontiguousarray(d),
        lines=np.zeros((0, 2, 2), np.float32),
        line_scores=np.zeros(0, np.float32),
        line_descriptors=np.zeros((0, 2, d.shape[1]), np.float32),
        image_size=(w, h),
    )


def import_features(
    hloc_features: str | Path, output: str | Path, lines_from: str | Path | None = None
) -> Path:
    """hloc features.h5 -> plloc features.h5; lines (and line descriptors) from
    ``lines_from`` (a plloc features file of the same images) when given, else none."""
    hloc_features, output = Path(hloc_features), Path(output)
    _refuse_output_is_input(output, hloc_features, lines_from)
    identity = {"stage": "features", "source": "hloc", "hloc_sha256": file_sha256(hloc_features)}
    lf = None
    if lines_from is not None:
        lf = FeatureFile(lines_from)
        identity["lines_from"] = lf.identity_digest
    try:
        with open_h5(hloc_features) as src, stage_file(output, identity, "features", overwrite=True) as out:
            names = _hloc_names(src)
            if not names:
                raise ValueError(
                    f"{hloc_features} holds no image group with keypoints: not an hloc features file."
                )
            for name in names:
                f = read_hloc_features(src[name], name, str(hloc_features))
                if lf is not None:
                    if name not in lf.entries:
                        raise ValueError(
                            f"{lines_from} has no features of {name}: extract it with plloc first."
                        )
                    g = lf.read(name)
                    if tuple(g.image_size) != tuple(f.image_size):
                        raise ValueError(
                            f"{name}: image size {f.image_size} in {hloc_features} but "
                            f"{g.image_size} in {lines_from}."
                        )
                    f.lines, f.line_scores = g.lines, g.line_scores
                    if g.line_descriptors.shape[2] != f.descriptors.shape[1]:
                        # line matching needs plloc's descriptors: keep them, the point descriptors differ
                        f.line_descriptors = np.zeros((len(g.lines), 2, f.descriptors.shape[1]), np.float32)
                        logger.debug("line descriptors of %s dropped (other dimension)", name)
                    else:
                        f.line_descriptors = g.line_descriptors
                write_features(out, name, f, image_sha256="")
    finally:
        if lf is not None:
            lf.close()
    return output


def read_hloc_matches(h5, name0: str, name1: str):
    """(matches0, scores0, swapped) of a pair, trying hloc's pair name, the reversed pair
    and the older ``name0_name1`` names; None when absent."""
    for a, b, swapped in ((name0, name1, False), (name1, name0, True)):
        for key in (names_to_pair(a, b), names_to_pair_old(a, b)):
            grp = h5.get(key)
            if grp is not None and "matches0" in grp:
                m0 = grp["matches0"][()].astype(np.int64)
                s0 = (
                    grp["matching_scores0"][()].astype(np.float32)
                    if "matching_scores0" in grp
                    else np.ones(len(m0))
                )
                return m0, s0, swapped
    return None


def import_matches(
    hloc_matches: str | Path,
    features: str | Path,
    pairs: list[tuple[str, str]],
    output: str | Path,
    line_matches_from: str | Path | None = None,
) -> Path:
    """hloc matches.h5 -> plloc matches.h5 for ``pairs``, against the plloc features file
    imported from hloc (``import_features``); line matches from ``line_matches_from`` (a
    plloc matches file of the same lines) when given."""
    from ..io import validate_matches

    hloc_matches, output = Path(hloc_matches), Path(output)
    _refuse_output_is_input(output, hloc_matches, features, line_matches_from)
    with FeatureFile(features) as ff:
        identity = {
            "stage": "matches",
            "source": "hloc",
            "hloc_sha256": file_sha256(hloc_matches),
            "features": ff.identity_digest,
        }
        lm = MatchFile(line_matches_from) if line_matches_from is not None else None
        try:
            with open_h5(hloc_matches) as src, stage_file(output, identity, "matches", overwrite=True) as out:
                for a, b in pairs:
                    fa, fb = ff.read(a), ff.read(b)
                    found = read_hloc_matches(src, a, b)
                    if found is None:
                        raise KeyError(f"No matches for the pair ({a}, {b}) in {hloc_matches}.")
                    m0, s0, swapped = found
                    n0, n1 = (
                        (len(fb.keypoints), len(fa.keypoints))
                        if swapped
                        else (len(fa.keypoints), len(fb.keypoints))
                    )
                    if len(m0) != n0 or m0.max(initial=-1) >= n1 or m0.min(initial=0) < -1:
                        raise ValueError(
                            f"{hloc_matches} ({a}, {b}): matches0 does not fit the keypoints of {features} "
                            f"({len(m0)} entries for {n0} keypoints, indices up to "
                            f"{m0.max(initial=-1)} for {n1})."
                        )
                    i = np.flatnonzero(m0 >= 0)
                    pm = np.stack([i, m0[i]], 1).astype(np.int32)
                    ps = s0[i].astype(np.float32)
                    if swapped:
                        pm = pm[:, ::-1].copy()
                    m = Matches(
                        pm, ps, np.zeros((0, 2), np.int32), np.zeros(0, np.float32), np.zeros(0, bool)
                    )
                    if lm is not None:
                        lmm = lm.get(a, b)
                        m.line_matches, m.line_scores, m.line_flips = (
                            lmm.line_matches,
                            lmm.line_scores,
                            lmm.line_flips,
                        )
                    counts = ((len(fa.keypoints), len(fa.lines)), (len(fb.keypoints), len(fb.lines)))
                    validate_matches(m, *counts, f"{hloc_matches} ({a}, {b})")
                    write_matches(
                        out, a, b, m, {"features0": ff.digest(a), "features1": ff.digest(b), "geometry": ""}
                    )
        finally:
            if lm is not None:
                lm.close()
    return output
