"""Dataset readers (official on-disk layouts) behind one registry, their per-dataset facts
(:mod:`.info`) and :func:`read_scan_file` for a single point-cloud file."""
from __future__ import annotations

from pathlib import Path

import numpy as np
import torch.utils.data

from ..scan import DataFormatError, Scan
from .common import DATASETS, FrameKey, ScanDataset, require_file, scan_stem
from .formats import FILE_FORMATS, FileFormat, PredictionPaths
from .info import BENCHMARK_DATASETS, DATASET_INFO, DatasetInfo, dataset_info, synthetic_datasets
from .nuscenes import NuScenesDataset
from .semantickitti import KittiObjectDataset, SemanticKITTIDataset
from .transfer import DAPS3DDataset, RELLIS3DDataset, SemanticPOSSDataset, SemanticSTFDataset, SynLiDARDataset
from .waymo import WaymoDataset

__all__ = [
    "BENCHMARK_DATASETS",
    "DATASETS",
    "DATASET_INFO",
    "DAPS3DDataset",
    "DatasetInfo",
    "FILE_FORMATS",
    "FileFormat",
    "FrameKey",
    "KittiObjectDataset",
    "NuScenesDataset",
    "PredictionPaths",
    "RELLIS3DDataset",
    "ScanDataset",
    "SemanticKITTIDataset",
    "SemanticPOSSDataset",
    "SemanticSTFDataset",
    "SynLiDARDataset",
    "WaymoDataset",
    "build_dataset",
    "dataset_info",
    "file_format",
    "read_label_file",
    "read_scan_file",
    "scan_stem",
    "synthetic_datasets",
]


def build_dataset(name: str, root, split: str, load_images: bool = False, **kwargs) -> torch.utils.data.Dataset:
    """The reader registered as ``name`` over ``root`` (official layout) for ``split``.

    Returns a ``torch.utils.data.Dataset`` whose items are :class:`~m3net.data.scan.Scan` records.
    """
    if name not in DATASETS:
        raise KeyError(f"unknown dataset {name!r}; registered: {sorted(DATASETS)}")
    return DATASETS[name](root, split, load_images=load_images, **kwargs)


def file_format(dataset: str) -> FileFormat:
    """The :class:`FileFormat` of ``dataset``'s files (its ``DatasetInfo.file_format``)."""
    return FILE_FORMATS.lookup(dataset_info(dataset).file_format)()


def read_scan_file(dataset: str, path: str | Path) -> Scan:
    """One point-cloud file in ``dataset``'s on-disk format -> a validated :class:`Scan` (no labels).

    The dataset's ``DatasetInfo.file_format`` picks the reader in :data:`FILE_FORMATS` (``kitti``: a
    ``.bin`` in the reader layout's column count and intensity scale; ``nuscenes``: a ``.pcd.bin``;
    ``waymo``: a Pointcept frame folder or its ``coord.npy``). Bad files raise
    :class:`DataFormatError` naming the file.
    """
    scan_format = file_format(dataset)
    path = Path(path)
    if not path.exists():
        raise FileNotFoundError(f"scan file not found: {path}")
    points, features = scan_format.read_points(path, dataset)
    if len(points) == 0:
        raise DataFormatError(path, "the scan has no points")
    scan = Scan(points=np.ascontiguousarray(points, dtype=np.float32), features=features, semantic=None, instance=None,
                dataset=dataset, source=str(path), frame_id=path.stem)
    return scan.validate()


def read_label_file(dataset: str, path: str | Path, num_points: int, submission: bool = False) -> np.ndarray:
    """A per-point label file in ``dataset``'s format -> ``[N]`` int64 train ids (-1 = ignore / none).

    ``submission``: the file holds predictions in the benchmark's submission ids (what
    ``m3net-predict`` writes; nuScenes: challenge ids 1..16, Waymo: raw ids) rather than the
    dataset's ground-truth encoding. Bad files raise :class:`DataFormatError` naming the file.
    """
    label_format = file_format(dataset)
    path = require_file(path, "prediction file" if submission else "label file")
    return label_format.read_labels(path, dataset, num_points, submission)
