"""One path from scans (a file read with ``read_scan_file``, or a dataset sample) to per-point
predictions, shared by the trainer's evaluation, ``m3net-eval`` and ``m3net-predict``.

A :class:`Predictor` holds a model and the :class:`~m3net.engine.data_setup.DataSetup` it was
trained with. It turns a :class:`~m3net.data.scan.Scan` into a model-ready sample exactly as the
validation loader does (``JointDataset.sample_from_scan`` + ``finalize``: eval transforms, input
features, the dataset's voxel size), runs the model under the run's autocast over the TTA views,
maps voxel logits back to every point and translates unified class ids to each point's own
dataset's train ids::

    predictor = Predictor(model, setup, device, tta_cfg, amp=False)
    labels = predictor.predict_scan(scan)            # [N] int64 train ids of scan.dataset
    out = predictor.predict_batch(batch)             # PointPredictions for a collated PointBatch

With an instance head (``panoptic.enabled``) the predictions are panoptic as well: the offsets are
averaged over the TTA views (each mapped back through its view's scale / flip), and points
predicted as a thing class of their dataset are clustered by mean-shift per scan on xyz + offset
(``m3net.models.instance.panoptic_inference``, the head's per-dataset bandwidth and minimum size),
giving instance ids 1..M per scan (0 = stuff / no instance)::

    labels, instances = predictor.predict_scan_panoptic(scan)
"""
from __future__ import annotations

from contextlib import contextmanager, nullcontext
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any, Callable, ContextManager, Iterator, Mapping, Sequence

import numpy as np
import torch
from torch import Tensor, nn

from m3net.data.collate import PointBatch, collate_samples
from m3net.data.labels import thing_table
from m3net.models.instance import INSTANCE_OFFSET, panoptic_inference

if TYPE_CHECKING:  # pragma: no cover
    from m3net.data.scan import Scan
    from m3net.data.transforms import Sample

    from .data_setup import DataSetup

__all__ = ["PointPredictions", "Predictor", "autocast_factory", "forward_views", "predict_points", "tta_views",
           "view_of_batch"]


def autocast_factory(enabled: bool) -> Callable[[], ContextManager]:
    """The run's mixed precision: ``torch.autocast`` (CUDA, fp16) when enabled, else a no-op context."""
    if enabled:
        return lambda: torch.autocast(device_type="cuda", dtype=torch.float16)
    return nullcontext


def tta_views(tta_cfg: Mapping[str, Any] | None) -> list[tuple[float, str]]:
    """``[(scale, flip), ...]``: the identity view without TTA, else scales x flips."""
    if not tta_cfg or not tta_cfg.get("enabled", False):
        return [(1.0, "none")]
    return [(float(s), str(f)) for s in tta_cfg.get("scales", [1.0]) for f in tta_cfg.get("flips", ["none"])]


def view_of_batch(batch: PointBatch, scale: float, flip: str, xyz_columns: Sequence[tuple[int, int]]) -> PointBatch:
    """The batch seen through a TTA view: coordinates (and the xyz input columns) scaled / flipped."""
    if scale == 1.0 and flip == "none":
        return batch
    if flip not in ("none", "x", "y", "xy"):
        raise ValueError(f"TTA flip must be none, x, y or xy; got {flip!r}")
    sign = torch.tensor([-1.0 if "x" in flip else 1.0, -1.0 if "y" in flip else 1.0, 1.0], dtype=batch.coord.dtype, device=batch.coord.device)
    coord = batch.coord * (scale * sign)
    feat = batch.feat.clone()
    for column, axis in xyz_columns:
        feat[:, column] = coord[:, axis]
    return PointBatch(**{**batch.__dict__, "coord": coord, "feat": feat})


def _view_linear(scale: float, flip: str, like: Tensor) -> Tensor:
    """``[3]`` the per-axis factor a view applies to coordinates (and so to offsets)."""
    return torch.tensor([-scale if "x" in flip else scale, -scale if "y" in flip else scale, scale],
                        dtype=torch.float32, device=like.device)


@torch.no_grad()
def forward_views(
    model: nn.Module,
    batch: PointBatch,
    views: Sequence[tuple[float, str]],
    xyz_columns: Sequence[tuple[int, int]],
    autocast: Callable[[], Any] = nullcontext,
) -> tuple[Tensor, Tensor | None]:
    """``([N, K]`` float32 class probabilities, ``[N, 3]`` float32 instance offsets or None``), both
    averaged over the TTA views; each view's offsets are mapped back to the batch's frame."""
    probs = offsets = None
    for scale, flip in views:
        with autocast():
            out = model(view_of_batch(batch, scale, flip, xyz_columns))
        p = out.point_logits().float().softmax(dim=1)
        probs = p if probs is None else probs + p
        off = out.extras.get(INSTANCE_OFFSET)
        if off is not None:
            off = off.float() / _view_linear(scale, flip, off)
            offsets = off if offsets is None else offsets + off
    return probs / len(views), None if offsets is None else offsets / len(views)


def predict_points(
    model: nn.Module,
    batch: PointBatch,
    views: Sequence[tuple[float, str]],
    xyz_columns: Sequence[tuple[int, int]],
    autocast: Callable[[], Any] = nullcontext,
) -> Tensor:
    """``[N, K]`` float32 class probabilities of every point, averaged over the TTA views."""
    return forward_views(model, batch, views, xyz_columns, autocast)[0]


