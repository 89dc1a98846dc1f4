"""File readers and validation shared by the dataset readers. Every failure names the file."""
from __future__ import annotations

import abc
import os
import zipfile
import zlib
from dataclasses import dataclass
from pathlib import Path
from typing import Optional, Sequence

import numpy as np
import torch.utils.data

from m3net.registry import Registry

from ..labels import LabelMap
from ..scan import EMPTY_SCAN, CameraView, DataFormatError, Scan, is_synthetic_path

__all__ = [
    "FrameKey",
    "ScanDataset",
    "check_image_size",
    "compact_instances",
    "image_size",
    "load_image",
    "load_npy",
    "load_npz_array",
    "read_kitti_labels",
    "read_points_bin",
    "read_text",
    "require_file",
    "scale_intensity",
    "scan_stem",
]

PathLike = os.PathLike | str


def require_file(path: PathLike, what: str) -> Path:
    """``path`` as a Path, or DataFormatError("missing <what>") naming it."""
    path = Path(path)
    if not path.is_file():
        raise DataFormatError(path, f"missing {what}")
    return path


def read_text(path: PathLike, what: str) -> str:
    """A UTF-8 text file (calibration, split list ...); binary garbage is a DataFormatError."""
    path = require_file(path, what)
    try:
        return path.read_text(encoding="utf-8")
    except UnicodeDecodeError as err:
        raise DataFormatError(path, f"not a text file ({err})") from err


def read_points_bin(path: PathLike, num_columns: int) -> np.ndarray:
    """A raw float32 point file (KITTI ``.bin``, nuScenes ``.pcd.bin``) -> ``[N, num_columns]``, N > 0."""
    path = require_file(path, "point-cloud file")
    size = path.stat().st_size
    row_bytes = 4 * num_columns
    if size == 0:
        raise DataFormatError(path, EMPTY_SCAN)
    if size % row_bytes:
        raise DataFormatError(
            path, f"size {size} B is not a multiple of {row_bytes} B ({num_columns} float32 per point): truncated or wrong format"
        )
    points = np.fromfile(path, dtype=np.float32).reshape(-1, num_columns)
    bad = ~np.isfinite(points[:, :3]).all(axis=1)
    if bad.any():
        raise DataFormatError(path, f"{int(bad.sum())} points have NaN/inf coordinates (first at row {int(np.flatnonzero(bad)[0])})")
    return points


_NUMERIC = "biuf"  # numpy dtype kinds a data array may have: bool, int, uint, float
_NPY_MAGIC = b"\x93NUMPY"


def _check_npy_header(handle, total_bytes: int, path: Path, prefix: str, kinds: str) -> None:
    """Read a .npy header from ``handle`` and refuse, before any data is read, object arrays (pickles),
    non-numeric dtypes and a shape the file is too short for (truncated, or a hostile huge shape).
    ``prefix`` starts each message (``"array 'data': "`` inside an .npz)."""
    try:
        version = np.lib.format.read_magic(handle)
        read_header = np.lib.format.read_array_header_1_0 if version == (1, 0) else np.lib.format.read_array_header_2_0
        shape, _, dtype = read_header(handle)
    except ValueError as err:
        raise DataFormatError(path, f"{prefix}corrupt .npy header ({err})") from err
    if dtype.hasobject:
        raise DataFormatError(path, f"{prefix}cannot load without unpickling (it holds Python objects); "
                                    "m3net never unpickles data files")
    if dtype.kind not in kinds:
        raise DataFormatError(path, f"{prefix}expected a numeric array (dtype kind in {kinds!r}), got dtype {dtype}")
    needed = int(np.prod(shape, dtype=np.int64)) * dtype.itemsize
    available = total_bytes - handle.tell()
    if available < needed:
        raise DataFormatError(path, f"{prefix}truncated: the header says shape {shape} ({needed} B) but {available} B follow")


def load_npy(path: PathLike, what: str, kinds: str = _NUMERIC) -> np.ndarray:
    """A ``.npy`` array, never unpickled (untrusted files); anything but a numeric array is an error."""
    path = require_file(path, what)
    with open(path, "rb") as handle:
        if handle.read(len(_NPY_MAGIC)) != _NPY_MAGIC:
            empty = path.stat().st_size == 0
            raise DataFormatError(path, "not a .npy file (no NumPy header)" + ("; the file is empty" if empty else ""))
        handle.seek(0)
        _check_npy_header(handle, path.stat().st_size, path, "", kinds)
    try:
        return np.load(path, allow_pickle=False)
    except (ValueError, EOFError, OSError) as err:
        raise DataFormatError(path, f"corrupt .npy ({err})") from err


