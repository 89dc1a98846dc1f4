"""nuScenes files: ``.pcd.bin`` points, lidarseg ``.bin`` / panoptic ``.npz`` labels, challenge-id submissions."""
from __future__ import annotations

import json
from pathlib import Path
from typing import Optional

import numpy as np

from m3net._io import atomic_write, atomic_write_text
from m3net._safe_io import safe_component

from ...labels import LabelMap
from ...scan import DataFormatError
from ..common import FrameKey, load_npz_array, read_points_bin, scale_intensity
from .base import FILE_FORMATS, FileFormat, PredictionPaths, check_label_count

__all__ = ["NUSCENES_SUBMISSION_META", "NuScenesFormat"]

# The nuscenes-devkit's submission.json "meta" block. m3net segments from the LiDAR alone at test time
# (cameras and text only shape training), so use_camera is false; edit the file if your run differs.
NUSCENES_SUBMISSION_META = {"use_camera": False, "use_lidar": True, "use_radar": False, "use_map": False,
                            "use_external": False}


@FILE_FORMATS.register("nuscenes")
class NuScenesFormat(FileFormat):
    """Points: 5 float32 columns (x, y, z, intensity 0..255, ring). Ground truth: lidarseg uint8
    general-class ids, or a panoptic ``.npz`` (``class * 1000 + instance``); submissions: uint8
    challenge ids 1..16 (0 = none)."""

    def read_points(self, path: Path, dataset: str) -> tuple[np.ndarray, np.ndarray]:
        raw = read_points_bin(path, 5)
        return raw[:, :3], scale_intensity(raw[:, 3], 255.0)

    def read_labels(self, path: Path, dataset: str, num_points: int, submission: bool) -> np.ndarray:
        label_map = self.label_map(dataset)
        if path.suffix == ".npz":
            raw = load_npz_array(path, "data", "panoptic label file", kinds="iu").astype(np.int64).reshape(-1) // 1000
        else:
            raw = np.fromfile(path, dtype=np.uint8).astype(np.int64)
        check_label_count(path, raw, num_points)
        if not submission:
            return label_map.map(raw, str(path))
        if raw.size and int(raw.max()) > label_map.num_classes:
            raise DataFormatError(path, f"challenge id {int(raw.max())} > {label_map.num_classes}: not a nuScenes "
                                        "lidarseg submission file (ids 1..16, 0 = none)")
        return raw - 1

    def encode_semantic(self, train_ids: np.ndarray, dataset: str, label_map: Optional[LabelMap] = None) -> np.ndarray:
        return (np.asarray(train_ids, dtype=np.int64).reshape(-1) + 1).astype(np.uint8)

    def prediction_name(self, stem: str) -> str:
        return f"{stem}_lidarseg.bin"

    # submissions ------------------------------------------------------------------------------
    def prediction_paths(self, out: Path, key: FrameKey, split: Optional[str]) -> PredictionPaths:
        """A dataset root's split: the devkit's ``lidarseg/<split>/<token>_lidarseg.bin`` (+
        ``panoptic/<split>/<token>_panoptic.npz``); loose files: flat, named by file stem."""
        stem = safe_component(key.stem, "nuScenes sample_data token")  # a token read from a table names the files
        if split is None:
            return PredictionPaths(out / self.prediction_name(stem), out / f"{stem}_panoptic.npz")
        return PredictionPaths(out / "lidarseg" / split / self.prediction_name(stem),
                               out / "panoptic" / split / f"{stem}_panoptic.npz")

    def write_prediction(self, paths: PredictionPaths, semantic: np.ndarray, instance: Optional[np.ndarray],
                         dataset: str, label_map: LabelMap) -> list[Path]:
        """With instances also the panoptic ``.npz`` (key ``data``, ``category * 1000 + instance``)."""
        from ...panoptic_format import encode_nuscenes_panoptic

        written = super().write_prediction(paths, semantic, None, dataset, label_map)
        if instance is not None and paths.panoptic is not None:
            encoded = encode_nuscenes_panoptic(semantic, instance, label_map)
            written.append(atomic_write(paths.panoptic, lambda handle: np.savez_compressed(handle, data=encoded)))
        return written

    def submission_files(self, out: Path, split: Optional[str]) -> list[Path]:
        """A dataset root's split: ``<split>/submission.json`` (the ``meta`` block)."""
        if split is None:
            return []
        path = out / split / "submission.json"
        atomic_write_text(path, json.dumps({"meta": NUSCENES_SUBMISSION_META}, indent=2) + "\n")
        return [path]
