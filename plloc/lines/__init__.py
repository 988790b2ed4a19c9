"""Line segment detection (classical LSD and the distance-field fast LSD)."""

from .detect import LineConfig, detect_lines, distance_field_from_segments

__all__ = ["LineConfig", "detect_lines", "distance_field_from_segments"]
