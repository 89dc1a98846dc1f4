"""From a config to datasets: readers over the roots (:mod:`.data_roots`), voxel sizes, ground offsets, label space.

Everything the model needs to see data the way it was trained (voxel sizes, ground offsets,
feature keys, label space) is collected in :class:`DataSetup` and stored in every checkpoint, so
``m3net-eval`` / ``m3net-predict`` reproduce the training-time pipeline exactly.
"""
from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Mapping, Sequence

import numpy as np
import torch

from m3net.data.budgets import budget_fraction, reader_budget
from m3net.data.datasets import dataset_info
from m3net.data.scan import DataFormatError
from m3net.data.sampler import DomainSpec, JointDataset
from m3net.data.transforms import build_transforms
from m3net.data.ground import GROUND_MODES, PERCENTILE_REFUSED, estimate_dataset_offset

from .camera_loader import build_camera_loader
from .data_roots import DatasetRootError, dataset_root

__all__ = [
    "DataSetup",
    "build_data_setup",
    "resolve_point_range",
    "resolve_voxel_size",
    "scan_ground_alignment",
    "sensor_height_offset",
]


def _per_dataset(section: Any, name: str) -> Any:
    """A per-dataset config entry (``data.voxel_size``...): a mapping's entry for ``name``, or the one
    value given for every dataset."""
    return section.get(name) if isinstance(section, Mapping) else section


def resolve_voxel_size(data_cfg: Mapping[str, Any], name: str) -> tuple[float, float, float]:
    """``(sx, sy, sz)`` of dataset ``name``: shared_voxel_size, else data.voxel_size, else DatasetInfo."""
    value = data_cfg.get("shared_voxel_size")
    if value is None:
        value = _per_dataset(data_cfg.get("voxel_size"), name)
    if value is None:
        value = dataset_info(name).voxel_size
    sizes = [float(value)] * 3 if np.isscalar(value) else [float(v) for v in value]
    if len(sizes) != 3 or min(sizes) <= 0:
        raise ValueError(f"voxel size of {name} must be a positive number or [sx, sy, sz], got {value!r}")
    return (sizes[0], sizes[1], sizes[2])


def resolve_point_range(data_cfg: Mapping[str, Any], name: str) -> list[float]:
    """The training clip box of dataset ``name``: data.point_range, else DatasetInfo.point_range."""
    box = _per_dataset(data_cfg.get("point_range"), name)
    return [float(v) for v in (dataset_info(name).point_range if box is None else box)]


