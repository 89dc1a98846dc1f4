"""SemanticKITTI (odometry layout) and the KITTI object layout used for camera calibration.

SemanticKITTI: ``sequences/XX/{velodyne/*.bin, labels/*.label, image_2/*.png, calib.txt, poses.txt}``;
``lidar2img = P2 · Tr`` (``calib.txt``'s ``Tr`` maps velodyne -> rectified camera 0).
KITTI object: ``training/{velodyne, image_2, calib, label_2}``; ``lidar2img = P2 · R0_rect · Tr_velo_to_cam``.
"""
from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Optional

import numpy as np

from ..labels import load_labelmaps, load_labelmaps_raw
from ..scan import CameraView, DataFormatError, Scan
from .common import (DATASETS, FrameKey, ScanDataset, camera_view, compact_instances, read_kitti_labels, read_points_bin,
                     read_text, scale_intensity, scan_stem)

__all__ = ["KittiObjectDataset", "SemanticKITTIDataset", "parse_kitti_calib", "read_poses"]


def parse_kitti_calib(path: Path, required: tuple[str, ...]) -> dict[str, np.ndarray]:
    """A KITTI calibration text file (``KEY: v1 v2 ...`` lines) -> ``{KEY: float64 array}``."""
    values: dict[str, np.ndarray] = {}
    for line_no, line in enumerate(read_text(path, "calibration file").splitlines(), 1):
        if not line.strip():
            continue
        key, sep, rest = line.partition(":")
        if not sep:
            raise DataFormatError(path, f"line {line_no}: expected 'KEY: numbers', got {line[:40]!r}")
        try:
            values[key.strip()] = np.array([float(x) for x in rest.split()], dtype=np.float64)
        except ValueError as err:
            raise DataFormatError(path, f"line {line_no} ({key.strip()}): {err}") from err
    for key in required:
        expected = 9 if key == "R0_rect" else 12
        if key not in values:
            raise DataFormatError(path, f"calibration entry {key!r} is missing")
        if values[key].size != expected:
            raise DataFormatError(path, f"calibration entry {key!r} has {values[key].size} numbers, expected {expected}")
    return values


def as_homogeneous(matrix: np.ndarray) -> np.ndarray:
    """A 3x3 or 3x4 (flattened or not) matrix -> 4x4."""
    flat = np.asarray(matrix, dtype=np.float64).reshape(-1)
    out = np.eye(4)
    if flat.size == 9:
        out[:3, :3] = flat.reshape(3, 3)
    else:
        out[:3, :] = flat.reshape(3, 4)
    return out


def read_poses(path: Path) -> np.ndarray:
    """``poses.txt`` (one 3x4 row-major matrix per line) -> ``[F, 4, 4]``."""
    rows = []
    for line_no, line in enumerate(read_text(path, "poses file").splitlines(), 1):
        if not line.strip():
            continue
        try:
            values = [float(x) for x in line.split()]
        except ValueError as err:
            raise DataFormatError(path, f"line {line_no}: {err}") from err
        if len(values) != 12:
            raise DataFormatError(path, f"line {line_no}: poses need 12 numbers per line, got {len(values)}")
        rows.append(values)
    poses = np.tile(np.eye(4), (len(rows), 1, 1))
    poses[:, :3, :] = np.asarray(rows, dtype=np.float64).reshape(-1, 3, 4)
    return poses


@dataclass(frozen=True)
class KittiStyleLayout:
    """Where a SemanticKITTI-style dataset keeps its files and how they are encoded."""

    velodyne_dir: str = "velodyne"
    labels_dir: str = "labels"
    point_columns: int = 4
    label_dtype: type = np.uint32
    semantic_bits: Optional[int] = 16  # None: the label value is the semantic id
    intensity_divisor: float = 1.0  # full-scale raw intensity


