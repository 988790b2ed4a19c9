"""plloc: joint point-line local features (UPAL) for visual localization and SfM.

Conventions at every API boundary: pixel coordinates use COLMAP's convention (the
centre of the top-left pixel is (0.5, 0.5)); poses are ``cam_from_world``.
"""

__version__ = "0.1.0"

from .runtime import configure_numba_cache

configure_numba_cache()  # before any numba import: compiled kernels go to the user cache

from .extractor import Extractor, ExtractorConfig, load_model
from .io import read_features
from .lines import LineConfig, detect_lines
from .pose import PoseResult, estimate_pose
from .types import Features, Matches

__all__ = [
    "PoseResult",
    "estimate_pose",
    "Extractor",
    "ExtractorConfig",
    "Features",
    "Matches",
    "LineConfig",
    "__version__",
    "detect_lines",
    "load_model",
    "read_features",
]
