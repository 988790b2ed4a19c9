"""Mapping: COLMAP point triangulation with known poses (``triangulation``)."""
