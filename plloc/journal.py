"""The query journal: per-query localization results appended as they come, so a killed run
resumes where it stopped and an unchanged rerun localizes nothing again. Used by the
7-Scenes pipeline (``plloc.datasets.localize_7scenes``) and ``plloc localize --map``."""

from __future__ import annotations

import json
import logging
import os
from pathlib import Path

import numpy as np

from .extractor import Extractor
from .io import code_identity, digest, file_sha256
from .localization import LocalizationConfig, LocalizationMap, localize_variants
from .pose import PoseResult

logger = logging.getLogger(__name__)


def pose_code_identity() -> dict:
    """What turns a query's features into a pose besides the inputs: plloc's version, the
    sha256 of the modules on that path (matching, retrieval, localization, pose) and the
    versions of PoseLib and pycolmap, so journaled results of other code are not reused."""
    from . import geometry, intrinsics, journal, localization, match, matching, pose, retrieval

    mods = (geometry, intrinsics, journal, localization, match, matching, pose, retrieval)
    return {"journal": 2, **code_identity(mods, ("plloc", "poselib", "pycolmap"))}


class QueryJournal:
    """Per-query results of a run, appended as they come (``queries.jsonl``), so a killed run
    resumes where it stopped. An entry is reused only under the key of the current inputs:
    the map (``map.json``'s digest), the extractor, the localization options, the query's
    image content (sha256), camera and retrieved images; anything else is localized again.
    Inlier masks are not kept (the scene pipeline writes counts, not masks)."""

    def __init__(self, path: Path, context: dict, overwrite: bool = False):
        self.path = Path(path)
        self.context = digest(context)
        self.entries: dict[str, dict] = {}
        if overwrite:
            self.path.unlink(missing_ok=True)
        elif self.path.is_file():
            text = self.path.read_text(errors="replace")  # a damaged line is skipped below
            if text and not text.endswith("\n"):  # cut by a kill: drop the torn last line
                text = text[: text.rfind("\n") + 1]
                tmp = self.path.with_name(self.path.name + ".tmp")
                tmp.write_text(text)
                os.replace(tmp, self.path)
            for line in text.splitlines():
                try:  # a line cut by a kill is skipped
                    rec = json.loads(line)
                    self.entries[rec["key"]] = rec["results"]
                except (ValueError, KeyError, TypeError):
                    continue

    def key(self, name: str, image: Path, camera: dict, retrieved: list[str] | None) -> str:
        try:
            sha = file_sha256(image)
        except OSError:
            sha = None  # unreadable: never matches a stored entry of a readable image
        camera = {k: np.asarray(v).tolist() if isinstance(v, np.ndarray) else v for k, v in camera.items()}
        return digest({"context": self.context, "name": name, "image": sha, "camera": camera,
                       "retrieved": retrieved})  # fmt: skip

    def get(self, key: str, variants) -> dict[str, PoseResult] | None:
        rec = self.entries.get(key)
        if rec is None or set(rec) != set(variants):
            return None
        out = {}
        for label, r in rec.items():
            R = None if r["R"] is None else np.array(r["R"], np.float64)
            t = None if r["t"] is None else np.array(r["t"], np.float64)
            out[label] = PoseResult(
                r["status"], r["reason"], R, t, r["points"], r["lines"],
                warning=r.get("warning", ""), intrinsics=r.get("intrinsics", {}),
            )  # fmt: skip
        return out

    def add(self, key: str, results: dict[str, PoseResult]) -> None:
        rec = {
            label: {
                "status": r.status,
                "reason": r.reason,
                "R": None if r.R is None else np.asarray(r.R, np.float64).tolist(),
                "t": None if r.t is None else np.asarray(r.t, np.float64).tolist(),
                "points": int(r.num_point_inliers),
                "lines": int(r.num_line_inliers),
                "warning": r.warning,
                "intrinsics": r.intrinsics,
            }  # fmt: skip
            for label, r in results.items()
        }
        self.entries[key] = rec
        with open(self.path, "a") as f:
            f.write(json.dumps({"key": key, "results": rec}) + "\n")
            f.flush()
            os.fsync(f.fileno())

    def keep_only(self, keys) -> None:
        """Rewrite the journal with these entries only (those of the finished run)."""
        rows = [json.dumps({"key": k, "results": self.entries[k]}) for k in keys if k in self.entries]
        tmp = self.path.with_name(self.path.name + ".tmp")
        tmp.write_text("".join(r + "\n" for r in rows))
        os.replace(tmp, self.path)


def localize_journaled(
    journal: QueryJournal,
    model: Extractor,
    lmap: LocalizationMap,
    queries: dict[str, Path],
    cams: dict[str, dict],
    variants: dict[str, bool],
    retrieval: dict[str, list[str]] | None,
    conf: LocalizationConfig,
    timings: dict[str, float] | None = None,
) -> tuple[dict[str, dict[str, PoseResult]], int]:
    """``localize_variants`` through ``journal``: queries it holds under the current key are
    reused, the others localized and journaled as they come; the journal then keeps only
    this run's entries. Returns (label -> query -> result, number of queries localized)."""
    keys = {
        n: journal.key(n, q, cams[n], retrieval.get(n) if retrieval else None) for n, q in queries.items()
    }
    res = {label: {} for label in variants}
    todo = {}
    for n, q in queries.items():
        done = journal.get(keys[n], variants)
        if done is None:
            todo[n] = q
            continue
        for label in variants:
            res[label][n] = done[label]
    if len(todo) < len(queries):
        logger.warning(
            "%d of %d queries resumed from %s (same map, model, options, code and images; "
            "--overwrite localizes them again)", len(queries) - len(todo), len(queries), journal.path,
        )  # fmt: skip
    new = localize_variants(
        model, lmap, todo, cams, variants, retrieval, conf, timings=timings,
        on_result=lambda n, r: journal.add(keys[n], r),
    )  # fmt: skip
    for label in variants:
        res[label].update(new[label])
    journal.keep_only(keys.values())
    return res, len(todo)
