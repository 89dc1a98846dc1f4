"""nuScenes v1.0 (trainval / mini / test) with lidarseg and panoptic labels, read from the JSON tables.

Layout: ``<root>/<version>/{scene,sample,sample_data,calibrated_sensor,ego_pose,sensor,category,
lidarseg,panoptic}.json``, ``samples/LIDAR_TOP/*.pcd.bin`` (5 float32: x, y, z, intensity 0-255,
ring), ``samples/CAM_*/*.jpg``, ``lidarseg/<version>/<sd_token>_lidarseg.bin`` (uint8 per point),
``panoptic/<version>/<sd_token>_panoptic.npz`` (key ``data``: uint16 = category index·1000 + instance).

The raw-id map is built from ``category.json`` (``index`` -> ``name``), names mapped with the
shipped label map, as the devkit's class mapper does. Each camera gets the full chain
lidar -> ego(lidar time) -> global -> ego(camera time) -> camera -> image.
"""
from __future__ import annotations

import json
from pathlib import Path
from typing import Optional

import numpy as np

from ..labels import LabelMap, load_labelmaps
from ..scan import DataFormatError, Scan
from .common import ScanDataset, camera_view, compact_instances, read_points_bin, require_file, scale_intensity

__all__ = ["CAMERA_CHANNELS", "NuScenesDataset", "quaternion_to_matrix", "rigid_transform", "scene_split"]

CAMERA_CHANNELS = ("CAM_FRONT", "CAM_FRONT_RIGHT", "CAM_FRONT_LEFT", "CAM_BACK", "CAM_BACK_LEFT", "CAM_BACK_RIGHT")

# nuscenes-devkit python-sdk/nuscenes/utils/splits.py: the 150 val scenes (train = the other 700
# trainval scenes) and the v1.0-mini splits. Stored as inclusive scene-number ranges.
_VAL_RANGES = [
    (3, 3), (12, 18), (35, 36), (38, 39), (92, 110), (221, 221), (268, 278), (329, 332), (344, 346),
    (519, 524), (552, 565), (625, 627), (629, 630), (632, 638), (770, 771), (775, 775), (777, 778),
    (780, 784), (794, 800), (802, 802), (904, 917), (919, 931), (962, 963), (966, 969), (971, 972),
    (1059, 1073),
]
VAL_SCENES = frozenset(f"scene-{i:04d}" for lo, hi in _VAL_RANGES for i in range(lo, hi + 1))
MINI_TRAIN = frozenset(["scene-0061", "scene-0553", "scene-0655", "scene-0757", "scene-0796", "scene-1077", "scene-1094", "scene-1100"])
MINI_VAL = frozenset(["scene-0103", "scene-0916"])


def scene_split(version: str, scene_name: str) -> str:
    """The official split of a scene: train / val (trainval), mini_train / mini_val, test."""
    if version.endswith("mini"):
        return "mini_train" if scene_name in MINI_TRAIN else "mini_val" if scene_name in MINI_VAL else "unassigned"
    if version.endswith("test"):
        return "test"
    return "val" if scene_name in VAL_SCENES else "train"


