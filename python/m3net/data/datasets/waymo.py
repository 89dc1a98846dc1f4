"""Waymo Open in the widely used preprocessed layout (Pointcept's ``preprocess_waymo.py``).

Layout: ``<root>/{training,validation,testing}/<segment>/<timestamp>/``
- ``coord.npy`` float32 [N, 3] in the vehicle frame (origin on the ground under the rear axle);
- ``strength.npy`` [N, 1] = tanh(intensity) (a second column, elongation, is accepted and ignored);
- ``segment.npy`` int [N]: ALREADY raw-1 (0..21, -1 = TYPE_UNDEFINED / unlabelled lidar);
- ``pose.npy`` [4, 4] vehicle -> global.
m3net extensions (absent from Pointcept's export, optional): ``instance.npy`` int [N];
``<segment>/calib.json`` with the five cameras in the ``CameraCalibration`` proto's terms
(``name``, ``intrinsic`` [f_u, f_v, c_u, c_v, k1, k2, p1, p2, k3], ``extrinsic`` 4x4 camera ->
vehicle, ``width``, ``height``) and ``<timestamp>/images/<name>.{jpg,png}``.
:func:`camera_calibrations_from_tfrecord` writes that calib from an official ``.tfrecord``.
Lens distortion is ignored by the pinhole ``lidar2img``.
"""
from __future__ import annotations

import json
import struct
from pathlib import Path
from typing import Iterator

import numpy as np

from ..labels import load_labelmaps
from ..scan import EMPTY_SCAN, DataFormatError, Scan
from .common import DATASETS, FrameKey, ScanDataset, camera_view, compact_instances, load_npy, require_file, scale_intensity

__all__ = ["CAMERA_NAMES", "WaymoDataset", "camera_calibrations_from_tfrecord", "read_waymo_points", "waymo_lidar2img"]

CAMERA_NAMES = {1: "FRONT", 2: "FRONT_LEFT", 3: "FRONT_RIGHT", 4: "SIDE_LEFT", 5: "SIDE_RIGHT"}
SPLIT_DIRS = {"train": "training", "training": "training", "val": "validation", "validation": "validation",
              "test": "testing", "testing": "testing"}

# Waymo camera frame: x forward, y left, z up. Optical frame: x right, y down, z forward.
_VEHICLE_CAM_TO_OPTICAL = np.array([[0, -1, 0, 0], [0, 0, -1, 0], [1, 0, 0, 0], [0, 0, 0, 1]], dtype=np.float64)


def waymo_lidar2img(intrinsic, extrinsic_cam_to_vehicle) -> np.ndarray:
    """Pinhole vehicle -> pixel 4x4 matrix from a ``CameraCalibration``'s intrinsic and extrinsic."""
    fu, fv, cu, cv = (float(x) for x in list(intrinsic)[:4])
    k = np.array([[fu, 0, cu, 0], [0, fv, cv, 0], [0, 0, 1, 0], [0, 0, 0, 1]], dtype=np.float64)
    extrinsic = np.asarray(extrinsic_cam_to_vehicle, dtype=np.float64).reshape(4, 4)
    return k @ _VEHICLE_CAM_TO_OPTICAL @ np.linalg.inv(extrinsic)


def _per_point(path: Path, values: np.ndarray, num_points: int) -> np.ndarray:
    """``values`` as ``[N]`` (a ``[N, 1]`` column is accepted), or DataFormatError naming ``path``."""
    if values.ndim == 2 and values.shape[1] == 1:
        values = values[:, 0]
    if values.shape != (num_points,):
        raise DataFormatError(path, f"shape {values.shape} but coord.npy has {num_points} points "
                                    f"(expected [{num_points}] or [{num_points}, 1])")
    return values


