"""SemanticKITTI-style files: ``.bin`` float32 rows, ``.label`` raw ids (layout from the dataset's reader)."""
from __future__ import annotations

import re
from pathlib import Path
from typing import Optional

import numpy as np

from ...labels import LabelMap
from ..common import DATASETS, FrameKey, read_kitti_labels, read_points_bin, scale_intensity, scan_stem
from ..semantickitti import KittiStyleLayout
from .base import FILE_FORMATS, FileFormat, PredictionPaths, save_array

__all__ = ["KittiFormat"]


def _layout(dataset: str) -> KittiStyleLayout:
    return getattr(DATASETS.get(dataset), "layout", None) or KittiStyleLayout()


_SEQUENCE = re.compile(r"^\d{2,}$")  # sequences/08: a folder named by digits is a sequence


@FILE_FORMATS.register("kitti")
class KittiFormat(FileFormat):
    """Points: a ``.bin`` in the reader layout's column count and intensity scale; labels: a
    ``.label`` of raw ids in the layout's dtype (SemanticKITTI: lower 16 bits semantic)."""

    group_name = "sequence"

    def read_points(self, path: Path, dataset: str) -> tuple[np.ndarray, np.ndarray]:
        layout = _layout(dataset)
        raw = read_points_bin(path, layout.point_columns)
        return raw[:, :3], scale_intensity(raw[:, 3], layout.intensity_divisor)

    def read_labels(self, path: Path, dataset: str, num_points: int, submission: bool) -> np.ndarray:
        layout = _layout(dataset)
        semantic, _ = read_kitti_labels(path, num_points, layout.label_dtype, layout.semantic_bits)
        return self.label_map(dataset).map(semantic, str(path))

    def encode_semantic(self, train_ids: np.ndarray, dataset: str, label_map: Optional[LabelMap] = None) -> np.ndarray:
        """The raw label ids in the dataset's ``.label`` dtype (instance bits 0)."""
        return self.raw_ids(self.label_map(dataset, label_map), train_ids).astype(_layout(dataset).label_dtype)

    # loose files ------------------------------------------------------------------------------
    def folder_scans(self, folder: Path, dataset: str) -> tuple[list[Path], Optional[str]]:
        """``sequences/XX`` and ``sequences/XX/<velodyne>`` give sequence ``XX``; any other folder of
        ``.bin`` files none (its predictions go flat into the output folder)."""
        velodyne = _layout(dataset).velodyne_dir
        if (folder / velodyne).is_dir() and not any(folder.glob(f"*{self.scan_suffix}")):
            folder = folder / velodyne  # sequences/XX -> sequences/XX/velodyne
        files = self.scan_files(folder)
        name = folder.parent.name if folder.name == velodyne else folder.name
        return files, (name if files and _SEQUENCE.match(name) else None)

    def labels_beside(self, scan_path: Path, dataset: str, num_points: int) -> Optional[np.ndarray]:
        """``sequences/XX/<labels>/NNNNNN.label`` beside ``sequences/XX/<velodyne>/NNNNNN.bin`` (the
        official layout) or ``NNNNNN.label`` in the scan's own folder."""
        layout, scan_path = getattr(DATASETS.get(dataset), "layout", None), Path(scan_path)
        if layout is None:  # a reader without label files (KITTI object)
            return None
        stem = scan_stem(scan_path)
        candidates = [scan_path.parent / f"{stem}.label"]
        if scan_path.parent.name == layout.velodyne_dir:
            candidates.insert(0, scan_path.parent.parent / layout.labels_dir / f"{stem}.label")
        label_path = next((path for path in candidates if path.is_file()), None)
        if label_path is None:
            return None
        return self.read_labels(label_path, dataset, num_points, submission=False)

    # submissions ------------------------------------------------------------------------------
    def prediction_paths(self, out: Path, key: FrameKey, split: Optional[str]) -> PredictionPaths:
        """semantic-kitti-api's layout: ``sequences/XX/predictions/NNNNNN.label``; flat without a sequence."""
        if key.group is None:
            return PredictionPaths(out / self.prediction_name(key.stem))
        return PredictionPaths(out / "sequences" / key.group / "predictions" / self.prediction_name(key.stem))

    def pictures_folder(self, pictures: Path, key: FrameKey, split: Optional[str]) -> Path:
        """``sequences/XX`` (no ``predictions`` level: pictures are not part of the submission)."""
        return pictures / "sequences" / key.group if key.group is not None else pictures

    def write_prediction(self, paths: PredictionPaths, semantic: np.ndarray, instance: Optional[np.ndarray],
                         dataset: str, label_map: LabelMap) -> list[Path]:
        """With instances and a uint32 ``.label``: the panoptic submission ``instance << 16 | raw id``."""
        from ...panoptic_format import encode_semantickitti_panoptic

        if instance is None or np.dtype(_layout(dataset).label_dtype) != np.uint32:
            return super().write_prediction(paths, semantic, None, dataset, label_map)
        return [save_array(paths.semantic, encode_semantickitti_panoptic(semantic, instance, label_map))]