def load_npz_array(path: PathLike, key: str, what: str, kinds: str = _NUMERIC) -> np.ndarray:
    """Array ``key`` of a ``.npz`` archive, never unpickled; a missing key or a bad archive is an error."""
    path = require_file(path, what)
    if not zipfile.is_zipfile(path):
        empty = path.stat().st_size == 0
        raise DataFormatError(path, "not a .npz (zip) archive" + ("; the file is empty" if empty else ""))
    try:
        with zipfile.ZipFile(path) as archive:
            members = {name[: -len(".npy")]: name for name in archive.namelist() if name.endswith(".npy")}
            if key not in members:
                raise DataFormatError(path, f".npz has no {key!r} array (it has {sorted(members)})")
            with archive.open(members[key]) as handle:
                _check_npy_header(handle, archive.getinfo(members[key]).file_size, path, f"array {key!r}: ", kinds)
        with np.load(path, allow_pickle=False) as npz:
            return npz[key]
    except (ValueError, EOFError, OSError, zipfile.BadZipFile, zlib.error) as err:
        if isinstance(err, DataFormatError):
            raise
        raise DataFormatError(path, f"truncated or corrupt .npz ({err})") from err


def read_kitti_labels(path: PathLike, num_points: int, dtype=np.uint32, semantic_bits: Optional[int] = 16):
    """A SemanticKITTI-style ``.label`` file -> (raw semantic ids, raw instance ids or None).

    ``semantic_bits=16``: lower 16 bits semantic, upper 16 instance (SemanticKITTI, SemanticPOSS ...);
    ``None``: the whole value is the semantic id (SemanticSTF's int32 labels).
    """
    path = require_file(path, "label file")
    itemsize = np.dtype(dtype).itemsize
    size = path.stat().st_size
    if size % itemsize:
        raise DataFormatError(path, f"size {size} B is not a multiple of {itemsize} B per label: truncated")
    labels = np.fromfile(path, dtype=dtype)
    if labels.shape[0] != num_points:
        raise DataFormatError(path, f"{labels.shape[0]} labels but the point cloud has {num_points} points")
    if semantic_bits is None:
        return labels.astype(np.int64), None
    labels = labels.astype(np.int64)
    return labels & ((1 << semantic_bits) - 1), labels >> semantic_bits


def compact_instances(semantic: np.ndarray, raw_instance: np.ndarray, thing_mask: np.ndarray) -> np.ndarray:
    """Per-frame unique instance ids: consecutive 1..M over (train class, raw instance) pairs.

    Raw ids repeat across classes in SemanticKITTI (the same id under car and person), so the
    class is part of the key. Points of stuff/ignored classes or with raw id 0 get 0.
    """
    out = np.zeros(semantic.shape[0], dtype=np.int64)
    valid = (raw_instance > 0) & (semantic >= 0)
    valid[valid] &= thing_mask[semantic[valid]]
    if valid.any():
        keys = semantic[valid] * (1 << 32) + raw_instance[valid]
        _, inverse = np.unique(keys, return_inverse=True)
        out[valid] = inverse.reshape(-1) + 1
    return out


def scale_intensity(values: np.ndarray, divisor: float) -> np.ndarray:
    """Raw intensity -> ``[N, 1]`` float32 in [0, 1] (divided by the dataset's full-scale value)."""
    return np.clip(values.astype(np.float32) / np.float32(divisor), 0.0, 1.0).reshape(-1, 1)


def _pil():
    try:
        from PIL import Image
    except ImportError as err:  # pragma: no cover - Pillow ships with the test environment
        raise ImportError("reading camera images needs Pillow: pip install pillow") from err
    return Image


def _image_errors():
    """The exceptions Pillow raises for unreadable, truncated or hostile (decompression bomb) images."""
    return (OSError, SyntaxError, ValueError, zlib.error, _pil().DecompressionBombError)


def image_size(path: PathLike) -> tuple[int, int]:
    """``(H, W)`` of an image file, from its header only (no decoding)."""
    path = require_file(path, "camera image")
    try:
        with _pil().open(path) as img:
            width, height = img.size
    except _image_errors() as err:
        raise DataFormatError(path, f"unreadable image ({err})") from err
    return int(height), int(width)