def quaternion_to_matrix(q) -> np.ndarray:
    """Unit quaternion ``(w, x, y, z)`` -> 3x3 rotation."""
    w, x, y, z = np.asarray(q, dtype=np.float64) / np.linalg.norm(q)
    return np.array([
        [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
        [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
        [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)],
    ])


def rigid_transform(record: dict) -> np.ndarray:
    """A calibrated_sensor / ego_pose record (``rotation`` wxyz, ``translation``) -> 4x4 child->parent."""
    out = np.eye(4)
    out[:3, :3] = quaternion_to_matrix(record["rotation"])
    out[:3, 3] = record["translation"]
    return out


class NuScenesDataset(ScanDataset):
    """Keyframe LIDAR_TOP sweeps of one split. ``split``: train, val, test, mini_train, mini_val.

    ``train`` / ``val`` fall back to ``mini_train`` / ``mini_val`` when only v1.0-mini is on disk.
    """

    name = "nuscenes"

    def __init__(self, root, split: str = "train", load_images: bool = False, version: Optional[str] = None):
        self.version = version
        super().__init__(root, split, load_images, load_labelmaps([self.name])[self.name])

    # -- tables -------------------------------------------------------------------------------
    def _resolve_version(self) -> str:
        if self.version:
            return self.version
        wanted = {"test": ["v1.0-test"], "mini_train": ["v1.0-mini"], "mini_val": ["v1.0-mini"]}.get(
            self.split, ["v1.0-trainval", "v1.0-mini"]
        )
        for version in wanted:
            if (self.root / version).is_dir():
                return version
        raise FileNotFoundError(f"{self.root}: none of {wanted} found for split {self.split!r}")

    def _table(self, name: str, required: bool = True) -> list:
        path = self.root / self.version / f"{name}.json"
        if not path.is_file():
            if required:
                raise DataFormatError(path, "missing nuScenes table")
            return []
        try:
            return json.loads(path.read_text())
        except json.JSONDecodeError as err:
            raise DataFormatError(path, f"invalid JSON ({err})") from err

    def list_frames(self) -> list[dict]:
        self.version = self._resolve_version()
        split = self.split
        if self.version.endswith("mini") and split in ("train", "val"):
            split = "mini_" + split
        by_token = lambda rows: {r["token"]: r for r in rows}  # noqa: E731
        self.calibrated = by_token(self._table("calibrated_sensor"))
        self.ego_poses = by_token(self._table("ego_pose"))
        sensors = by_token(self._table("sensor"))
        scenes = by_token(self._table("scene"))
        samples = by_token(self._table("sample"))
        self.label_map = self._label_map_from_categories()
        self.lidarseg = {r["sample_data_token"]: r["filename"] for r in self._table("lidarseg", required=False)}
        self.panoptic = {r["sample_data_token"]: r["filename"] for r in self._table("panoptic", required=False)}

        keyframes: dict[str, dict[str, dict]] = {}
        for sd in self._table("sample_data"):
            if not sd.get("is_key_frame", False):
                continue
            channel = sensors[self.calibrated[sd["calibrated_sensor_token"]]["sensor_token"]]["channel"]
            keyframes.setdefault(sd["sample_token"], {})[channel] = sd
        frames = []
        for token, sample in sorted(samples.items(), key=lambda kv: kv[1]["timestamp"]):
            scene_name = scenes[sample["scene_token"]]["name"]
            channels = keyframes.get(token, {})
            if scene_split(self.version, scene_name) != split or "LIDAR_TOP" not in channels:
                continue
            frames.append({"sample": token, "scene": scene_name, "channels": channels})
        return frames

    def _label_map_from_categories(self) -> LabelMap:
        categories = self._table("category", required=False)
        base = load_labelmaps([self.name])[self.name]
        if not categories:
            return base
        if any("index" not in c for c in categories):  # pre-lidarseg category.json: keep the shipped table
            return base
        return base.with_raw_names({int(c["index"]): c["name"] for c in categories})

    # -- frames -------------------------------------------------------------------------------
    def _sensor_to_global(self, sd: dict) -> np.ndarray:
        calib = rigid_transform(self.calibrated[sd["calibrated_sensor_token"]])
        ego = rigid_transform(self.ego_poses[sd["ego_pose_token"]])
        return ego @ calib

    def lidar2img(self, lidar_sd: dict, cam_sd: dict) -> np.ndarray:
        """lidar -> ego(t_lidar) -> global -> ego(t_cam) -> camera -> image, as one 4x4 matrix."""
        lidar2global = self._sensor_to_global(lidar_sd)
        cam2global = self._sensor_to_global(cam_sd)
        intrinsic = self.calibrated[cam_sd["calibrated_sensor_token"]].get("camera_intrinsic") or []
        if np.asarray(intrinsic).shape != (3, 3):
            raise DataFormatError(self.root / self.version / "calibrated_sensor.json",
                                  f"camera {cam_sd['filename']}: camera_intrinsic must be 3x3, got {intrinsic!r}")
        viewpad = np.eye(4)
        viewpad[:3, :3] = intrinsic
        return viewpad @ np.linalg.inv(cam2global) @ lidar2global

    def _labels(self, lidar_token: str, num_points: int):
        if lidar_token in self.panoptic:
            path = require_file(self.root / self.panoptic[lidar_token], "panoptic label file")
            with np.load(path, allow_pickle=False) as npz:
                if "data" not in npz:
                    raise DataFormatError(path, "panoptic .npz has no 'data' array")
                raw = npz["data"].astype(np.int64).reshape(-1)
            if raw.shape[0] != num_points:
                raise DataFormatError(path, f"{raw.shape[0]} labels but the point cloud has {num_points} points")
            semantic = self.label_map.map(raw // 1000, str(path))
            return semantic, compact_instances(semantic, raw % 1000, self.label_map.thing_mask)
        if lidar_token in self.lidarseg:
            path = require_file(self.root / self.lidarseg[lidar_token], "lidarseg label file")
            raw = np.fromfile(path, dtype=np.uint8)
            if raw.shape[0] != num_points:
                raise DataFormatError(path, f"{raw.shape[0]} labels but the point cloud has {num_points} points")
            return self.label_map.map(raw, str(path)), None
        return None, None

    def read_frame(self, frame: dict) -> Scan:
        lidar_sd = frame["channels"]["LIDAR_TOP"]
        bin_path = self.root / lidar_sd["filename"]
        raw = read_points_bin(bin_path, 5)
        semantic, instance = self._labels(lidar_sd["token"], raw.shape[0])
        cameras = []
        for channel in CAMERA_CHANNELS:
            cam_sd = frame["channels"].get(channel)
            if cam_sd is None:
                continue
            expected = (cam_sd["height"], cam_sd["width"]) if cam_sd.get("height") else None
            cameras.append(camera_view(channel, self.root / cam_sd["filename"], self.lidar2img(lidar_sd, cam_sd),
                                       self.load_images, expected))
        return Scan(
            points=np.ascontiguousarray(raw[:, :3]),
            features=scale_intensity(raw[:, 3], 255.0),
            semantic=semantic,
            instance=instance,
            dataset=self.name,
            cameras=cameras,
            source=str(bin_path),
            frame_id=frame["sample"],
            meta={"scene": frame["scene"], "timestamp": lidar_sd["timestamp"], "lidar_token": lidar_sd["token"]},
        )
