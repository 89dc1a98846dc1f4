"""Per-dataset evaluation on all points, with optional test-time augmentation (scales x flips).

Predictions come from the shared :class:`~m3net.engine.inference.Predictor` (voxel logits mapped
back to every input point, TTA probabilities averaged, unified ids translated to each dataset's own
train ids) and are scored against each dataset's own labels, so every dataset gets its official
confusion matrix, mIoU, mAcc and per-class IoU.

When the predictor is panoptic (the model has an instance head) and a dataset's validation scans
carry instance ids, the same pass also scores PQ / PQ† / SQ / RQ (per class, things / stuff) with
:class:`~m3net.metrics.PanopticEvaluator` by that dataset's official rules (its label map's things
and ``min_inst_points``); they land in ``SegmentationScores.panoptic``.
"""
from __future__ import annotations

import time
from typing import Any, Callable, Iterable, Mapping

import torch
from torch.utils.data import DataLoader

from m3net.data.collate import collate_samples
from m3net.data.sampler import JointDataset, SequentialEvalSampler
from m3net.data.labels import load_labelmaps
from m3net.metrics import ConfusionMatrix, PanopticEvaluator, SegmentationScores, official_absent_policy

from .inference import Predictor

__all__ = ["Evaluator"]


class Evaluator:
    """Scores a predictor's model on the validation split of every dataset of a run.

    Args:
        predictor: the model and its data pipeline (:class:`~m3net.engine.inference.Predictor`).
        dataset: the validation :class:`JointDataset` (eval transforms: ground alignment only).
        batch_size, num_workers: loader settings.
        absent_policy: ``official`` | ``exclude`` | ``zero`` (see m3net.metrics).
        rank, world_size: DDP sharding; confusion matrices are all-reduced.
    """

    def __init__(self, predictor: Predictor, dataset: JointDataset, batch_size: int = 1, num_workers: int = 0,
                 absent_policy: str = "official", rank: int = 0, world_size: int = 1):
        self.predictor = predictor
        self.dataset = dataset
        self.class_names = {k: list(v) for k, v in predictor.setup.class_names.items()}
        self.batch_size = int(batch_size)
        self.num_workers = int(num_workers)
        self.absent_policy = absent_policy
        self.rank, self.world_size = rank, world_size
        self.last_matrices: dict[str, ConfusionMatrix] = {}  # the confusion matrices of the last evaluate()

    @classmethod
    def from_config(cls, cfg: Mapping[str, Any], predictor: Predictor, dataset: JointDataset,
                    rank: int = 0, world_size: int = 1) -> "Evaluator":
        """The evaluator a run's config asks for (``eval.batch_size``, ``eval.absent_classes``, workers)."""
        return cls(predictor, dataset, batch_size=int(cfg["eval"]["batch_size"]), num_workers=int(cfg["data"]["num_workers"]),
                   absent_policy=str(cfg["eval"]["absent_classes"]), rank=rank, world_size=world_size)

    @property
    def views(self) -> list[tuple[float, str]]:
        return self.predictor.views

    def _loader(self, domain: int) -> DataLoader:
        sampler = SequentialEvalSampler(domain, self.dataset.sizes[domain], self.batch_size, self.rank, self.world_size)
        return DataLoader(
            self.dataset,
            batch_sampler=sampler,
            num_workers=self.num_workers,
            collate_fn=collate_samples,
            pin_memory=self.predictor.device.type == "cuda",
            generator=torch.Generator(),  # leave the global RNG alone (see Trainer)
        )

    def confusion_matrices(self, progress: Callable[[Iterable, str, int], Iterable] | None = None) -> dict[str, ConfusionMatrix]:
        """One all-reduced confusion matrix per dataset (in the dataset's own train ids)."""
        return self.accumulate(progress)[0]

    def accumulate(self, progress: Callable[[Iterable, str, int], Iterable] | None = None
                   ) -> tuple[dict[str, ConfusionMatrix], dict[str, PanopticEvaluator]]:
        """One pass over the validation scans: all-reduced confusion matrices per dataset, and
        panoptic statistics per dataset when the predictor is panoptic and the scans have instances."""
        matrices: dict[str, ConfusionMatrix] = {}
        panoptic: dict[str, PanopticEvaluator] = {}
        device = self.predictor.device
        with self.predictor.evaluating():
            for domain, spec in enumerate(self.dataset.domains):
                matrix = ConfusionMatrix(len(self.class_names[spec.name]), device=device)
                pq = None
                if self.predictor.panoptic:
                    label_map = load_labelmaps([spec.name])[spec.name]
                    if label_map.things:
                        pq = PanopticEvaluator.from_label_map(label_map, device=device)
                seen_instances = False
                loader = self._loader(domain)
                batches = progress(loader, f"eval {spec.name}", len(loader)) if progress else loader
                for batch in batches:
                    if batch.segment_local is None:
                        continue  # unlabelled split
                    predicted = self.predictor.predict_batch(batch)
                    matrix.update(predicted.local, batch.segment_local)
                    if pq is not None and batch.instance is not None and predicted.instance is not None:
                        gt_sem = batch.segment_local.to(device)
                        thing = (gt_sem >= 0) & self.predictor.thing_local[domain, gt_sem.clamp(min=0)]
                        gt_inst = torch.where(thing, batch.instance.to(device), 0)
                        pq.update(predicted.local, predicted.instance, gt_sem, gt_inst, batch.batch.to(device))
                        seen_instances = True
                matrix.all_reduce()
                matrices[spec.name] = matrix
                if pq is not None:
                    # every rank must take part in the all-reduce, whether its shard had instances or not
                    flag = torch.tensor([int(seen_instances)], device=device)
                    import torch.distributed as dist

                    if dist.is_available() and dist.is_initialized() and dist.get_world_size() > 1:
                        dist.all_reduce(flag)
                    pq.all_reduce()
                    if int(flag.item()) > 0:
                        panoptic[spec.name] = pq
        return matrices, panoptic

    def evaluate(self, progress=None) -> tuple[dict[str, SegmentationScores], float]:
        """Per-dataset scores (with ``.panoptic`` where scored) and the wall time (seconds)."""
        start = time.perf_counter()
        scores = {}
        self.last_matrices, panoptic = self.accumulate(progress)
        for name, matrix in self.last_matrices.items():
            policy = official_absent_policy(name) if self.absent_policy == "official" else self.absent_policy
            scores[name] = matrix.scores(self.class_names[name], policy)
            if name in panoptic:
                # both official tools count a class absent from the whole evaluation as 0
                scores[name].panoptic = panoptic[name].compute("exclude" if self.absent_policy == "exclude" else "zero")
        return scores, time.perf_counter() - start
