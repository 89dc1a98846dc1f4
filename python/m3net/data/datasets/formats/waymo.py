"""Waymo files in Pointcept's layout: a frame folder of ``coord.npy`` / ``strength.npy`` / ``segment.npy``."""
from __future__ import annotations

from pathlib import Path
from typing import Optional

import numpy as np

from ...labels import LabelMap
from ..common import FrameKey, load_npy
from ..waymo import read_waymo_points
from .base import FILE_FORMATS, FileFormat, check_label_count

__all__ = ["WaymoFormat"]


@FILE_FORMATS.register("waymo")
class WaymoFormat(FileFormat):
    """Points: a frame folder (or its ``coord.npy``). Ground truth: ``segment.npy`` of raw id - 1;
    submissions: int32 raw ``Segmentation.Type`` ids."""

    group_name = "segment"

    def read_points(self, path: Path, dataset: str) -> tuple[np.ndarray, np.ndarray]:
        return read_waymo_points(path if path.is_dir() else path.parent)

    def read_labels(self, path: Path, dataset: str, num_points: int, submission: bool) -> np.ndarray:
        raw = load_npy(path, "segmentation file", kinds="iu").astype(np.int64).reshape(-1)
        check_label_count(path, raw, num_points)
        return self.label_map(dataset).map(raw if submission else raw + 1, str(path))

    def encode_semantic(self, train_ids: np.ndarray, dataset: str, label_map: Optional[LabelMap] = None) -> np.ndarray:
        return self.raw_ids(self.label_map(dataset, label_map), train_ids).astype(np.int32)

    def prediction_name(self, stem: str) -> str:
        return f"{stem}_segment.npy"

    # loose files: a frame folder is one scan, a segment folder (frame folders holding coord.npy) many
    def is_scan(self, path: Path) -> bool:
        path = Path(path)
        return path.is_file() or (path / "coord.npy").is_file()

    def folder_scans(self, folder: Path, dataset: str) -> tuple[list[Path], Optional[str]]:
        frames = sorted(p.parent for p in folder.glob("*/coord.npy"))
        return frames, (folder.name if frames else None)

    def file_key(self, path: Path, group: Optional[str]) -> FrameKey:
        frame = Path(path) if Path(path).is_dir() else Path(path).parent
        return FrameKey(f"{frame.parent.name}/{frame.name}", frame.name, group or None)

    def labels_beside(self, scan_path: Path, dataset: str, num_points: int) -> Optional[np.ndarray]:
        """The frame folder's ``segment.npy``."""
        segment = (scan_path if scan_path.is_dir() else scan_path.parent) / "segment.npy"
        if not segment.is_file():
            return None
        return self.read_labels(segment, dataset, num_points, submission=False)
