"""Line segment detection (classical LSD and the distance-field fast LSD)."""

from .detect import LineConfig, detect_lines

__all__ = ["LineConfig", "detect_lines"]
