"""Single-scan file formats, one module per format, each a :class:`FileFormat` in :data:`FILE_FORMATS`."""
from . import kitti, nuscenes, waymo  # noqa: F401  (their @FILE_FORMATS.register entries)
from .base import FILE_FORMATS, FileFormat, PredictionPaths
from .kitti import KittiFormat
from .nuscenes import NuScenesFormat
from .waymo import WaymoFormat

__all__ = ["FILE_FORMATS", "FileFormat", "KittiFormat", "NuScenesFormat", "PredictionPaths", "WaymoFormat"]
