"""Dataset readers (official on-disk layouts) behind one registry, plus per-dataset metadata."""
from __future__ import annotations

from dataclasses import dataclass
from typing import Callable

import torch.utils.data

from .common import ScanDataset
from .nuscenes import NuScenesDataset
from .semantickitti import KittiObjectDataset, SemanticKITTIDataset
from .transfer import DAPS3DDataset, RELLIS3DDataset, SemanticPOSSDataset, SemanticSTFDataset, SynLiDARDataset
from .waymo import WaymoDataset

__all__ = ["DATASETS", "DATASET_INFO", "DatasetInfo", "ScanDataset", "build_dataset", "register_dataset"]


@dataclass(frozen=True)
class DatasetInfo:
    """Per-dataset constants used by transforms and voxelisation.

    Attributes:
        sensor_height: height (m) of the point frame's origin above the ground; adding it to z puts
            the ground at z = 0 (the paper's cross-sensor offset). Waymo's points are in the vehicle
            frame, whose origin already lies on the ground, so it is 0 there.
        lidar_mount_height: the LiDAR's physical height above the ground (m), for reference.
        voxel_size: the paper's dataset-specific rasterisation (m).
        point_range: clip box (x_min, y_min, z_min, x_max, y_max, z_max), from the public M3Net
            configs (in the dataset's own point frame).
        num_features: columns of ``Scan.features`` (intensity only, scaled to [0, 1]).
    """

    sensor_height: float
    lidar_mount_height: float
    voxel_size: float
    point_range: tuple[float, float, float, float, float, float]
    num_features: int = 1


_KITTI_RANGE = (-50.0, -50.0, -4.0, 50.0, 50.0, 2.0)
DATASET_INFO: dict[str, DatasetInfo] = {
    "semantickitti": DatasetInfo(1.73, 1.73, 0.05, _KITTI_RANGE),
    "nuscenes": DatasetInfo(1.84, 1.84, 0.1, (-50.0, -50.0, -5.0, 50.0, 50.0, 3.0)),
    "waymo": DatasetInfo(0.0, 2.2, 0.05, (-75.2, -75.2, -4.0, 75.2, 75.2, 2.0)),
    # Transfer datasets: SemanticKITTI-like defaults (their sensors sit at similar heights).
    "semanticposs": DatasetInfo(1.73, 1.73, 0.05, _KITTI_RANGE),
    "rellis3d": DatasetInfo(1.73, 1.73, 0.05, _KITTI_RANGE),
    "semanticstf": DatasetInfo(1.73, 1.73, 0.05, _KITTI_RANGE),
    "synlidar": DatasetInfo(1.73, 1.73, 0.05, _KITTI_RANGE),
    "daps3d": DatasetInfo(1.73, 1.73, 0.05, _KITTI_RANGE),
    "kitti_object": DatasetInfo(1.73, 1.73, 0.05, _KITTI_RANGE),
}

DATASETS: dict[str, Callable[..., ScanDataset]] = {}


def register_dataset(name: str, factory: Callable[..., ScanDataset]) -> None:
    """Add a reader under ``name`` (``factory(root, split, load_images=...)``)."""
    DATASETS[name] = factory


for _cls in (SemanticKITTIDataset, NuScenesDataset, WaymoDataset, SemanticPOSSDataset, RELLIS3DDataset,
             SemanticSTFDataset, SynLiDARDataset, DAPS3DDataset, KittiObjectDataset):
    register_dataset(_cls.name, _cls)


def build_dataset(name: str, root, split: str, load_images: bool = False, **kwargs) -> torch.utils.data.Dataset:
    """The reader registered as ``name`` over ``root`` (official layout) for ``split``.

    Returns a ``torch.utils.data.Dataset`` whose items are :class:`~m3net.data.scan.Scan` records.
    """
    if name not in DATASETS:
        raise KeyError(f"unknown dataset {name!r}; registered: {sorted(DATASETS)}")
    return DATASETS[name](root, split, load_images=load_images, **kwargs)
