"""Batch prediction: a whole split, sequence or folder of scans with one loaded model, written in
the benchmarks' submission layouts, resumable.

Inputs (:func:`plan_inputs`):

- a **dataset root** in its official layout + a split (``val``, ``test`` ...): every frame of the
  split, read and named (``ScanDataset.frame_key``) by the dataset's own reader (nuScenes needs the
  root: the file names of a submission are lidar ``sample_data`` tokens, which only the JSON tables know);
- a **folder of scan files**: SemanticKITTI-style ``sequences/XX`` or ``sequences/XX/velodyne``
  (-> sequence ``XX``), any folder of ``.bin`` / ``.pcd.bin`` files, a Waymo segment folder (one
  sub-folder per frame holding ``coord.npy``);
- one **scan file** (what ``m3net-predict CKPT SCAN`` always did: outputs flat in ``--out``).

Outputs (:class:`SubmissionLayout`; each dataset's ``FileFormat`` in ``m3net.data.datasets.formats``
decides the files, this module never branches on the format), under ``OUT``:

- SemanticKITTI-style datasets: ``sequences/XX/predictions/NNNNNN.label``, uint32 **raw** label ids
  (``instance << 16 | raw id`` when the model predicts instances: the panoptic submission), what
  semantic-kitti-api's ``evaluate_semantics.py`` / ``evaluate_panoptic.py`` read; a folder without a
  sequence number: ``OUT/NNNNNN.label``;
- nuScenes (dataset root): ``lidarseg/<split>/<lidar_token>_lidarseg.bin`` (uint8 challenge ids
  1..16) and ``<split>/submission.json`` (the ``meta`` block), the lidarseg submission layout of the
  nuscenes-devkit; with instances also ``panoptic/<split>/<lidar_token>_panoptic.npz`` (key
  ``data``, ``category * 1000 + instance``); a folder of ``.pcd.bin`` files: ``OUT/<stem>_lidarseg.bin``;
- Waymo: ``<segment>/<frame>_segment.npy`` int32 raw ``Segmentation.Type`` ids (the official
  submission is a protobuf; this is the per-point content it needs).

Every file is written atomically (temp file + rename), so an interrupted run leaves only complete
files; a rerun skips scans whose outputs all exist (``overwrite=True`` redoes them).
``OUT/m3net_predict.json`` records the checkpoint (its SHA-256), written with the first prediction
file; predicting into a folder that holds another checkpoint's predictions is refused (also with
``overwrite``: a folder never mixes two models' files).

Instance outputs: a predictor with ``panoptic`` true (a :class:`~m3net.engine.inference.Predictor`
of a model with an instance head) gets the panoptic encodings: its ``predict_scans_panoptic`` (else
``predict_scans``) returns, per scan, ``(semantic, instance)`` or an object with ``.semantic`` /
``.instance`` (``instance`` ``[N]`` int, 0 = no instance); a plain ``[N]`` array gives semantic
files only.
"""
from __future__ import annotations

import hashlib
import json
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable, Optional, Sequence

import numpy as np
import torch.utils.data

from m3net._io import atomic_write_text
from m3net._progress import format_seconds, progress
from m3net.data.datasets import FrameKey, PredictionPaths, build_dataset, dataset_info, file_format, read_scan_file
from m3net.data.labels import LabelMap, load_labelmaps
from m3net.data.scan import DataFormatError, Scan, is_synthetic_path

__all__ = [
    "BatchResult",
    "InputPlan",
    "PredictionJob",
    "SubmissionLayout",
    "encode_semantic",
    "plan_inputs",
    "predict_jobs",
    "split_prediction",
]

MANIFEST = "m3net_predict.json"


# ------------------------------------------------------------------------------------- encoding
def encode_semantic(dataset: str, train_ids: np.ndarray, label_map: Optional[LabelMap] = None) -> np.ndarray:
    """Predicted train ids -> the values of the dataset's submission file (its ``FileFormat``:
    nuScenes uint8 challenge ids 1..16; Waymo int32 raw ``Segmentation.Type`` ids; SemanticKITTI-style
    the raw label ids in the dataset's ``.label`` dtype, instance bits 0)."""
    return file_format(dataset).encode_semantic(np.asarray(train_ids, dtype=np.int64).reshape(-1), dataset, label_map)