@dataclass
class DataSetup:
    """The resolved data side of a run (see module docstring)."""

    names: list[str]
    roots: dict[str, str]
    voxel_sizes: dict[str, tuple[float, float, float]]
    point_ranges: dict[str, list[float] | None]
    ground_offsets: dict[str, list[float] | None]
    ground_per_scan: str | None
    feature_keys: list[str]
    unified_names: list[str]
    class_masks: np.ndarray
    to_unified: dict[str, np.ndarray]
    class_names: dict[str, list[str]]
    label_space: Any = field(default=None, repr=False)
    label_space_mode: str = "unified"  # unified | per_dataset: what a classifier slot ("unified id") means
    label_budget: Any = "full"  # data.label_budget: the share of labelled training frames (m3net.data.budgets)
    label_budget_seed: int = 0
    # (dataset, split) -> (kept frame names, frames in the split) of every budgeted training reader
    budget_lists: dict[tuple[str, str], tuple[list[str], int]] = field(default_factory=dict, repr=False)
    # The resolved config, when cameras.enabled: training samples then carry their cameras
    # (:meth:`camera_loader`, built on first use so evaluation never opens images or caches).
    camera_cfg: Mapping[str, Any] | None = field(default=None, repr=False)
    log: Any = field(default=None, repr=False)
    _readers: dict[tuple[str, str], Any] = field(default_factory=dict, repr=False)
    _cameras: Any = field(default=None, repr=False)

    def camera_loader(self) -> Any:
        """The training :class:`~m3net.data.cameras.CameraLoader` (None unless ``cameras.enabled``)."""
        if self.camera_cfg is None:
            return None
        if self._cameras is None:
            self._cameras = build_camera_loader(self.camera_cfg, log=self.log or (lambda message: None))
        return self._cameras

    def reader(self, name: str, split: str) -> Any:
        """The ``split`` reader of dataset ``name`` (a ``Dataset[Scan]``), built once per run."""
        key = (name, split)
        if key not in self._readers:
            self._readers[key] = _reader(name, self.roots[name], split)
        return self._readers[key]

    def joint_dataset(self, split: str | None, train: bool, aug_cfg: Mapping | None = None, max_points: int | None = None,
                      mix3d_p: float = 0.0, max_scans: int | None = None, cameras: Any = "auto") -> JointDataset:
        """A :class:`JointDataset` over ``split`` of every dataset, with train or eval transforms.

        ``split=None``: no readers, only the per-dataset pipelines (turning given scans into samples).
        ``cameras``: a CameraLoader, None (points only) or ``auto`` (training sets get
        :meth:`camera_loader` when ``cameras.enabled``; evaluation sets none).
        """
        if isinstance(cameras, str) and cameras == "auto":
            cameras = self.camera_loader() if train else None
        domains = []
        for name in self.names:
            reader = None if split is None else self.reader(name, split)
            if train and reader is not None and len(reader) == 0:
                raise DatasetRootError(f"dataset {name!r} has no scans in split {split!r} under {self.roots[name]}; "
                                       f"expected layout: {dataset_info(name).layout}")
            if train and reader is not None and budget_fraction(self.label_budget) < 1.0:
                indices, kept = reader_budget(name, reader, self.label_budget, self.label_budget_seed)
                self.budget_lists[(name, split)] = (kept, len(reader))
                reader = torch.utils.data.Subset(reader, indices)
            if reader is not None and max_scans is not None and len(reader) > max_scans:
                reader = torch.utils.data.Subset(reader, range(int(max_scans)))
            transform = build_transforms(
                aug_cfg if train else None,
                self.point_ranges.get(name),
                self.ground_offsets.get(name),
                self.ground_per_scan,
                max_points=max_points,
                train=train,
            )
            domains.append(DomainSpec(name, reader, transform, self.voxel_sizes[name], self.to_unified[name]))
        return JointDataset(domains, self.feature_keys, mix3d_p=mix3d_p if train else 0.0, cameras=cameras)

    def held_out_domain(self, data_cfg: Mapping[str, Any], name: str) -> DomainSpec:
        """The eval pipeline of a dataset the run was not trained on (open-vocabulary prediction of
        its scans): its own voxel size (``data.voxel_size``, else ``DatasetInfo``) and ground
        alignment (:func:`scan_ground_alignment`), no clip box, no label mapping."""
        offset, per_scan = scan_ground_alignment(data_cfg, name)
        transform = build_transforms(None, None, offset, per_scan, train=False)
        return DomainSpec(name, None, transform, resolve_voxel_size(data_cfg, name), to_unified=None)

    def write_budget_lists(self, folder: Path) -> list[Path]:
        """``<folder>/label_budget/<dataset>-<split>.txt`` for every budgeted training reader."""
        from m3net.data.budgets import write_budget_list

        return [write_budget_list(Path(folder) / "label_budget" / f"{name}-{split}.txt", name, split, self.label_budget,
                                  self.label_budget_seed, kept, total)
                for (name, split), (kept, total) in self.budget_lists.items()]

    def unified_to_local(self) -> torch.Tensor:
        """``[D, K]`` int64: dataset train id of each unified class (-1 where the dataset lacks it)."""
        table = torch.full((len(self.names), len(self.unified_names)), -1, dtype=torch.long)
        for d, name in enumerate(self.names):
            ids = torch.as_tensor(self.to_unified[name], dtype=torch.long)
            table[d, ids] = torch.arange(ids.numel())
        return table

    def to_meta(self) -> dict:
        """A plain-data copy for checkpoints."""
        return {
            "names": self.names,
            "voxel_sizes": {k: list(v) for k, v in self.voxel_sizes.items()},
            "point_ranges": self.point_ranges,
            "ground_offsets": self.ground_offsets,
            "ground_per_scan": self.ground_per_scan,
            "feature_keys": self.feature_keys,
            "unified_names": self.unified_names,
            "class_masks": self.class_masks.tolist(),
            "to_unified": {k: v.tolist() for k, v in self.to_unified.items()},
            "class_names": self.class_names,
            "label_space": self.label_space_mode,
        }


def sensor_height_offset(data_cfg: Mapping[str, Any], name: str) -> list[float]:
    """``[0, 0, h]`` of ``data.ground_alignment.mode: sensor_height`` for dataset ``name``: the
    config's ``sensor_height.<name>``, else ``DatasetInfo.origin_height``."""
    height = _per_dataset((data_cfg.get("ground_alignment") or {}).get("sensor_height"), name)
    return [0.0, 0.0, float(dataset_info(name).origin_height if height is None else height)]


def _ground_mode(data_cfg: Mapping[str, Any]) -> str:
    mode = (data_cfg.get("ground_alignment") or {}).get("mode", "none")
    if mode not in GROUND_MODES:  # the config schema refuses these first; direct callers get the same
        raise ValueError(PERCENTILE_REFUSED if mode == "percentile" else
                         f"data.ground_alignment.mode must be one of {GROUND_MODES}, got {mode!r}")
    return mode


def scan_ground_alignment(data_cfg: Mapping[str, Any], name: str) -> tuple[list[float] | None, str | None]:
    """``(offset, per-scan mode)`` of dataset ``name`` where no statistics over its training scans
    decide it: none, ``sensor_height`` (its own height), or any other mode estimated on each scan."""
    mode = _ground_mode(data_cfg)
    if mode == "none":
        return None, None
    if mode == "sensor_height":
        return sensor_height_offset(data_cfg, name), None
    return None, mode