@DATASETS.register()
class SemanticKITTIDataset(ScanDataset):
    """SemanticKITTI and the datasets that copy its layout (see ``transfer.py``)."""

    name = "semantickitti"
    layout = KittiStyleLayout()
    camera_name = "image_2"

    def __init__(self, root, split: str = "train", load_images: bool = False):
        super().__init__(root, split, load_images, load_labelmaps([self.name])[self.name])
        self._calib_cache: dict[Path, Optional[np.ndarray]] = {}

    # -- frame listing ------------------------------------------------------------------------
    def split_sequences(self) -> list[str]:
        splits = load_labelmaps_raw()[self.name]["splits"]
        key = {"val": "valid", "validation": "valid"}.get(self.split, self.split)
        if key not in splits:
            raise ValueError(f"{self.name}: unknown split {self.split!r}; use one of {sorted(splits)}")
        return [f"{int(s):02d}" for s in splits[key]]

    def sequence_root(self) -> Path:
        return self.root / "sequences" if (self.root / "sequences").is_dir() else self.root

    def list_frames(self) -> list[tuple[Path, str]]:
        frames = []
        base = self.sequence_root()
        for seq in self.split_sequences():
            velodyne = base / seq / self.layout.velodyne_dir
            frames += [(path, seq) for path in sorted(velodyne.glob("*.bin"))]
        return frames

    def frame_key(self, index: int) -> FrameKey:
        """``<sequence>/<stem>``, in the sequence's group (semantic-kitti-api's ``sequences/XX/``)."""
        bin_path, seq = self.frames[index]
        return FrameKey(f"{seq}/{bin_path.name}", scan_stem(bin_path), str(seq))

    # -- reading ------------------------------------------------------------------------------
    def label_path(self, bin_path: Path) -> Path:
        return bin_path.parent.parent / self.layout.labels_dir / (bin_path.stem + ".label")

    def read_labels(self, bin_path: Path, num_points: int):
        label_path = self.label_path(bin_path)
        if not label_path.exists():
            if label_path.parent.is_dir():  # a labelled sequence: its points would silently count as unlabelled
                raise DataFormatError(label_path, f"missing label file of {bin_path.name} (its sequence has a "
                                                  f"{self.layout.labels_dir}/ folder); restore it or remove the scan")
            return None, None  # test split: no labels
        raw_sem, raw_inst = read_kitti_labels(label_path, num_points, self.layout.label_dtype, self.layout.semantic_bits)
        semantic = self.label_map.map(raw_sem, str(label_path))
        instance = None
        if raw_inst is not None:
            instance = compact_instances(semantic, raw_inst, self.label_map.thing_mask)
        return semantic, instance

    def sequence_lidar2img(self, seq_dir: Path) -> Optional[np.ndarray]:
        """``P2 · Tr`` from ``calib.txt``; None when the sequence has no camera."""
        if seq_dir not in self._calib_cache:
            calib_path = seq_dir / "calib.txt"
            matrix = None
            if (seq_dir / self.camera_name).is_dir():  # images present: calibration is required
                calib = parse_kitti_calib(calib_path, ("P2", "Tr"))
                matrix = as_homogeneous(calib["P2"]) @ as_homogeneous(calib["Tr"])
            self._calib_cache[seq_dir] = matrix
        return self._calib_cache[seq_dir]

    def cameras(self, bin_path: Path) -> list[CameraView]:
        seq_dir = bin_path.parent.parent
        lidar2img = self.sequence_lidar2img(seq_dir)
        if lidar2img is None:
            return []
        image_path = seq_dir / self.camera_name / (bin_path.stem + ".png")
        return [camera_view(self.camera_name, image_path, lidar2img, self.load_images)]

    def read_frame(self, frame: tuple[Path, str]) -> Scan:
        bin_path, seq = frame
        raw = read_points_bin(bin_path, self.layout.point_columns)
        semantic, instance = self.read_labels(bin_path, raw.shape[0])
        return Scan(
            points=np.ascontiguousarray(raw[:, :3]),
            features=scale_intensity(raw[:, 3], self.layout.intensity_divisor),
            semantic=semantic,
            instance=instance,
            dataset=self.name,
            cameras=self.cameras(bin_path),
            source=str(bin_path),
            frame_id=f"{seq}/{bin_path.stem}",
        )


@DATASETS.register()
class KittiObjectDataset(ScanDataset):
    """KITTI object-detection layout (``training/`` or ``testing/``): points + front camera, no labels."""

    name = "kitti_object"

    def __init__(self, root, split: str = "training", load_images: bool = False):
        super().__init__(root, split, load_images, None)

    def list_frames(self) -> list[Path]:
        return sorted((self.root / self.split / "velodyne").glob("*.bin"))

    def read_frame(self, bin_path: Path) -> Scan:
        raw = read_points_bin(bin_path, 4)
        split_dir = bin_path.parent.parent
        calib = parse_kitti_calib(split_dir / "calib" / (bin_path.stem + ".txt"), ("P2", "R0_rect", "Tr_velo_to_cam"))
        lidar2img = as_homogeneous(calib["P2"]) @ as_homogeneous(calib["R0_rect"]) @ as_homogeneous(calib["Tr_velo_to_cam"])
        image_path = split_dir / "image_2" / (bin_path.stem + ".png")
        return Scan(
            points=np.ascontiguousarray(raw[:, :3]),
            features=scale_intensity(raw[:, 3], 1.0),
            semantic=None,
            instance=None,
            dataset=self.name,
            cameras=[camera_view("image_2", image_path, lidar2img, self.load_images)],
            source=str(bin_path),
            frame_id=bin_path.stem,
        )
