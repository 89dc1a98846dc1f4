"""The one record every reader returns: a LiDAR frame with labels, cameras and provenance."""
from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Optional, Union

import numpy as np

__all__ = ["EMPTY_SCAN", "SYNTHETIC_MARKER", "CameraView", "DataFormatError", "Scan", "is_synthetic_path"]

# m3net-synth writes this file at the root of every benchmark and dataset it generates: the one
# sign, on disk, that scans are synthetic (binary scan files cannot say it themselves).
SYNTHETIC_MARKER = "SYNTHETIC_README.md"


def is_synthetic_path(path: Union[str, Path], levels: int = 6) -> bool:
    """Whether ``path`` is, or lies at most ``levels`` folders inside, a folder written by m3net-synth."""
    path = Path(path).resolve()
    return any((folder / SYNTHETIC_MARKER).is_file() for folder in [path, *path.parents][: levels + 1])

PathLike = Union[str, Path]


class DataFormatError(ValueError):
    """A dataset file is malformed. The message always names the file and the problem.

    With one argument it takes a whole message: that is how torch's DataLoader re-raises a worker's
    error in the main process and how pickle rebuilds it, so the type survives a worker process.
    """

    def __init__(self, path: PathLike, problem: Optional[str] = None):
        if problem is None:  # DataFormatError(message)
            self.path, self.problem = "", str(path)
            super().__init__(self.problem)
        else:
            self.path, self.problem = str(path), problem
            super().__init__(f"{self.path}: {problem}")


# A real sweep always has points: an empty one is a 0-byte / header-only file, i.e. a broken
# download or an interrupted write. It is an error (not a skipped frame) so that training and
# evaluation never silently run on fewer frames than the split has.
EMPTY_SCAN = "empty scan: the file holds 0 points (an interrupted download or write?); re-fetch it or remove the frame"


@dataclass
class CameraView:
    """One camera of a frame.

    Attributes:
        name: camera name in the dataset's own terms (``image_2``, ``CAM_FRONT``, ``FRONT`` ...).
        image: ``[H, W, 3]`` uint8 RGB, or None when images were not loaded.
        lidar2img: ``[4, 4]`` float64 LiDAR -> pixel matrix (intrinsics · extrinsics); depth is row 2.
        image_hw: ``(H, W)`` of the image the matrix refers to.
        image_path: the image file (loaded or not), for provenance.
    """

    name: str
    image: Optional[np.ndarray]
    lidar2img: np.ndarray
    image_hw: tuple[int, int]
    image_path: str = ""


@dataclass
class Scan:
    """A LiDAR frame in one dataset's own label space.

    Attributes:
        points: ``[N, 3]`` float32 x, y, z in the LiDAR (or vehicle, for Waymo) frame.
        features: ``[N, F]`` float32, intensity first and scaled to [0, 1], then extras (elongation...).
        semantic: ``[N]`` int64 train ids of the dataset's own label space, -1 = ignore; None if unlabelled.
        instance: ``[N]`` int64 instance ids (0 = no instance); None if the dataset has none.
        dataset: registry name (``semantickitti``, ``nuscenes``, ``waymo``, ...).
        cameras: the frame's cameras (may be empty).
        source: the point-cloud file the frame came from.
        frame_id: a stable id of the frame inside its dataset (e.g. ``08/000123``).
        meta: free-form extras (pose, timestamps, ``synthetic: True`` ...).
    """

    points: np.ndarray
    features: np.ndarray
    semantic: Optional[np.ndarray]
    instance: Optional[np.ndarray]
    dataset: str
    cameras: list[CameraView] = field(default_factory=list)
    source: str = ""
    frame_id: str = ""
    meta: dict = field(default_factory=dict)

    @property
    def num_points(self) -> int:
        return int(self.points.shape[0])

    def lidar2img_stack(self) -> np.ndarray:
        """``[K, 4, 4]`` float64 matrices of all cameras (``[0, 4, 4]`` without cameras)."""
        if not self.cameras:
            return np.zeros((0, 4, 4), dtype=np.float64)
        return np.stack([c.lidar2img for c in self.cameras]).astype(np.float64)

    def image_hw_stack(self) -> np.ndarray:
        """``[K, 2]`` int64 (height, width) of all cameras."""
        return np.asarray([c.image_hw for c in self.cameras], dtype=np.int64).reshape(-1, 2)

    def validate(self) -> "Scan":
        """Check shapes, dtypes and finiteness; raise :class:`DataFormatError` naming ``source``."""
        n = self.points.shape[0]
        if n == 0:
            raise DataFormatError(self.source, EMPTY_SCAN)
        if self.points.ndim != 2 or self.points.shape[1] != 3 or self.points.dtype != np.float32:
            raise DataFormatError(self.source, f"points must be float32 [N, 3], got {self.points.dtype} {self.points.shape}")
        if self.features.ndim != 2 or self.features.shape[0] != n:
            raise DataFormatError(self.source, f"features must be [N={n}, F], got {self.features.shape}")
        bad = ~np.isfinite(self.points).all(axis=1)
        if bad.any():
            first = int(np.flatnonzero(bad)[0])
            raise DataFormatError(self.source, f"{int(bad.sum())} points have NaN/inf coordinates (first at row {first})")
        if not np.isfinite(self.features).all():
            raise DataFormatError(self.source, "point features contain NaN/inf")
        for name in ("semantic", "instance"):
            values = getattr(self, name)
            if values is not None and values.shape != (n,):
                raise DataFormatError(self.source, f"{name} labels have shape {values.shape}, expected ({n},)")
        for cam in self.cameras:
            if cam.lidar2img.shape != (4, 4) or not np.isfinite(cam.lidar2img).all():
                raise DataFormatError(cam.image_path or self.source, f"camera {cam.name}: lidar2img must be a finite 4x4 matrix")
            if cam.image is not None and tuple(cam.image.shape[:2]) != tuple(cam.image_hw):
                raise DataFormatError(
                    cam.image_path or self.source,
                    f"camera {cam.name}: image is {cam.image.shape[0]}x{cam.image.shape[1]} (HxW) but its calibration "
                    f"says {cam.image_hw[0]}x{cam.image_hw[1]}",
                )
        return self
