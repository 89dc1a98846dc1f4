"""Semantic-segmentation scores from a confusion matrix: IoU, mIoU, mAcc, overall accuracy.

Conventions, checked against the two official tools:

- ``semantic-kitti-api`` (``auxiliary/np_ioueval.py``): ``IoU_c = TP / (TP + FP + FN + 1e-15)``;
  the mean runs over every non-ignored class, so a class absent from both ground truth and
  prediction scores **0 and is counted** in the mean.
- ``nuscenes-devkit`` (``eval/lidarseg/utils.py``, ``ConfusionMatrix``): ``IoU_c = TP / union`` with
  0/0 = NaN and the mean is ``np.nanmean``, so an absent class is **excluded** from the mean.

Both drop ground-truth points of the ignore label. Our labels are 0-based with ignore = -1, so the
ignore class never enters the matrix. ``absent_policy`` picks the behaviour: ``"exclude"``
(nuScenes devkit), ``"zero"`` (semantic-kitti-api) or ``"official"`` (the dataset's own tool:
``zero`` for SemanticKITTI and the datasets evaluated with its API, ``exclude`` for the rest).
On full official validation splits every class is present and the two agree.

mAcc is the mean per-class recall ``TP / (TP + FN)`` over classes present in the ground truth
(Pointcept's definition); ``overall_acc`` is ``sum TP / sum``.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any, Mapping, Sequence

import torch
from torch import Tensor

__all__ = [
    "ABSENT_POLICIES",
    "ConfusionMatrix",
    "SegmentationScores",
    "format_scores_table",
    "mean_miou",
    "official_absent_policy",
    "scores_from_confusion",
]

ABSENT_POLICIES = ("exclude", "zero", "official")
# How each official tool treats a class absent from ground truth and prediction.
TOOL_ABSENT_POLICY = {"semantic-kitti-api": "zero", "nuscenes-devkit": "exclude", "waymo-open-dataset": "exclude"}


def official_absent_policy(dataset: str) -> str:
    """The absent-class policy of ``dataset``'s official tool (``DatasetInfo.evaluation``):
    ``"zero"`` for semantic-kitti-api, ``"exclude"`` otherwise (nuScenes devkit, Waymo)."""
    from m3net.data.datasets import dataset_info

    return TOOL_ABSENT_POLICY.get(dataset_info(dataset).evaluation, "exclude")


class ConfusionMatrix:
    """An accumulating ``[C, C]`` int64 matrix, rows = ground truth, columns = prediction."""

    def __init__(self, num_classes: int, device: torch.device | str = "cpu"):
        self.num_classes = int(num_classes)
        self.matrix = torch.zeros(self.num_classes, self.num_classes, dtype=torch.int64, device=device)

    def update(self, pred: Tensor, target: Tensor) -> None:
        """Add points; targets < 0 (ignore) are skipped. Predictions must be valid class ids."""
        pred, target = pred.reshape(-1).long(), target.reshape(-1).long()
        if pred.shape != target.shape:
            raise ValueError(f"pred and target differ in size: {pred.numel()} vs {target.numel()}")
        keep = target >= 0
        pred, target = pred[keep], target[keep]
        if target.numel() and int(target.max()) >= self.num_classes:
            raise ValueError(f"target id {int(target.max())} >= num_classes {self.num_classes}")
        if pred.numel() and (int(pred.min()) < 0 or int(pred.max()) >= self.num_classes):
            raise ValueError(f"prediction ids must lie in [0, {self.num_classes}), got [{int(pred.min())}, {int(pred.max())}]")
        flat = target.to(self.matrix.device) * self.num_classes + pred.to(self.matrix.device)
        self.matrix += torch.bincount(flat, minlength=self.num_classes**2).view(self.num_classes, self.num_classes)

    def merge(self, other: "ConfusionMatrix") -> None:
        self.matrix += other.matrix.to(self.matrix.device)

    def all_reduce(self) -> None:
        """Sum the matrix over all processes (no-op outside torch.distributed)."""
        import torch.distributed as dist

        if dist.is_available() and dist.is_initialized() and dist.get_world_size() > 1:
            dist.all_reduce(self.matrix)

    def scores(self, class_names: Sequence[str] | None = None, absent_policy: str = "exclude") -> "SegmentationScores":
        return scores_from_confusion(self.matrix, class_names, absent_policy)


@dataclass
class SegmentationScores:
    """Scores of one dataset. IoU/Acc lists hold NaN for classes absent from GT and prediction."""

    miou: float
    macc: float
    overall_acc: float
    iou: list[float]
    acc: list[float]
    class_names: list[str]
    num_points: int
    absent_policy: str
    present: list[bool] = field(default_factory=list)
    panoptic: Any = None  # the dataset's m3net.metrics.PanopticScores when the model is panoptic

    def to_dict(self) -> dict:
        def clean(v: float) -> float | None:
            return None if math.isnan(v) else float(v)

        extra = {} if self.panoptic is None else {"panoptic": self.panoptic.to_dict()}
        return {
            "mIoU": clean(self.miou),
            "mAcc": clean(self.macc),
            "allAcc": clean(self.overall_acc),
            "num_points": self.num_points,
            "absent_policy": self.absent_policy,
            "per_class": {
                name: {"IoU": clean(i), "Acc": clean(a), "present": p}
                for name, i, a, p in zip(self.class_names, self.iou, self.acc, self.present)
            },
            **extra,
        }


def scores_from_confusion(
    matrix: Tensor, class_names: Sequence[str] | None = None, absent_policy: str = "exclude"
) -> SegmentationScores:
    """IoU / mIoU / mAcc / overall accuracy of a ``[C, C]`` (rows = GT, cols = prediction) matrix."""
    if absent_policy not in ("exclude", "zero"):
        raise ValueError(f"absent_policy must be 'exclude' or 'zero' here (resolve 'official' first), got {absent_policy!r}")
    conf = matrix.detach().to("cpu", torch.float64)
    num_classes = conf.shape[0]
    names = list(class_names) if class_names is not None else [str(i) for i in range(num_classes)]
    if len(names) != num_classes:
        raise ValueError(f"{len(names)} class names for a {num_classes}-class confusion matrix")
    tp = conf.diagonal()
    gt = conf.sum(dim=1)
    predicted = conf.sum(dim=0)
    union = gt + predicted - tp
    present = union > 0
    iou = torch.where(present, tp / union.clamp(min=1), torch.full_like(tp, math.nan))
    acc = torch.where(gt > 0, tp / gt.clamp(min=1), torch.full_like(tp, math.nan))
    if absent_policy == "zero":
        miou = float(torch.nan_to_num(iou, nan=0.0).mean()) if num_classes else math.nan
    else:
        miou = float(iou[present].mean()) if bool(present.any()) else math.nan
    macc = float(acc[gt > 0].mean()) if bool((gt > 0).any()) else math.nan
    total = float(conf.sum())
    overall = float(tp.sum() / total) if total > 0 else math.nan
    return SegmentationScores(
        miou=miou,
        macc=macc,
        overall_acc=overall,
        iou=iou.tolist(),
        acc=acc.tolist(),
        class_names=names,
        num_points=int(total),
        absent_policy=absent_policy,
        present=present.tolist(),
    )


def mean_miou(scores: Mapping[str, SegmentationScores]) -> float:
    """Mean of the datasets' mIoUs (NaN ones left out): a joint model's single score."""
    values = [s.miou for s in scores.values() if not math.isnan(s.miou)]
    return sum(values) / len(values) if values else math.nan


def _pct(value: float) -> str:
    return "   -" if math.isnan(value) else f"{100 * value:5.1f}"


def format_scores_table(scores: dict[str, SegmentationScores], per_class: bool = True) -> str:
    """A plain-text table: one summary line per dataset, then (optionally) per-class IoU columns;
    then the panoptic tables (PQ / PQ† / SQ / RQ, things / stuff) of the datasets that have them."""
    semantic = _format_semantic_table(scores, per_class)
    panoptic = {name: s.panoptic for name, s in scores.items() if s.panoptic is not None}
    if not panoptic:
        return semantic
    from .panoptic import format_panoptic_table

    return f"{semantic}\n\npanoptic (%)\n{format_panoptic_table(panoptic, per_class=per_class)}"


def _format_semantic_table(scores: dict[str, SegmentationScores], per_class: bool) -> str:
    lines = [f"{'dataset':<16} {'mIoU':>6} {'mAcc':>6} {'allAcc':>7} {'points':>10}"]
    for name, s in scores.items():
        lines.append(f"{name:<16} {_pct(s.miou):>6} {_pct(s.macc):>6} {_pct(s.overall_acc):>7} {s.num_points:>10d}")
    if per_class:
        for name, s in scores.items():
            lines.append("")
            lines.append(f"[{name}] per-class IoU / Acc (%)")
            width = max((len(c) for c in s.class_names), default=5)
            for cls, iou, acc in zip(s.class_names, s.iou, s.acc):
                lines.append(f"  {cls:<{width}}  {_pct(iou):>6} {_pct(acc):>6}")
    return "\n".join(lines)
