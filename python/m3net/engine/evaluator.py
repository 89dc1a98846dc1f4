"""Per-dataset evaluation on all points, with optional test-time augmentation (scales x flips).

Voxel logits are mapped back to every input point through the point->voxel map; with TTA the
point probabilities of all views are averaged. Predictions (unified ids) are translated to each
dataset's own train ids and scored against its own labels, so every dataset gets its official
confusion matrix, mIoU, mAcc and per-class IoU.
"""
from __future__ import annotations

import time
from contextlib import nullcontext
from typing import Any, Callable, Iterable, Mapping, Sequence

import torch
from torch import Tensor, nn
from torch.utils.data import DataLoader

from m3net.data.collate import PointBatch, collate_samples
from m3net.data.sampler import JointDataset, SequentialEvalSampler
from m3net.metrics import ConfusionMatrix, SegmentationScores, official_absent_policy

__all__ = ["Evaluator", "predict_points", "tta_views", "view_of_batch"]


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


@torch.no_grad()
def predict_points(
    model: nn.Module,
    batch: PointBatch,
    views: Sequence[tuple[float, str]],
    xyz_columns: Sequence[tuple[int, int]],
    autocast: Callable[[], Any] = nullcontext,
) -> Tensor:
    """``[N, K]`` float32 class probabilities of every point, averaged over the TTA views."""
    probs = None
    for scale, flip in views:
        with autocast():
            out = model(view_of_batch(batch, scale, flip, xyz_columns))
        p = out.point_logits().float().softmax(dim=1)
        probs = p if probs is None else probs + p
    return probs / len(views)


class Evaluator:
    """Scores a model on the validation split of every dataset of a run.

    Args:
        dataset: the validation :class:`JointDataset` (eval transforms: ground alignment only).
        class_names: ``{dataset: [train class names]}``.
        unified_to_local: ``[D, K]`` dataset train id of each unified class (-1 if absent).
        device, batch_size, num_workers: loader / device settings.
        tta: the ``eval.tta`` config section.
        absent_policy: ``official`` | ``exclude`` | ``zero`` (see m3net.metrics).
        rank, world_size: DDP sharding; confusion matrices are all-reduced.
    """

    def __init__(
        self,
        dataset: JointDataset,
        class_names: Mapping[str, Sequence[str]],
        unified_to_local: Tensor,
        device: torch.device,
        batch_size: int = 1,
        num_workers: int = 0,
        tta: Mapping[str, Any] | None = None,
        absent_policy: str = "official",
        autocast: Callable[[], Any] = nullcontext,
        rank: int = 0,
        world_size: int = 1,
    ):
        self.dataset = dataset
        self.class_names = {k: list(v) for k, v in class_names.items()}
        self.unified_to_local = unified_to_local.to(device)
        self.device = device
        self.batch_size = int(batch_size)
        self.num_workers = int(num_workers)
        self.views = tta_views(tta)
        self.absent_policy = absent_policy
        self.autocast = autocast
        self.rank, self.world_size = rank, world_size

    def _loader(self, domain: int) -> DataLoader:
        sampler = SequentialEvalSampler(domain, self.dataset.sizes[domain], self.batch_size, self.rank, self.world_size)
        return DataLoader(
            self.dataset,
            batch_sampler=sampler,
            num_workers=self.num_workers,
            collate_fn=collate_samples,
            pin_memory=self.device.type == "cuda",
            generator=torch.Generator(),  # leave the global RNG alone (see Trainer)
        )

    def confusion_matrices(self, model: nn.Module, progress: Callable[[Iterable, str, int], Iterable] | None = None) -> dict[str, ConfusionMatrix]:
        """One all-reduced confusion matrix per dataset (in the dataset's own train ids)."""
        was_training = model.training
        model.eval()
        matrices: dict[str, ConfusionMatrix] = {}
        try:
            for domain, spec in enumerate(self.dataset.domains):
                matrix = ConfusionMatrix(len(self.class_names[spec.name]), device=self.device)
                loader = self._loader(domain)
                batches = progress(loader, f"eval {spec.name}", len(loader)) if progress else loader
                for batch in batches:
                    if batch.segment_local is None:
                        continue  # unlabelled split
                    batch = batch.to(self.device, non_blocking=True)
                    probs = predict_points(model, batch, self.views, self.dataset.xyz_columns, self.autocast)
                    point_domain = batch.domain.index_select(0, batch.batch)
                    pred_local = self.unified_to_local[point_domain, probs.argmax(dim=1)]
                    matrix.update(pred_local, batch.segment_local)
                matrix.all_reduce()
                matrices[spec.name] = matrix
        finally:
            model.train(was_training)
        return matrices

    def evaluate(self, model: nn.Module, progress=None) -> tuple[dict[str, SegmentationScores], float]:
        """Per-dataset scores and the wall time (seconds)."""
        start = time.perf_counter()
        scores = {}
        for name, matrix in self.confusion_matrices(model, progress).items():
            policy = official_absent_policy(name) if self.absent_policy == "official" else self.absent_policy
            scores[name] = matrix.scores(self.class_names[name], policy)
        return scores, time.perf_counter() - start
