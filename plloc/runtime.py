"""Process-wide runtime settings: where compiled kernels are cached, and thread counts.

plloc's line detector is compiled by numba on first use. Its cache goes to a user cache
folder (``$PLLOC_CACHE_DIR``, else ``$XDG_CACHE_HOME/plloc``, else ``~/.cache/plloc``),
never into the installed package: pip does not own files it did not install, so a cache
inside ``site-packages/plloc`` would outlive an uninstall and shadow the next install.
"""

from __future__ import annotations

import logging
import os
import sys
from pathlib import Path

logger = logging.getLogger(__name__)


def cache_dir() -> Path:
    """plloc's user cache folder (created on demand by the users of it)."""
    if os.environ.get("PLLOC_CACHE_DIR"):
        return Path(os.environ["PLLOC_CACHE_DIR"])
    base = os.environ.get("XDG_CACHE_HOME") or str(Path.home() / ".cache")
    return Path(base) / "plloc"


def configure_numba_cache() -> Path:
    """Point numba's on-disk cache at ``cache_dir()/numba`` unless the user chose one
    (``NUMBA_CACHE_DIR``). Called when plloc is imported, before numba compiles anything."""
    target = os.environ.get("NUMBA_CACHE_DIR") or str(cache_dir() / "numba")
    os.environ["NUMBA_CACHE_DIR"] = target
    if "numba" in sys.modules:  # imported before plloc: its config was read already
        import numba

        numba.config.CACHE_DIR = target
    return Path(target)


def numba_cache_is_warm(module_stem: str) -> bool:
    """Whether numba's cache holds compiled code of a plloc module (e.g. ``_lsd_core``)."""
    root = Path(os.environ.get("NUMBA_CACHE_DIR") or cache_dir() / "numba")
    return root.is_dir() and any(root.rglob(f"{module_stem}*.nbi"))


def set_threads(n: int | None) -> None:
    """Use ``n`` CPU threads in torch, numba and OpenCV (None: leave the defaults)."""
    if n is None:
        return
    if n < 1:
        raise ValueError(f"--threads must be >= 1, got {n}.")
    import cv2
    import numba
    import torch

    torch.set_num_threads(n)
    numba.set_num_threads(min(n, numba.config.NUMBA_NUM_THREADS))
    cv2.setNumThreads(n)
