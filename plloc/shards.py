"""The shard files of a distributed stage run (``plloc.distributed``) and their merge.

Each worker writes ``<output>.shards/shard_NNN.h5`` with the output's layout and identity; the
stage (``extract.run`` / ``match.run``, which own the output file) copies their complete groups
into its partial output. Here rather than in ``plloc.distributed`` so that the stages do not
import the Ray pool that imports them.
"""

from __future__ import annotations

import logging
import shutil
from pathlib import Path

logger = logging.getLogger(__name__)


def shard_dir(output: Path) -> Path:
    return output.with_name(output.name + ".shards")


def merge_shards(h5, output: Path, identity: dict) -> int:
    """Copy the complete groups of ``output``'s shards into the open partial file ``h5``
    (features: image groups; matches: pair groups), then delete the shards. Shards of
    another identity, unreadable ones and incomplete groups are discarded."""
    import h5py

    from .io import read_identity

    folder = shard_dir(Path(output))
    if not folder.is_dir():
        return 0
    copied = 0
    # finished shards and the partial ones of killed workers (not the other files beside them)
    for shard in sorted([*folder.glob("shard_*.h5"), *folder.glob("shard_*.h5.partial")]):
        try:
            src = h5py.File(shard, "r")
        except OSError:
            logger.warning("Discarding unreadable shard %s (killed mid-write).", shard)
            continue
        with src:
            if read_identity(src) != identity:
                logger.warning("Discarding shard %s of another run.", shard)
                continue
            for path in _complete_groups(src):
                if path in h5:
                    del h5[path]
                parent = path.rsplit("/", 1)[0] if "/" in path else None
                if parent:
                    h5.require_group(parent)
                src.copy(src[path], h5, name=path)
                copied += 1
        h5.flush()
    shutil.rmtree(folder, ignore_errors=True)
    return copied


def _complete_groups(h5) -> list[str]:
    import h5py

    out = []

    def visit(name, obj):
        if isinstance(obj, h5py.Group) and obj.attrs.get("complete", False):
            out.append(name)

    h5.visititems(visit)
    return out