def read_waymo_points(frame_dir) -> tuple[np.ndarray, np.ndarray]:
    """A frame folder's ``coord.npy`` + ``strength.npy`` -> (points ``[N, 3]`` float32, features ``[N, 1]``)."""
    frame_dir = Path(frame_dir)
    coord_path, strength_path = frame_dir / "coord.npy", frame_dir / "strength.npy"
    coord = load_npy(coord_path, "coord.npy", kinds="f")
    if coord.ndim != 2 or coord.shape[1] != 3:
        raise DataFormatError(coord_path, f"expected [N, 3] coordinates, got shape {coord.shape}")
    n = coord.shape[0]
    if n == 0:
        raise DataFormatError(coord_path, EMPTY_SCAN)
    coord = np.ascontiguousarray(coord, dtype=np.float32)
    if not np.isfinite(coord).all():
        raise DataFormatError(coord_path, "coordinates contain NaN/inf")
    strength = load_npy(strength_path, "strength.npy", kinds="f")
    columns = strength.reshape(-1, 1) if strength.ndim == 1 else strength
    if columns.ndim != 2 or columns.shape[0] != n or not 1 <= columns.shape[1] <= 2:
        raise DataFormatError(strength_path, f"shape {strength.shape} but coord.npy has {n} points "
                                             f"(expected [{n}, 1] intensity or [{n}, 2] intensity + elongation)")
    intensity = columns[:, 0]
    if not np.isfinite(intensity).all():
        raise DataFormatError(strength_path, "intensity contains NaN/inf")
    return coord, scale_intensity(intensity, 1.0)


@DATASETS.register()
class WaymoDataset(ScanDataset):
    name = "waymo"

    def __init__(self, root, split: str = "train", load_images: bool = False):
        super().__init__(root, split, load_images, load_labelmaps([self.name])[self.name])

    def list_frames(self) -> list[Path]:
        if self.split not in SPLIT_DIRS:
            raise ValueError(f"waymo: unknown split {self.split!r}; use train, val or test")
        return sorted(p.parent for p in (self.root / SPLIT_DIRS[self.split]).glob("*/*/coord.npy"))

    def frame_key(self, index: int) -> FrameKey:
        """``<segment>/<frame>``, in the segment's group."""
        frame_dir = self.frames[index]
        return FrameKey(f"{frame_dir.parent.name}/{frame_dir.name}", frame_dir.name, frame_dir.parent.name)

    def _cameras(self, frame_dir: Path) -> list:
        calib_path = frame_dir.parent / "calib.json"
        images = frame_dir / "images"
        if not calib_path.is_file():
            if images.is_dir():
                raise DataFormatError(calib_path, "missing calibration for the frame's camera images")
            return []
        try:
            calib = json.loads(calib_path.read_text())
            views = []
            for cam in calib["cameras"]:
                candidates = [images / f"{cam['name']}{ext}" for ext in (".jpg", ".png")]
                image_path = next((path for path in candidates if path.is_file()), None)
                if image_path is None:
                    if self.load_images:
                        raise DataFormatError(images, f"missing camera image {candidates[0].name} or {candidates[1].name}")
                    image_path = candidates[0]  # LiDAR-only copy: camera_view takes the calibrated size
                views.append(camera_view(cam["name"], image_path, waymo_lidar2img(cam["intrinsic"], cam["extrinsic"]),
                                         self.load_images, (int(cam["height"]), int(cam["width"]))))
            return views
        except (KeyError, TypeError, ValueError, json.JSONDecodeError) as err:
            if isinstance(err, DataFormatError):
                raise
            raise DataFormatError(calib_path, f"malformed camera calibration ({err!r})") from err

    def read_frame(self, frame_dir: Path) -> Scan:
        coord, features = read_waymo_points(frame_dir)
        n = coord.shape[0]
        semantic = instance = None
        seg_path = frame_dir / "segment.npy"
        if seg_path.is_file():
            seg = _per_point(seg_path, load_npy(seg_path, "segment.npy", kinds="iu"), n).astype(np.int64)
            # segment.npy is raw-1 already: shift back to raw ids and use the one raw -> train map.
            semantic = self.label_map.map(seg + 1, str(seg_path))
            inst_path = frame_dir / "instance.npy"
            if inst_path.is_file():
                raw_inst = _per_point(inst_path, load_npy(inst_path, "instance.npy", kinds="iu"), n)
                instance = compact_instances(semantic, raw_inst.astype(np.int64), self.label_map.thing_mask)
        pose_path = frame_dir / "pose.npy"
        meta = {"segment": frame_dir.parent.name, "timestamp": frame_dir.name}
        if pose_path.is_file():
            pose = load_npy(pose_path, "pose.npy", kinds="f")
            if pose.size != 16 or not np.isfinite(pose).all():
                raise DataFormatError(pose_path, f"expected a finite 4x4 vehicle -> global pose, got shape {pose.shape}")
            meta["pose"] = pose.astype(np.float64).reshape(4, 4)
        return Scan(
            points=coord,
            features=features,
            semantic=semantic,
            instance=instance,
            dataset=self.name,
            cameras=self._cameras(frame_dir),
            source=str(frame_dir / "coord.npy"),
            frame_id=f"{frame_dir.parent.name}/{frame_dir.name}",
            meta=meta,
        )