def load_image(path: PathLike) -> np.ndarray:
    """An image file -> ``[H, W, 3]`` uint8 RGB (palette / grey images are converted)."""
    path = require_file(path, "camera image")
    try:
        with _pil().open(path) as img:
            return np.asarray(img.convert("RGB"), dtype=np.uint8)
    except _image_errors() as err:
        raise DataFormatError(path, f"unreadable image ({err})") from err


def check_image_size(path: PathLike, actual_hw: Sequence[int], expected_hw: Sequence[int]) -> None:
    if tuple(actual_hw) != tuple(expected_hw):
        raise DataFormatError(
            path, f"image is {actual_hw[0]}x{actual_hw[1]} (HxW) but the calibration says {expected_hw[0]}x{expected_hw[1]}"
        )


def camera_view(name: str, image_path: Path, lidar2img: np.ndarray, load: bool,
                expected_hw: Optional[Sequence[int]] = None) -> CameraView:
    """A CameraView; the size comes from the image header and must match ``expected_hw`` if given.

    Without ``load``, a known size and no file on disk (a LiDAR-only download without the camera
    blobs), the size is taken from the calibration table so projection still works.
    """
    if not load and expected_hw is not None and not Path(image_path).exists():
        hw = (int(expected_hw[0]), int(expected_hw[1]))
        image = None
    else:
        hw = image_size(image_path)
        if expected_hw is not None:
            check_image_size(image_path, hw, expected_hw)
        image = load_image(image_path) if load else None
    matrix = np.eye(4, dtype=np.float64)
    lidar2img = np.asarray(lidar2img, dtype=np.float64)
    matrix[: lidar2img.shape[0], :] = lidar2img
    return CameraView(name=name, image=image, lidar2img=matrix, image_hw=hw, image_path=str(image_path))


SCAN_SUFFIXES = (".pcd.bin", ".bin", ".npy")


def scan_stem(path: Path) -> str:
    """A scan file's name without its scan suffix (000000.bin -> 000000, token.pcd.bin -> token)."""
    name = Path(path).name
    for suffix in SCAN_SUFFIXES:
        if name.endswith(suffix):
            return name[: -len(suffix)]
    return name


@dataclass(frozen=True)
class FrameKey:
    """How one scan is named in the outputs made from it.

    ``name``: shown in messages (``08/000000``, a nuScenes token); ``stem``: its prediction files'
    name; ``group``: the sequence / segment sub-folder it belongs to (None: none)."""

    name: str
    stem: str
    group: Optional[str] = None


# name -> reader class ``cls(root, split, load_images=...)``: ``@DATASETS.register()`` on a
# :class:`ScanDataset` subclass (its ``name``); a dataset without a built-in :class:`DatasetInfo`
# brings its own as the class attribute ``info``.
DATASETS: Registry[type] = Registry("dataset", "data.datasets")


class ScanDataset(torch.utils.data.Dataset, abc.ABC):
    """Base class: a list of frames, ``__getitem__`` reads one and returns a validated :class:`Scan`."""

    name: str = ""

    def __init__(self, root: PathLike, split: str, load_images: bool = False,
                 label_map: Optional[LabelMap] = None):
        self.root = Path(root)
        self.split = split
        self.load_images = load_images
        self.label_map = label_map
        if not self.root.is_dir():
            raise FileNotFoundError(f"{self.root}: dataset root does not exist")
        self.synthetic = is_synthetic_path(self.root)  # every scan read from it is marked
        self.frames = self.list_frames()

    @abc.abstractmethod
    def list_frames(self) -> list:
        """The split's frames, in a fixed order (each reader's own frame description)."""

    @abc.abstractmethod
    def read_frame(self, frame) -> Scan:
        """Read one frame from disk into a :class:`Scan`."""

    def __len__(self) -> int:
        return len(self.frames)

    def frame_key(self, index: int) -> FrameKey:
        """How frame ``index`` is named in the outputs made from it (batch prediction's files): here
        the stem of the frame's file, in no group; readers whose frames say more override it."""
        frame = self.frames[index]
        path = frame[0] if isinstance(frame, tuple) else frame
        if isinstance(path, (str, os.PathLike)):
            return FrameKey(Path(path).name, scan_stem(Path(path)))
        return FrameKey(f"frame {index}", f"{index:06d}")

    def __getitem__(self, index: int) -> Scan:
        scan = self.read_frame(self.frames[index])
        if self.synthetic:
            scan.meta["synthetic"] = True
        return scan.validate()

    def __repr__(self) -> str:
        return f"{type(self).__name__}(root={str(self.root)!r}, split={self.split!r}, frames={len(self)})"