def split_prediction(prediction: Any) -> tuple[np.ndarray, Optional[np.ndarray]]:
    """One scan's prediction -> (semantic train ids, instance ids or None).

    Accepts a ``[N]`` array, a ``(semantic, instance)`` pair, a mapping or an object with
    ``semantic`` / ``instance`` (instance may be None)."""
    if isinstance(prediction, np.ndarray):
        return prediction, None
    if isinstance(prediction, (tuple, list)) and len(prediction) == 2:
        semantic, instance = prediction
    elif isinstance(prediction, dict):
        semantic, instance = prediction["semantic"], prediction.get("instance")
    else:
        semantic, instance = prediction.semantic, getattr(prediction, "instance", None)
    to_np = lambda a: a.detach().cpu().numpy() if hasattr(a, "detach") else np.asarray(a)
    return to_np(semantic).reshape(-1), None if instance is None else to_np(instance).reshape(-1)


# --------------------------------------------------------------------------------------- layout
@dataclass
class PredictionJob:
    """One scan to predict: where it comes from and the files it becomes."""

    name: str  # shown in messages: the frame id or file name
    index: int  # into the plan's source
    semantic: Path  # the semantic (or SemanticKITTI panoptic) file
    panoptic: Optional[Path] = None  # a format's separate instance file (nuScenes .npz), written with instances
    stem: str = ""  # the scan's name in its files (pictures reuse it)
    pictures: Optional[Path] = None  # where its pictures go (OUT/pictures/..., the format decides)

    def outputs(self, with_instances: bool) -> list[Path]:
        return [self.semantic] + ([self.panoptic] if with_instances and self.panoptic is not None else [])


@dataclass
class SubmissionLayout:
    """Where each scan's prediction goes and how it is encoded: the dataset's ``FileFormat`` decides
    (see the module doc)."""

    dataset: str
    out: Path
    split: Optional[str] = None  # a dataset root's split (formats whose submission layout names it use it)
    label_map: Optional[LabelMap] = None  # None: the dataset's shipped label map, loaded at the first write

    def __post_init__(self) -> None:
        self.out = Path(self.out)
        self.format = file_format(self.dataset)

    def job(self, index: int, key: FrameKey) -> PredictionJob:
        """The job of scan ``index`` of the plan's source, named ``key``."""
        paths = self.format.prediction_paths(self.out, key, self.split)
        pictures = self.format.pictures_folder(self.out / "pictures", key, self.split)
        return PredictionJob(key.name, index, paths.semantic, paths.panoptic, key.stem, pictures)

    def write(self, job: PredictionJob, semantic: np.ndarray, instance: Optional[np.ndarray]) -> list[Path]:
        """Write one scan's files atomically; returns their paths."""
        if self.label_map is None:
            self.label_map = load_labelmaps([self.dataset])[self.dataset]
        return self.format.write_prediction(PredictionPaths(job.semantic, job.panoptic), semantic, instance,
                                            self.dataset, self.label_map)

    def finish(self, with_instances: bool) -> list[Path]:
        """Files a submission needs besides the per-scan ones (nuScenes ``<split>/submission.json``)."""
        return self.format.submission_files(self.out, self.split)


# ---------------------------------------------------------------------------------------- inputs
class _FileScans(torch.utils.data.Dataset):
    """Scan files read with :func:`read_scan_file` (a folder or a single file), with the ground truth
    stored beside them where the format knows where that is."""

    def __init__(self, dataset: str, paths: Sequence[Path]):
        self.dataset, self.paths = dataset, list(paths)
        self.format = file_format(dataset)

    def __len__(self) -> int:
        return len(self.paths)

    def __getitem__(self, index: int) -> Scan:
        scan = read_scan_file(self.dataset, self.paths[index])
        scan.semantic = self.format.labels_beside(Path(self.paths[index]), self.dataset, scan.num_points)
        if is_synthetic_path(self.paths[index]):
            scan.meta["synthetic"] = True
        return scan


