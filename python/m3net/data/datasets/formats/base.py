"""The file-format registry and what a format does (the modules beside this one: one per format)."""
from __future__ import annotations

from abc import ABC, abstractmethod
from dataclasses import dataclass
from pathlib import Path
from typing import Optional

import numpy as np

from m3net._io import atomic_write
from m3net.registry import Registry

from ...labels import LabelMap, load_labelmaps
from ...scan import DataFormatError
from ..common import FrameKey, scan_stem

__all__ = ["FILE_FORMATS", "FileFormat", "PredictionPaths", "check_label_count", "save_array"]


@dataclass(frozen=True)
class PredictionPaths:
    """The files one scan's prediction becomes: the semantic (or SemanticKITTI panoptic) file and,
    for a format that keeps instances in a file of their own, that file."""

    semantic: Path
    panoptic: Optional[Path] = None


def save_array(path: Path, values: np.ndarray) -> Path:
    """``values`` written atomically: ``.npy`` with a header, anything else as raw bytes."""
    if path.suffix == ".npy":
        return atomic_write(path, lambda handle: np.save(handle, values))
    return atomic_write(path, lambda handle: handle.write(np.ascontiguousarray(values).tobytes()))


class FileFormat(ABC):
    """One dataset family's single-scan files, named by ``DatasetInfo.file_format``.

    - :meth:`read_points`: a scan file -> points ``[N, 3]`` and per-point features, as the reader would;
    - :meth:`read_labels`: a per-point label file -> train ids (``submission``: predictions in the
      benchmark's submission ids rather than the ground-truth encoding);
    - :meth:`encode_semantic`: predicted train ids -> the values of the submission file;
    - :meth:`prediction_name`: the submission file of a scan called ``stem``;

    and what batch prediction needs to work on loose files and write a submission, so that no
    caller branches on the format:

    - :meth:`is_scan`: whether a path is one scan (a file; Waymo: also a frame folder);
    - :meth:`folder_scans`: the scans directly in a folder and the sequence / segment it implies;
    - :meth:`file_key`: how a loose scan file is named in the outputs;
    - :meth:`labels_beside`: ground truth stored beside a loose scan file;
    - :meth:`prediction_paths` / :meth:`write_prediction` / :meth:`submission_files`: the
      submission layout (where each scan's files go, their encoding, the extra files), and
      :meth:`pictures_folder` where pictures of a scan go.

    Bad files raise :class:`~m3net.data.scan.DataFormatError` naming the file.
    """

    group_name = "group"  # what a sub-folder of scans is called in messages (a sequence, a segment)
    scan_suffix = ".bin"  # how the scan files of a folder end

    @abstractmethod
    def read_points(self, path: Path, dataset: str) -> tuple[np.ndarray, np.ndarray]:
        """Every format reads points."""

    # A points-only format (no label or submission files) keeps these two: asking it for labels
    # or predictions is then a clear refusal naming the format.
    def read_labels(self, path: Path, dataset: str, num_points: int, submission: bool) -> np.ndarray:
        raise DataFormatError(path, f"the {type(self).__name__} format has no label files")

    def encode_semantic(self, train_ids: np.ndarray, dataset: str, label_map: Optional[LabelMap] = None) -> np.ndarray:
        raise ValueError(f"the {type(self).__name__} format writes no prediction files")

    def prediction_name(self, stem: str) -> str:
        return f"{stem}.label"

    # loose files ------------------------------------------------------------------------------
    def is_scan(self, path: Path) -> bool:
        return Path(path).is_file()

    def folder_scans(self, folder: Path, dataset: str) -> tuple[list[Path], Optional[str]]:
        """Scan files directly in ``folder`` and the group (sequence / segment) they belong to."""
        return self.scan_files(folder), None

    def file_key(self, path: Path, group: Optional[str]) -> FrameKey:
        path = Path(path)
        stem = scan_stem(path)
        if stem == path.name and path.name.endswith(self.scan_suffix):
            stem = path.name[: -len(self.scan_suffix)]
        return FrameKey(path.name, stem, group)

    def labels_beside(self, scan_path: Path, dataset: str, num_points: int) -> Optional[np.ndarray]:
        """Ground truth stored beside a loose scan file, as train ids; None when there is none (a
        format whose labels only its dataset's tables can find). A label file that is there but
        wrong raises :class:`DataFormatError`, as a reader does."""
        return None

    def scan_files(self, folder: Path) -> list[Path]:
        """The files directly in ``folder`` whose name ends with :attr:`scan_suffix`; an entry so
        named that is not a regular file is an error (never skipped in silence)."""
        named = sorted(p for p in Path(folder).iterdir() if p.name.endswith(self.scan_suffix))
        files = [p for p in named if p.is_file()]
        if len(files) < len(named):  # folders, FIFOs, devices, broken links
            odd = [p.name for p in named if not p.is_file()]
            raise DataFormatError(folder, f"{len(odd)} of its {len(named)} {self.scan_suffix} entries are not regular files "
                                          f"({', '.join(odd[:5])}{' ...' if len(odd) > 5 else ''}); remove or fix them")
        return files

    # submissions ------------------------------------------------------------------------------
    def prediction_paths(self, out: Path, key: FrameKey, split: Optional[str]) -> PredictionPaths:
        """Where the prediction of the scan ``key`` goes under ``out`` (``split``: the split of a
        dataset root, for formats whose submission layout names it)."""
        return PredictionPaths((out / key.group if key.group else out) / self.prediction_name(key.stem))

    def pictures_folder(self, pictures: Path, key: FrameKey, split: Optional[str]) -> Path:
        """Where pictures of the scan ``key`` go under the ``pictures`` folder: mirroring its
        prediction's sub-folder, so two sequences sharing a frame number never overwrite each
        other's pictures."""
        return self.prediction_paths(pictures, key, split).semantic.parent

    def write_prediction(self, paths: PredictionPaths, semantic: np.ndarray, instance: Optional[np.ndarray],
                         dataset: str, label_map: LabelMap) -> list[Path]:
        """One scan's prediction (train ids; instance ids or None) written atomically; returns the files."""
        return [save_array(paths.semantic, self.encode_semantic(semantic, dataset, label_map))]

    def submission_files(self, out: Path, split: Optional[str]) -> list[Path]:
        """Files a submission needs besides the per-scan ones, written now; returns them."""
        return []

    @staticmethod
    def label_map(dataset: str, label_map: Optional[LabelMap] = None) -> LabelMap:
        return label_map if label_map is not None else load_labelmaps([dataset])[dataset]

    @staticmethod
    def raw_ids(label_map: LabelMap, train_ids: np.ndarray) -> np.ndarray:
        """Train ids -> the dataset's raw ids (the id each class has in the official files)."""
        table = np.array([label_map.raw_id_of(name) for name in label_map.class_names], dtype=np.int64)
        return table[np.asarray(train_ids, dtype=np.int64).reshape(-1)]


def check_label_count(path: Path, labels: np.ndarray, num_points: int) -> None:
    if labels.shape[0] != num_points:
        raise DataFormatError(path, f"{labels.shape[0]} labels but the point cloud has {num_points} points")


# name -> FileFormat subclass (``@FILE_FORMATS.register("name")``).
FILE_FORMATS: Registry[type] = Registry("file format", "DatasetInfo.file_format")