def _ground_offsets(data_cfg: Mapping[str, Any], setup: DataSetup) -> tuple[dict, str | None]:
    names = setup.names
    ground = data_cfg.get("ground_alignment") or {"mode": "none"}
    mode = _ground_mode(data_cfg)
    if mode in ("none", "sensor_height") or ground.get("scope", "dataset") == "scan":
        offsets = {name: scan_ground_alignment(data_cfg, name)[0] for name in names}
        return offsets, None if mode in ("none", "sensor_height") else mode
    offsets = {}
    for name in names:
        reader = setup.reader(name, data_cfg["train_split"])
        count = min(int(ground.get("estimate_scans", 16)), len(reader))
        picks = np.linspace(0, len(reader) - 1, count).round().astype(int) if count else []
        offsets[name] = estimate_dataset_offset((reader[int(i)].points for i in picks), mode)
    return offsets, None


def build_data_setup(cfg: Mapping[str, Any], meta: Mapping[str, Any] | None = None, log=print,
                     generate: bool = True, need_data: bool = True) -> DataSetup:
    """Resolve the data side of ``cfg``; with ``meta`` (from a checkpoint) reuse its trained pipeline.

    ``need_data=False`` (predicting single files): dataset roots are neither checked nor generated.
    """
    from m3net.data.label_spaces import build_label_space

    data_cfg = cfg["data"]
    names = list(meta["names"]) if meta else [str(n) for n in data_cfg["datasets"]]
    if not names:
        raise ValueError("data.datasets is empty")
    roots: dict[str, str] = {}
    synthetic = []
    for name in names:
        root, is_synthetic = dataset_root(data_cfg, name, check=need_data)
        roots[name] = str(root)
        if is_synthetic:
            synthetic.append(name)
    if synthetic and generate and need_data:
        from .data_roots import ensure_synthetic_data

        ensure_synthetic_data(data_cfg, synthetic, log=log)
    # The classifier's classes: merged by name (unified) or every dataset's own (per_dataset); a
    # checkpoint keeps the space it was trained in (checkpoints from before the choice: unified).
    mode = str(meta.get("label_space", "unified")) if meta else str(cfg["model"]["head"].get("label_space", "unified"))
    space = build_label_space(names, mode)
    if meta:
        if list(meta["unified_names"]) != list(space.names):
            raise ValueError(f"the checkpoint's {mode} label space differs from this m3net version's label maps")
        feature_keys = list(meta["feature_keys"])
    else:
        feature_keys = [str(k) for k in data_cfg["features"]]
    in_channels = cfg["model"]["backbone"]["in_channels"]
    if int(in_channels) != len(feature_keys):
        raise ValueError(f"model.backbone.in_channels={in_channels} but data.features has {len(feature_keys)} entries {feature_keys}")
    setup = DataSetup(
        names=names,
        roots=roots,
        voxel_sizes={k: tuple(v) for k, v in meta["voxel_sizes"].items()} if meta else
        {name: resolve_voxel_size(data_cfg, name) for name in names},
        point_ranges=dict(meta["point_ranges"]) if meta else {name: resolve_point_range(data_cfg, name) for name in names},
        ground_offsets=dict(meta["ground_offsets"]) if meta else {},
        ground_per_scan=meta["ground_per_scan"] if meta else None,
        feature_keys=feature_keys,
        unified_names=list(space.names),
        class_masks=np.stack([space.class_mask(n) for n in names]),
        to_unified={n: np.asarray(space.dataset_to_unified[n], dtype=np.int64) for n in names},
        class_names={n: list(space.label_maps[n].class_names) for n in names},
        label_space=space,
        label_space_mode=mode,
        label_budget=data_cfg.get("label_budget", "full"),
        label_budget_seed=int(data_cfg.get("label_budget_seed", 0)),
    )
    if not meta:  # estimating offsets from data reads the train split with the run's own readers
        setup.ground_offsets, setup.ground_per_scan = _ground_offsets(data_cfg, setup)
    if (cfg.get("cameras") or {}).get("enabled", False):
        setup.camera_cfg, setup.log = cfg, log
    return setup


def _reader(name: str, root: str, split: str) -> Any:
    from m3net.data.datasets import build_dataset

    try:
        return build_dataset(name, root, split)
    except FileNotFoundError as exc:
        raise DatasetRootError(f"dataset {name!r} (root {root}, split {split!r}): {exc}; "
                               f"expected layout: {dataset_info(name).layout}") from exc
    except ValueError as exc:
        if isinstance(exc, DataFormatError):
            raise
        raise DatasetRootError(f"dataset {name!r} (root {root}): {exc}") from None  # e.g. an unknown split
