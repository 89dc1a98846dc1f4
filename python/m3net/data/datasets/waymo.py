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
from ..scan import DataFormatError, Scan
from .common import ScanDataset, camera_view, compact_instances, require_file, scale_intensity

__all__ = ["CAMERA_NAMES", "WaymoDataset", "camera_calibrations_from_tfrecord", "waymo_lidar2img"]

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


def _npy(path: Path, what: str) -> np.ndarray:
    require_file(path, what)
    try:
        return np.load(path, allow_pickle=False)  # untrusted files: never unpickle
    except ValueError as err:
        raise DataFormatError(path, f"cannot load without unpickling ({err})") from err


class WaymoDataset(ScanDataset):
    name = "waymo"

    def __init__(self, root, split: str = "train", load_images: bool = False):
        super().__init__(root, split, load_images, load_labelmaps([self.name])[self.name])

    def list_frames(self) -> list[Path]:
        if self.split not in SPLIT_DIRS:
            raise ValueError(f"waymo: unknown split {self.split!r}; use train, val or test")
        return sorted(p.parent for p in (self.root / SPLIT_DIRS[self.split]).glob("*/*/coord.npy"))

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
                image_path = next((images / f"{cam['name']}{ext}" for ext in (".jpg", ".png")
                                   if (images / f"{cam['name']}{ext}").is_file()), images / f"{cam['name']}.jpg")
                views.append(camera_view(cam["name"], image_path, waymo_lidar2img(cam["intrinsic"], cam["extrinsic"]),
                                         self.load_images, (int(cam["height"]), int(cam["width"]))))
            return views
        except (KeyError, TypeError, ValueError, json.JSONDecodeError) as err:
            if isinstance(err, DataFormatError):
                raise
            raise DataFormatError(calib_path, f"malformed camera calibration ({err!r})") from err

    def read_frame(self, frame_dir: Path) -> Scan:
        coord_path = frame_dir / "coord.npy"
        coord = _npy(coord_path, "coord.npy")
        if coord.ndim != 2 or coord.shape[1] != 3:
            raise DataFormatError(coord_path, f"expected [N, 3] coordinates, got shape {coord.shape}")
        n = coord.shape[0]
        coord = np.ascontiguousarray(coord, dtype=np.float32)
        if not np.isfinite(coord).all():
            raise DataFormatError(coord_path, "coordinates contain NaN/inf")
        strength = _npy(frame_dir / "strength.npy", "strength.npy").reshape(n, -1)
        semantic = instance = None
        seg_path = frame_dir / "segment.npy"
        if seg_path.is_file():
            seg = _npy(seg_path, "segment.npy").astype(np.int64).reshape(-1)
            if seg.shape[0] != n:
                raise DataFormatError(seg_path, f"{seg.shape[0]} labels but coord.npy has {n} points")
            # segment.npy is raw-1 already: shift back to raw ids and use the one raw -> train map.
            semantic = self.label_map.map(seg + 1, str(seg_path))
            inst_path = frame_dir / "instance.npy"
            if inst_path.is_file():
                raw_inst = _npy(inst_path, "instance.npy").astype(np.int64).reshape(-1)
                if raw_inst.shape[0] != n:
                    raise DataFormatError(inst_path, f"{raw_inst.shape[0]} instance ids but coord.npy has {n} points")
                instance = compact_instances(semantic, raw_inst, np.ones(self.label_map.num_classes, dtype=bool))
        pose_path = frame_dir / "pose.npy"
        meta = {"segment": frame_dir.parent.name, "timestamp": frame_dir.name}
        if pose_path.is_file():
            meta["pose"] = _npy(pose_path, "pose.npy").astype(np.float64).reshape(4, 4)
        return Scan(
            points=coord,
            features=scale_intensity(strength[:, 0], 1.0),
            semantic=semantic,
            instance=instance,
            dataset=self.name,
            cameras=self._cameras(frame_dir),
            source=str(coord_path),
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
    except (StopIteration, IndexError, ValueError, struct.error) as err:
        raise DataFormatError(path, f"not a waymo.open_dataset.Frame record ({err!r})") from err
    for cam in cameras:
        if len(cam["extrinsic"]) != 16 or len(cam["intrinsic"]) < 4:
            raise DataFormatError(path, f"camera {cam.get('name')}: incomplete calibration")
    return cameras
