"""Panoptic label files as the official tools read them (pure encoders, decoders, writers).

- SemanticKITTI ``.label``: uint32 per point, ``instance << 16 | raw semantic id``. Train ids go
  back to raw ids through the label map (the smallest raw id of the class: car -> 10, ignore ->
  0 "unlabeled"), which is what ``evaluate_panoptic.py`` maps with its ``learning_map`` again.
  Instance ids: 0 .. 65535.
- nuScenes panoptic ``.npz``: key ``data`` (what the devkit's ``load_bin_file(type='panoptic')``
  reads), uint16 per point, ``category * 1000 + instance`` with instance ids 0 .. 999 (0 for stuff).
  Two category spaces exist: ``space="challenge"`` writes the 16-class challenge index (train id
  + 1, 0 = ignore / noise), which the devkit's panoptic evaluator expects in *predictions*;
  ``space="raw"`` writes the fine category index of ``category.json``, as the ground-truth files
  under ``panoptic/<version>/`` do (and as m3net's nuScenes reader reads).

Semantic inputs are train ids (-1 = ignore) of the dataset's label map.
"""
from __future__ import annotations

from pathlib import Path
from typing import Union

import numpy as np

from .labels import LabelMap
from .scan import DataFormatError

__all__ = [
    "NUSCENES_INSTANCE_LIMIT",
    "SEMANTICKITTI_INSTANCE_LIMIT",
    "decode_nuscenes_panoptic",
    "decode_semantickitti_panoptic",
    "encode_nuscenes_panoptic",
    "encode_semantickitti_panoptic",
    "write_nuscenes_panoptic",
    "write_semantickitti_panoptic",
]

PathLike = Union[str, Path]
SEMANTICKITTI_INSTANCE_LIMIT = 1 << 16
NUSCENES_INSTANCE_LIMIT = 1000
_NUSCENES_SPACES = ("challenge", "raw")


def _train_to_raw(label_map: LabelMap) -> np.ndarray:
    """Lookup ``[C + 1]``: row ``t + 1`` = raw id of train id ``t``, row 0 = raw id of ignore."""
    ignore_raw = min(raw for raw, train in label_map.learning_map.items() if train < 0)
    table = [ignore_raw] + [label_map.raw_id_of(name) for name in label_map.class_names]
    return np.asarray(table, dtype=np.int64)


def _check(semantic, instance, num_classes: int, instance_limit: int, what: str) -> tuple[np.ndarray, np.ndarray]:
    sem, inst = np.asarray(semantic), np.asarray(instance)
    for name, values in (("semantic", sem), ("instance", inst)):
        if not np.issubdtype(values.dtype, np.integer):
            raise ValueError(f"{what}: `{name}` must hold integer ids, got {values.dtype}")
    sem, inst = sem.astype(np.int64).reshape(-1), inst.astype(np.int64).reshape(-1)
    if sem.shape != inst.shape:
        raise ValueError(f"{what}: {sem.size} semantic ids but {inst.size} instance ids")
    if sem.size and (sem.min() < -1 or sem.max() >= num_classes):
        raise ValueError(f"{what}: semantic train ids must lie in [-1, {num_classes}), got [{sem.min()}, {sem.max()}]")
    if inst.size and (inst.min() < 0 or inst.max() >= instance_limit):
        raise ValueError(f"{what}: instance ids must lie in [0, {instance_limit}), got [{inst.min()}, {inst.max()}]")
    return sem, inst


def encode_semantickitti_panoptic(semantic, instance, label_map: LabelMap) -> np.ndarray:
    """``[N]`` uint32 ``instance << 16 | raw semantic id``."""
    sem, inst = _check(semantic, instance, label_map.num_classes, SEMANTICKITTI_INSTANCE_LIMIT, "SemanticKITTI panoptic")
    raw = _train_to_raw(label_map)[sem + 1]
    return ((inst.astype(np.uint32) << np.uint32(16)) | raw.astype(np.uint32)).astype(np.uint32)


def decode_semantickitti_panoptic(values, label_map: LabelMap, source: str = "<labels>") -> tuple[np.ndarray, np.ndarray]:
    """uint32 labels -> (train ids int64, raw instance ids int64)."""
    v = np.asarray(values).astype(np.int64).reshape(-1)
    return label_map.map(v & 0xFFFF, source), v >> 16


def write_semantickitti_panoptic(path: PathLike, semantic, instance, label_map: LabelMap) -> Path:
    """Write ``path`` (``.../sequences/XX/predictions/NNNNNN.label``); parents are created."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    encode_semantickitti_panoptic(semantic, instance, label_map).tofile(path)
    return path


def _nuscenes_categories(label_map: LabelMap | None, space: str, num_classes: int | None) -> tuple[np.ndarray, int]:
    if space not in _NUSCENES_SPACES:
        raise ValueError(f"nuScenes panoptic: space must be one of {_NUSCENES_SPACES}, got {space!r}")
    if space == "raw":
        if label_map is None:
            raise ValueError("nuScenes panoptic: space='raw' needs the label map (train id -> category index)")
        return _train_to_raw(label_map), label_map.num_classes
    classes = label_map.num_classes if label_map is not None else (16 if num_classes is None else int(num_classes))
    return np.arange(classes + 1, dtype=np.int64), classes  # challenge index = train id + 1, ignore 0


def encode_nuscenes_panoptic(semantic, instance, label_map: LabelMap | None = None, space: str = "challenge") -> np.ndarray:
    """``[N]`` uint16 ``category * 1000 + instance`` (see the module doc for ``space``)."""
    table, classes = _nuscenes_categories(label_map, space, None)
    sem, inst = _check(semantic, instance, classes, NUSCENES_INSTANCE_LIMIT, "nuScenes panoptic")
    return (table[sem + 1] * 1000 + inst).astype(np.uint16)


def decode_nuscenes_panoptic(values, label_map: LabelMap | None = None, space: str = "challenge",
                             source: str = "<panoptic>") -> tuple[np.ndarray, np.ndarray]:
    """``category * 1000 + instance`` values -> (train ids int64, instance ids int64)."""
    v = np.asarray(values).astype(np.int64).reshape(-1)
    category = v // 1000
    if space == "raw":
        if label_map is None:
            raise ValueError("nuScenes panoptic: space='raw' needs the label map")
        return label_map.map(category, source), v % 1000
    _, classes = _nuscenes_categories(label_map, space, None)
    if category.size and (category.min() < 0 or category.max() > classes):
        raise DataFormatError(source, f"challenge category indices must lie in [0, {classes}], got "
                                      f"[{category.min()}, {category.max()}]")
    return category - 1, v % 1000


def write_nuscenes_panoptic(path: PathLike, semantic, instance, label_map: LabelMap | None = None,
                            space: str = "challenge") -> Path:
    """Write ``path`` (``.../panoptic/<split>/<lidar_token>_panoptic.npz``, key ``data``)."""
    path = Path(path)
    if path.suffix != ".npz":
        raise ValueError(f"{path}: nuScenes panoptic files end in .npz")
    path.parent.mkdir(parents=True, exist_ok=True)
    np.savez_compressed(path, data=encode_nuscenes_panoptic(semantic, instance, label_map, space))
    return path