@dataclass
class InputPlan:
    """What :func:`plan_inputs` found: the scans (a ``Dataset[Scan]``), a job per scan, the layout."""

    source: torch.utils.data.Dataset
    jobs: list[PredictionJob]
    layout: SubmissionLayout
    description: str  # e.g. "split val of the semantickitti root /data/kitti (4071 scans)"

    @property
    def synthetic(self) -> bool:
        """Whether the input was written by ``m3net-synth`` (a reader's flag, or the first file's folder)."""
        if hasattr(self.source, "synthetic"):
            return bool(self.source.synthetic)
        paths = getattr(self.source, "paths", [])
        return bool(paths) and is_synthetic_path(paths[0])


def _file_plan(dataset: str, out: str | Path, paths: Sequence[Path], group: Optional[str],
               description: str) -> InputPlan:
    layout = SubmissionLayout(dataset, out)
    jobs = [layout.job(index, layout.format.file_key(path, group)) for index, path in enumerate(paths)]
    return InputPlan(_FileScans(dataset, paths), jobs, layout, description)


def plan_inputs(dataset: str, path: str | Path, out: str | Path, split: Optional[str] = None) -> InputPlan:
    """Decide what ``path`` is (scan file, folder of scans, dataset root) and where each prediction goes.

    ``split`` is used for dataset roots (default ``val``). Raises ``FileNotFoundError`` for a missing
    path and :class:`DataFormatError` for a folder that holds no scans of ``dataset``.
    """
    path = Path(path).expanduser()
    if not path.exists():
        raise FileNotFoundError(f"scan file or folder not found: {path}")
    info, scan_format = dataset_info(dataset), file_format(dataset)
    if scan_format.is_scan(path):  # one scan: its files flat in OUT
        return _file_plan(dataset, out, [path], None, f"scan {path}")
    files, group = scan_format.folder_scans(path, dataset)
    if files:
        where = f"{scan_format.group_name} {group} " if group else ""
        return _file_plan(dataset, out, files, group, f"{where}folder {path} ({len(files)} scans)")
    split = split or "val"
    try:
        reader = build_dataset(dataset, path, split)
    except (ValueError, KeyError) as err:
        raise DataFormatError(path, f"not a folder of {dataset} scans nor a {dataset} dataset root ({err})") from err
    if len(reader) == 0:
        raise DataFormatError(path, f"no {dataset} scans found: neither scan files in the folder nor frames of split "
                                    f"{split!r} in a dataset root (expected layout: {info.layout})")
    layout = SubmissionLayout(dataset, out, split=split, label_map=getattr(reader, "label_map", None))
    jobs = [layout.job(index, reader.frame_key(index)) for index in range(len(reader))]
    return InputPlan(reader, jobs, layout, f"split {split} of the {dataset} root {path} ({len(reader)} scans)")


# ------------------------------------------------------------------------------------ prediction
@dataclass
class BatchResult:
    written: int  # scans predicted and written now
    skipped: int  # scans whose files already existed
    files: list[Path]  # every file written now (per-scan and submission files)
    points: int  # points predicted now
    outside: int  # of them, points outside the training clip box
    seconds: float
    synthetic_scans: int  # scans read from a synthetic benchmark
    last: Optional[tuple[Scan, np.ndarray, Optional[np.ndarray]]] = None  # the last scan predicted (for pictures)


def _sha256(path: Path) -> str:
    digest = hashlib.sha256()
    with open(path, "rb") as handle:
        for block in iter(lambda: handle.read(1 << 20), b""):
            digest.update(block)
    return digest.hexdigest()


def _check_manifest(out: Path, checkpoint: Path, extra: dict) -> Callable[[], None]:
    """Refuse to mix two checkpoints' predictions in one folder; returns the function that records
    this checkpoint in ``OUT/m3net_predict.json``.

    Refused whatever ``overwrite`` says: redoing some scans with another model would leave a folder
    whose other files still come from the first one. The record is written only when the first file
    is (``predict_jobs`` calls it then), so a prediction that fails before writing anything leaves
    no manifest behind.
    """
    manifest = out / MANIFEST
    sha = _sha256(checkpoint)
    if manifest.is_file():
        try:
            previous = json.loads(manifest.read_text())
            previous_sha = previous["checkpoint_sha256"]
        except (ValueError, OSError, KeyError, TypeError) as err:
            raise DataFormatError(manifest, f"unreadable ({err}); delete {out} or use another --out") from err
        if previous_sha != sha:
            raise DataFormatError(
                manifest, f"{out} holds predictions of another checkpoint: {previous.get('checkpoint')} "
                          f"(sha256 {str(previous_sha)[:12]}), not {checkpoint} (sha256 {sha[:12]}); one folder never "
                          f"mixes two models' predictions: use another --out, or delete {out} first")
    record = {"checkpoint": str(checkpoint), "checkpoint_sha256": sha, **extra}
    return lambda: atomic_write_text(manifest, json.dumps(record, indent=2) + "\n")


