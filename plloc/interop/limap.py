"""LIMAP 2.0 (``pylimap``): plloc's 2D lines and line matches into LIMAP, LIMAP's 3D lines back.

``pip install "plloc[limap]"`` (pylimap 2.0 pins pycolmap 4.2.0, which plloc accepts).
Everything here needs only numpy, h5py and pycolmap besides LIMAP, so it also runs in a
LIMAP environment without torch (``pipelines/limap_runner.py`` uses it that way).

* ``export_structure_db(map_dir, db_path)``: a LIMAP structure database of a plloc map
  (``plloc triangulate`` output): one structure per image of the map's model, its 2D lines
  (COLMAP pixels, LIMAP's convention too: no shift) and the line matches of every pair.
* ``triangulate_map_lines(map_dir)``: LIMAP's global line triangulation on those inputs
  (its scoring, merging and filters instead of plloc's), written as a plloc ``lines.h5``
  (``lines_limap.h5`` by default) whose supports index the map's 2D lines, so the line-map
  benchmark and the localizer read it like plloc's own.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from ..io import FeatureFile, MatchFile, match_entries, write_arrays


def require_limap():
    try:
        import limap  # noqa: F401
        import limap.geometry
        import limap.scene
        import limap.sfm
    except ImportError as e:
        raise ImportError(
            f'LIMAP 2.0 is not installed ({e}): pip install "plloc[limap]" (pylimap pins pycolmap 4.2.0).'
        ) from None
    return limap


def build_structure_db(db_path: Path, recon, lines: dict[int, np.ndarray], matches: dict | None) -> Path:
    """LIMAP structure database: a structure per model image (its 2D point count, as LIMAP
    checks), the 2D lines ({image_id: L x 2 x 2}) and line matches ({(id_a, id_b): M x 2},
    id_a < id_b, one entry per pair)."""
    limap = require_limap()
    db_path = Path(db_path)
    limap.scene.create_structure_db(db_path)
    objs = {
        i: limap.geometry.get_line2d_vector_from_array(np.asarray(s, np.float64).reshape(-1, 4))
        for i, s in lines.items()
    }
    with limap.scene.StructureDatabase.open(db_path) as db:
        limap.scene.initialize_structures_from_reconstruction(db, recon)
        limap.scene.import_line_detections(db, objs)
        for (a, b), m in (matches or {}).items():
            db.write_line_matches(a, b, np.ascontiguousarray(m, dtype=np.uint32))
    return db_path


def collect_tracks(lines3d: dict, index_of_id: dict[int, int]):
    """LIMAP's 3D lines ({id: Line3d}) as (segments T x 2 x 3, offsets T+1, supports S x 2:
    image index, 2D line index), in LIMAP's id order."""
    segments, offsets, supports = [], [0], []
    for line_id in sorted(lines3d):
        line = lines3d[line_id]
        segments.append(np.asarray(line.as_array(), np.float64).reshape(2, 3))
        for el in line.track.elements:
            supports.append((index_of_id[el.image_id], el.point2D_idx))
        offsets.append(len(supports))
    return (
        np.asarray(segments, np.float64).reshape(-1, 2, 3),
        np.asarray(offsets, np.int64),
        np.asarray(supports, np.int32).reshape(-1, 2),
    )


def map_inputs(map_dir: Path):
    """(model, {image_id: lines}, {(id_a, id_b): line matches}, image names by id) of a plloc map."""
    from ..runtime import import_pycolmap

    pycolmap = import_pycolmap()

    map_dir = Path(map_dir)
    recon = pycolmap.Reconstruction(str(map_dir / "model"))
    id_of = {im.name: i for i, im in recon.images.items()}
    with FeatureFile(map_dir / "features.h5") as ff:
        lines = {i: ff.read(n).lines.astype(np.float64) for n, i in id_of.items()}
        digests = {n: ff.digest(n) for n in id_of}
    matches: dict[tuple[int, int], np.ndarray] = {}
    with MatchFile(map_dir / "matches.h5") as mf:
        for a, b in match_entries(mf.h5):
            if a not in id_of or b not in id_of:
                continue
            m = mf.get(a, b, digests=(digests[a], digests[b])).line_matches.astype(np.int64)
            ia, ib = id_of[a], id_of[b]
            if ia > ib:
                ia, ib, m = ib, ia, m[:, ::-1]
            if len(m):
                prev = matches.get((ia, ib))
                matches[ia, ib] = m if prev is None else np.unique(np.concatenate([prev, m]), axis=0)
    return recon, lines, matches, {i: n for n, i in id_of.items()}


def export_structure_db(map_dir: str | Path, db_path: str | Path) -> Path:
    """A LIMAP structure database with a plloc map's model, 2D lines and line matches."""
    recon, lines, matches, _ = map_inputs(Path(map_dir))
    return build_structure_db(Path(db_path), recon, lines, matches)


def triangulate_map_lines(
    map_dir: str | Path, output: str | Path | None = None, options=None, use_in_map: bool = False
) -> Path:
    """LIMAP's global line triangulation on a plloc map's lines and matches -> plloc lines.h5
    (``output``, default ``<map>/lines_limap.h5``). ``use_in_map``: write it as the map's
    ``lines.h5`` instead and record it in ``map.json``, so ``plloc localize`` uses LIMAP's lines."""
    import tempfile

    from ..mapping.colmap import model_digest

    limap = require_limap()
    map_dir = Path(map_dir)
    recon, lines, matches, name_of = map_inputs(map_dir)
    ids = sorted(name_of)
    with tempfile.TemporaryDirectory(prefix="plloc_limap_") as tmp:
        db = build_structure_db(Path(tmp) / "structures.db", recon, lines, matches)
        opts = options or limap.sfm.GlobalLineTriangulationOptions()
        holistic = limap.sfm.pipelines.global_line_triangulation(recon, db, opts, None)
        segs, off, sup = collect_tracks(holistic.structure_recon.lines3D, {i: k for k, i in enumerate(ids)})
    out = map_dir / "lines.h5" if use_in_map else Path(output or map_dir / "lines_limap.h5")
    identity = {"stage": "lines", "source": "limap", "model": model_digest(recon)}
    arrays = {
        "segments": segs,
        "track_offsets": off,
        "supports": sup,
        "image_names": np.array([name_of[i] for i in ids], dtype=object),
    }
    write_arrays(out, arrays, identity, frame="world")
    if use_in_map:
        import json
        import os

        from ..io import digest

        rec_path = map_dir / "map.json"
        record = json.loads(rec_path.read_text())
        record["lines"] = digest(identity)
        for key in ("inputs", "outputs", "exports"):  # no longer plloc's own build: a rerun rebuilds
            record.pop(key, None)
        tmp = rec_path.with_name("map.json.tmp")
        tmp.write_text(json.dumps(record, indent=1, sort_keys=True))
        os.replace(tmp, rec_path)
    return out
