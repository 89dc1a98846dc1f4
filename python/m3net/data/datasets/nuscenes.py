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

from ..._safe_io import UnsafePathError, safe_component
from ..labels import LabelMap, load_labelmaps
from ..scan import DataFormatError, Scan
from .common import DATASETS, FrameKey, ScanDataset, camera_view, compact_instances, load_npz_array, read_points_bin, require_file, scale_intensity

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


class _Record(dict):
    """One row of a nuScenes table: a missing field is a DataFormatError naming the table file."""

    __slots__ = ("table",)

    def __missing__(self, key):
        raise DataFormatError(self.table, f"record {dict.get(self, 'token', '?')!r} has no field {key!r}")


def _pose(record: _Record) -> np.ndarray:
    """:func:`rigid_transform` of a calibrated_sensor / ego_pose record, its numbers checked first."""
    rotation, translation = record["rotation"], record["translation"]
    try:
        q, t = np.asarray(rotation, dtype=np.float64), np.asarray(translation, dtype=np.float64)
        valid = q.shape == (4,) and t.shape == (3,) and np.isfinite(q).all() and np.isfinite(t).all() and np.linalg.norm(q) > 0
    except (TypeError, ValueError):
        valid = False
    if not valid:
        raise DataFormatError(record.table, f"record {record.get('token')!r}: rotation must be a non-zero quaternion "
                                            f"(4 numbers) and translation 3 numbers, got {rotation!r} and {translation!r}")
    return rigid_transform({"rotation": q, "translation": t})


def _check_token(record: _Record, field: str = "token") -> str:
    """A record's token: a non-empty string that is a plain file name (tokens name output files)."""
    token = record[field]
    try:
        return safe_component(token, field)
    except UnsafePathError as err:
        raise DataFormatError(record.table, f"record {dict.get(record, 'token', '?')!r}: {field} must be a plain "
                                            f"string of letters and digits ({err})") from None


def _check_timestamp(record: _Record) -> None:
    value = record["timestamp"]
    if isinstance(value, bool) or not isinstance(value, (int, float)) or value != value:
        raise DataFormatError(record.table, f"record {record.get('token')!r}: timestamp must be a number, got {value!r}")