def _outside(points: np.ndarray, box: Optional[Sequence[float]]) -> int:
    if box is None:
        return 0
    low, high = np.asarray(box[:3]), np.asarray(box[3:])
    return int((~((points >= low) & (points <= high)).all(axis=1)).sum())


def predict_jobs(predictor, plan: InputPlan, checkpoint: Path, *, overwrite: bool = False, batch_size: int = 1,
                 num_workers: int = 0, with_instances: Optional[bool] = None, show_progress: bool = True,
                 on_scan: Optional[Callable[[PredictionJob, Scan, np.ndarray, Optional[np.ndarray]], None]] = None,
                 keep_last: bool = False) -> BatchResult:
    """Predict every job of ``plan`` whose files are missing, with the one loaded ``predictor``.

    ``with_instances``: plan the panoptic files (None: ``predictor.panoptic`` if it says so).
    ``on_scan(job, scan, semantic, instance)`` is called after each scan is written.
    """
    start = time.perf_counter()
    with_instances = bool(getattr(predictor, "panoptic", False)) if with_instances is None else with_instances
    layout = plan.layout
    record_manifest = _check_manifest(layout.out, Path(checkpoint), {"dataset": layout.dataset, "input": plan.description})
    todo = [job for job in plan.jobs if overwrite or not all(p.is_file() for p in job.outputs(with_instances))]
    result = BatchResult(0, len(plan.jobs) - len(todo), [], 0, 0, 0.0, 0)
    box = predictor.setup.point_ranges.get(layout.dataset) if hasattr(predictor, "setup") else None
    if todo:
        loader = torch.utils.data.DataLoader(
            torch.utils.data.Subset(plan.source, [job.index for job in todo]),
            batch_size=max(int(batch_size), 1), num_workers=int(num_workers), collate_fn=list)
        jobs = iter(todo)
        for scans in progress(loader, total=len(loader), desc=f"predict {layout.dataset}", enabled=show_progress,
                              unit="batches" if batch_size > 1 else "scans"):
            # a panoptic Predictor gives (semantic, instance) pairs through predict_scans_panoptic
            predict = getattr(predictor, "predict_scans_panoptic", None) if with_instances else None
            predictions = (predict or predictor.predict_scans)(scans)
            for scan, prediction in zip(scans, predictions):
                job = next(jobs)
                semantic, instance = split_prediction(prediction)
                if semantic.shape[0] != scan.num_points:
                    raise RuntimeError(f"{job.name}: {semantic.shape[0]} predictions for {scan.num_points} points")
                if not result.written:
                    record_manifest()  # before the first file: no file of this folder is ever unaccounted for
                result.files += layout.write(job, semantic, instance if with_instances else None)
                result.written += 1
                result.points += scan.num_points
                result.outside += _outside(scan.points, box)
                result.synthetic_scans += bool(scan.meta.get("synthetic"))
                if on_scan is not None:
                    on_scan(job, scan, semantic, instance)
                if keep_last:
                    result.last = (scan, semantic, instance)
    if not result.written and result.skipped:
        record_manifest()  # everything was there already (e.g. from before manifests existed)
    result.files += layout.finish(with_instances)
    result.seconds = time.perf_counter() - start
    return result


def summary(result: BatchResult, plan: InputPlan) -> str:
    """One line: what was written, skipped, how long it took."""
    rate = f", {result.written / max(result.seconds, 1e-9):.2f} scans/s" if result.written else ""
    return (f"{plan.description}: {result.written} predicted, {result.skipped} already written (skipped) "
            f"-> {plan.layout.out} in {format_seconds(result.seconds)}{rate}")