# -- camera calibration from an official TFRecord (protobuf wire format, no TF / proto deps) -----

def _varint(buf: bytes, pos: int) -> tuple[int, int]:
    result = shift = 0
    while True:
        byte = buf[pos]
        pos += 1
        result |= (byte & 0x7F) << shift
        if not byte & 0x80:
            return result, pos
        shift += 7


def _fields(buf: bytes) -> Iterator[tuple[int, int, object]]:
    """(field number, wire type, value) of a serialized protobuf message."""
    pos = 0
    while pos < len(buf):
        key, pos = _varint(buf, pos)
        number, wire = key >> 3, key & 7
        if wire == 0:
            value, pos = _varint(buf, pos)
        elif wire == 1:
            value, pos = buf[pos:pos + 8], pos + 8
        elif wire == 2:
            length, pos = _varint(buf, pos)
            value, pos = buf[pos:pos + length], pos + length
        elif wire == 5:
            value, pos = buf[pos:pos + 4], pos + 4
        else:
            raise ValueError(f"unsupported protobuf wire type {wire}")
        yield number, wire, value


def _doubles(wire: int, value) -> list[float]:
    data = bytes(value)
    return list(struct.unpack(f"<{len(data) // 8}d", data)) if wire in (1, 2) else []


def _camera_calibration(msg: bytes) -> dict:
    cam = {"intrinsic": [], "extrinsic": []}
    for number, wire, value in _fields(msg):
        if number == 1:
            cam["name"] = CAMERA_NAMES.get(int(value), str(value))
        elif number == 2:
            cam["intrinsic"] += _doubles(wire, value)
        elif number == 3:  # Transform { repeated double transform = 1; }
            for sub_number, sub_wire, sub_value in _fields(value):
                if sub_number == 1:
                    cam["extrinsic"] += _doubles(sub_wire, sub_value)
        elif number == 4:
            cam["width"] = int(value)
        elif number == 5:
            cam["height"] = int(value)
    return cam


def camera_calibrations_from_tfrecord(path) -> list[dict]:
    """The five ``CameraCalibration`` entries of the first ``Frame`` of a Waymo ``.tfrecord``.

    Reads the TFRecord framing and the protobuf wire format directly (Frame.context = field 1,
    Context.camera_calibrations = field 2). Returns dicts in ``calib.json``'s format.
    """
    path = require_file(path, "Waymo tfrecord")
    data = path.read_bytes()
    if len(data) < 12:
        raise DataFormatError(path, "too short for a TFRecord")
    (length,) = struct.unpack("<Q", data[:8])
    frame = data[12:12 + length]
    if len(frame) != length:
        raise DataFormatError(path, f"TFRecord says {length} B but only {len(frame)} B follow: truncated")
    try:
        context = next(value for number, wire, value in _fields(frame) if number == 1 and wire == 2)
        cameras = [_camera_calibration(value) for number, wire, value in _fields(context) if number == 2 and wire == 2]
    except (StopIteration, IndexError, TypeError, ValueError, struct.error) as err:
        raise DataFormatError(path, f"not a waymo.open_dataset.Frame record ({err!r})") from err
    for cam in cameras:
        if len(cam["extrinsic"]) != 16 or len(cam["intrinsic"]) < 4:
            raise DataFormatError(path, f"camera {cam.get('name')}: incomplete calibration")
    return cameras