@dataclass
class PointPredictions:
    """Predictions for every point of a batch (on the batch's device).

    Attributes:
        probs: ``[N, K]`` float32 probabilities over the unified classes (TTA-averaged).
        unified: ``[N]`` int64 argmax unified class.
        local: ``[N]`` int64 the same class as a train id of the point's own dataset.
        instance: ``[N]`` int64 instance ids, 1..M per scan, 0 for stuff and unclustered points;
            None without an instance head.
        offset: ``[N, 3]`` float32 predicted offsets to the instance centres (TTA-averaged) or None.
    """

    probs: Tensor
    unified: Tensor
    local: Tensor
    instance: Tensor | None = None
    offset: Tensor | None = None


class Predictor:
    """A model and its training-time data pipeline: scans or batches in, per-point classes out.

    Args:
        model: the segmentor (not DDP-wrapped).
        setup: the run's data setup (voxel sizes, ground offsets, feature keys, label space).
        device: where the model lives.
        tta: the ``eval.tta`` config section (None or disabled: the identity view only).
        amp: fp16 autocast (CUDA only).
    """

    def __init__(self, model: nn.Module, setup: "DataSetup", device: torch.device,
                 tta: Mapping[str, Any] | None = None, amp: bool = False):
        self.model = model
        self.setup = setup
        self.device = device
        self.views = tta_views(tta)
        self.autocast = autocast_factory(amp and device.type == "cuda")
        self.samples = setup.joint_dataset(None, train=False)  # the eval transforms, no readers
        self.unified_to_local = setup.unified_to_local().to(device)
        heads = getattr(model, "aux_heads", None)
        self.instance_head = heads["instance"] if heads is not None and "instance" in heads else None
        # [D, C_max] thing train ids of each dataset, and [D, K] the same in unified ids.
        self.thing_local = torch.from_numpy(thing_table(setup.names)).to(device)
        u2l = self.unified_to_local
        self.thing_unified = (u2l >= 0) & self.thing_local.gather(1, u2l.clamp(min=0))

    @property
    def panoptic(self) -> bool:
        """Whether predictions carry instance ids (the model has an instance head)."""
        return self.instance_head is not None

    @contextmanager
    def evaluating(self, sharing: nn.Module | None = None) -> Iterator[None]:
        """The model in eval mode for the block, its previous mode restored afterwards; ``sharing`` (a
        model sharing its modules, e.g. an open-vocabulary head swap) too, restored first so the
        shared modules end in the model's own mode."""
        models = [self.model] + ([sharing] if sharing is not None else [])
        modes = [model.training for model in models]
        for model in models:
            model.eval()
        try:
            yield
        finally:
            for model, mode in reversed(list(zip(models, modes))):
                model.train(mode)

    def predict_batch(self, batch: PointBatch) -> PointPredictions:
        """Predictions for a collated batch (moved to the device here); call inside :meth:`evaluating`."""
        batch = batch.to(self.device, non_blocking=True)
        probs, offset = forward_views(self.model, batch, self.views, self.samples.xyz_columns, self.autocast)
        unified = probs.argmax(dim=1)
        point_domain = batch.point_domain
        instance = None
        if self.instance_head is not None and offset is not None:
            head = self.instance_head
            bandwidth, min_points = head.sample_params(batch.domain)
            instance = panoptic_inference(batch.coord, offset, unified, batch.batch,
                                          self.thing_unified.index_select(0, batch.domain), bandwidth, min_points,
                                          per_class=head.per_class, cluster_all=head.cluster_all,
                                          num_samples=batch.batch_size)
        return PointPredictions(probs, unified, self.unified_to_local[point_domain, unified], instance, offset)

    def sample_from_scan(self, scan: "Scan") -> "Sample":
        """A :class:`Scan` of one of the run's datasets -> the model-ready sample the eval loader makes."""
        if scan.dataset not in self.setup.names:
            raise ValueError(f"the model was trained on {self.setup.names}, not {scan.dataset!r}")
        domain = self.setup.names.index(scan.dataset)
        sample = self.samples.sample_from_scan(domain, scan, np.random.default_rng(0))
        return self.samples.finalize(sample)

    def predict_scans(self, scans: Sequence["Scan"]) -> list[np.ndarray]:
        """``[N_i]`` int64 train ids (of each scan's own dataset) for every point of every scan."""
        return [local for local, _ in self.predict_scans_panoptic(scans)]

    def predict_scans_panoptic(self, scans: Sequence["Scan"]) -> list[tuple[np.ndarray, np.ndarray | None]]:
        """``([N_i]`` int64 train ids, ``[N_i]`` int64 instance ids or None without an instance
        head``)`` for every point of every scan; instance ids are 1..M per scan, 0 = none."""
        batch = collate_samples([self.sample_from_scan(scan) for scan in scans])
        with self.evaluating():
            predicted = self.predict_batch(batch)
        local = predicted.local.cpu()
        instance = None if predicted.instance is None else predicted.instance.cpu()
        bounds = zip(batch.offsets[:-1].tolist(), batch.offsets[1:].tolist())
        return [(local[a:b].numpy(), None if instance is None else instance[a:b].numpy()) for a, b in bounds]

    def predict_scan_panoptic(self, scan: "Scan") -> tuple[np.ndarray, np.ndarray | None]:
        """``([N]`` train ids of ``scan.dataset``, ``[N]`` instance ids or None``) for every point of ``scan``."""
        return self.predict_scans_panoptic([scan])[0]

    def predict_scan(self, scan: "Scan") -> np.ndarray:
        """``[N]`` int64 train ids of ``scan.dataset`` for every point of ``scan``."""
        return self.predict_scans([scan])[0]