@DATASETS.register()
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

    def _table_path(self, name: str) -> Path:
        return self.root / self.version / f"{name}.json"

    def _table(self, name: str, required: bool = True) -> list[_Record]:
        path = self._table_path(name)
        if not path.is_file():
            if required:
                raise DataFormatError(path, "missing nuScenes table")
            return []
        try:
            rows = json.loads(path.read_text(encoding="utf-8"))
        except (json.JSONDecodeError, UnicodeDecodeError) as err:
            raise DataFormatError(path, f"invalid JSON ({err})") from err
        if not isinstance(rows, list) or not all(isinstance(row, dict) for row in rows):
            raise DataFormatError(path, f"a nuScenes table is a JSON list of records, got {type(rows).__name__}")
        records = []
        for row in rows:
            record = _Record(row)
            record.table = path
            records.append(record)
        return records

    def _by_token(self, name: str, required: bool = True) -> dict[str, _Record]:
        return {_check_token(record): record for record in self._table(name, required)}

    @staticmethod
    def _follow(record: _Record, field: str, index: dict[str, _Record], target: str) -> _Record:
        """The record that ``record[field]`` points to in table ``target``; a dangling token names both tables."""
        token = record[field]
        try:
            return index[token]
        except (KeyError, TypeError):
            raise DataFormatError(record.table, f"record {record.get('token')!r}: {field} {token!r} matches no "
                                                f"record of {target}.json") from None

    def list_frames(self) -> list[dict]:
        self.version = self._resolve_version()
        split = self.split
        if self.version.endswith("mini") and split in ("train", "val"):
            split = "mini_" + split
        self.calibrated = self._by_token("calibrated_sensor")
        self.ego_poses = self._by_token("ego_pose")
        sensors = self._by_token("sensor")
        scenes = self._by_token("scene")
        samples = self._by_token("sample")
        self.label_map = self._label_map_from_categories()
        self.lidarseg = {_check_token(r, "sample_data_token"): r for r in self._table("lidarseg", required=False)}
        self.panoptic = {_check_token(r, "sample_data_token"): r for r in self._table("panoptic", required=False)}

        keyframes: dict[str, dict[str, _Record]] = {}
        for sd in self._table("sample_data"):
            if not sd.get("is_key_frame", False):
                continue
            _check_token(sd)  # names the submission files: one plain file name, nothing else
            calibrated = self._follow(sd, "calibrated_sensor_token", self.calibrated, "calibrated_sensor")
            channel = self._follow(calibrated, "sensor_token", sensors, "sensor")["channel"]
            self._follow(sd, "ego_pose_token", self.ego_poses, "ego_pose")
            self._follow(sd, "sample_token", samples, "sample")
            keyframes.setdefault(sd["sample_token"], {})[channel] = sd
        for sample in samples.values():
            _check_timestamp(sample)
        frames = []
        for token, sample in sorted(samples.items(), key=lambda kv: kv[1]["timestamp"]):
            scene_name = self._follow(sample, "scene_token", scenes, "scene")["name"]
            channels = keyframes.get(token, {})
            if scene_split(self.version, scene_name) != split or "LIDAR_TOP" not in channels:
                continue
            frames.append({"sample": token, "scene": scene_name, "channels": channels})
        return frames

    def frame_key(self, index: int) -> FrameKey:
        """The LiDAR ``sample_data`` token: what the devkit's submission files are named by."""
        token = self.frames[index]["channels"]["LIDAR_TOP"]["token"]
        return FrameKey(token, token)

    def _label_map_from_categories(self) -> LabelMap:
        categories = self._table("category", required=False)
        base = load_labelmaps([self.name])[self.name]
        if not categories:
            return base
        if any("index" not in c for c in categories):  # pre-lidarseg category.json: keep the shipped table
            return base
        path = self._table_path("category")
        index_to_name: dict[int, str] = {}
        for c in categories:
            index = c["index"]
            if isinstance(index, bool) or not isinstance(index, int) or not 0 <= index < 256:
                # lidarseg label files are uint8: an index outside 0..255 can never occur in them
                raise DataFormatError(path, f"category 'index' must be an integer 0..255 (category {c.get('name')!r} has {index!r})")
            if index in index_to_name:
                raise DataFormatError(path, f"category index {index} is used twice ({index_to_name[index]!r} and "
                                            f"{c.get('name')!r}): the label files could not be read unambiguously")
            index_to_name[index] = str(c["name"])
        return base.with_raw_names(index_to_name)

    # -- frames -------------------------------------------------------------------------------
    def _sensor_to_global(self, sd: _Record) -> np.ndarray:
        calib = _pose(self.calibrated[sd["calibrated_sensor_token"]])
        ego = _pose(self.ego_poses[sd["ego_pose_token"]])
        return ego @ calib

    def lidar2img(self, lidar_sd: _Record, cam_sd: _Record) -> np.ndarray:
        """lidar -> ego(t_lidar) -> global -> ego(t_cam) -> camera -> image, as one 4x4 matrix."""
        lidar2global = self._sensor_to_global(lidar_sd)
        cam2global = self._sensor_to_global(cam_sd)
        calibrated = self.calibrated[cam_sd["calibrated_sensor_token"]]
        given = calibrated.get("camera_intrinsic")
        try:
            intrinsic = np.asarray(given or [], dtype=np.float64)
        except (TypeError, ValueError):
            intrinsic = np.zeros(0)
        if intrinsic.shape != (3, 3) or not np.isfinite(intrinsic).all():
            raise DataFormatError(calibrated.table, f"record {calibrated.get('token')!r} (camera {cam_sd['filename']}): "
                                                    f"camera_intrinsic must be 3x3 numbers, got {given!r}")
        viewpad = np.eye(4)
        viewpad[:3, :3] = intrinsic
        return viewpad @ np.linalg.inv(cam2global) @ lidar2global

    def _labels(self, lidar_token: str, num_points: int):
        if lidar_token in self.panoptic:
            path = self.root / self.panoptic[lidar_token]["filename"]
            raw = load_npz_array(path, "data", "panoptic label file", kinds="iu").astype(np.int64).reshape(-1)
            if raw.shape[0] != num_points:
                raise DataFormatError(path, f"{raw.shape[0]} labels but the point cloud has {num_points} points")
            semantic = self.label_map.map(raw // 1000, str(path))
            return semantic, compact_instances(semantic, raw % 1000, self.label_map.thing_mask)
        if lidar_token in self.lidarseg:
            path = require_file(self.root / self.lidarseg[lidar_token]["filename"], "lidarseg label file")
            raw = np.fromfile(path, dtype=np.uint8)
            if raw.shape[0] != num_points:
                raise DataFormatError(path, f"{raw.shape[0]} labels but the point cloud has {num_points} points")
            return self.label_map.map(raw, str(path)), None
        return None, None

    @staticmethod
    def _image_hw(cam_sd: _Record) -> Optional[tuple[int, int]]:
        """The camera's (H, W) from sample_data.json, or None when the table leaves it out (0 / absent)."""
        if not cam_sd.get("height"):
            return None
        try:
            return int(cam_sd["height"]), int(cam_sd["width"])
        except (TypeError, ValueError) as err:
            raise DataFormatError(cam_sd.table, f"record {cam_sd.get('token')!r}: height/width must be integers ({err})") from err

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
            cameras.append(camera_view(channel, self.root / cam_sd["filename"], self.lidar2img(lidar_sd, cam_sd),
                                       self.load_images, self._image_hw(cam_sd)))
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
