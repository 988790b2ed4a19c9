"""plloc: joint point-line local features (UPAL) for visual localization and SfM.

Conventions at every API boundary: pixel coordinates use COLMAP's convention (the
centre of the top-left pixel is (0.5, 0.5)); poses are ``cam_from_world``.

The public names below load on first use (``import plloc`` itself is light), so that
the command line can set up the process before torch and numba start.
"""

from __future__ import annotations

import importlib

from .runtime import configure_numba_cache, configure_threads

__version__ = "0.1.0"

configure_numba_cache()  # compiled kernels go to the user cache, never into the package
configure_threads()  # OpenMP threads sleep instead of spinning when they wait (shared CPUs)

_PUBLIC = {
    "Extractor": "extractor",
    "ExtractorConfig": "extractor",
    "load_model": "extractor",
    "read_features": "io",
    "LineConfig": "lines",
    "detect_lines": "lines",
    "PoseResult": "pose",
    "estimate_pose": "pose",
    "Features": "types",
    "Matches": "types",
    "read_image": "image",
}

__all__ = [*sorted(_PUBLIC), "__version__"]


def __getattr__(name: str):
    if name in _PUBLIC:
        value = getattr(importlib.import_module(f".{_PUBLIC[name]}", __name__), name)
        globals()[name] = value
        return value
    raise AttributeError(f"module 'plloc' has no attribute {name!r}")


def __dir__() -> list[str]:
    return sorted(set(globals()) | set(_PUBLIC))
