"""Multi-dataset sampling: a joint dataset over per-dataset readers and a ratio-driven batch sampler.

``JointDataset`` turns ``(domain, index, seed)`` keys into model-ready sample dicts: it reads the
scan, maps its labels into the unified label space, runs that dataset's transforms (ground
alignment, augmentation) with a generator seeded by ``seed``, optionally mixes in a second scan of
the same dataset (Mix3D) and attaches the dataset's voxel size.

``MultiDatasetBatchSampler`` plans a whole epoch from ``(seed, epoch)`` alone: every slot of every
global batch gets a dataset (drawn with the configured ratios, or one dataset per batch when
``mix=False``), an index (walking a fresh permutation of that dataset) and an augmentation seed.
Because the plan is a pure function of (seed, epoch), resuming at iteration ``k`` replays exactly
the batches an uninterrupted run would have seen, for any number of workers; DDP ranks take
disjoint slices of each global batch.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Any, Iterator, Sequence

import numpy as np
from torch.utils.data import Dataset, Sampler

from .collate import input_features
from .transforms import Compose, Sample, mix3d

__all__ = ["DomainSpec", "JointDataset", "MultiDatasetBatchSampler", "SequentialEvalSampler", "clamp_to_voxel_range",
           "scan_to_sample"]

# Voxel indices are int16 per axis (m3net.ops.voxel); 28000 leaves room for TTA scales up to 1.17.
VOXEL_INDEX_LIMIT = 28_000


def clamp_to_voxel_range(coord: np.ndarray, voxel_size: Any) -> np.ndarray:
    """``coord`` with points farther than the voxel grid can index (1e30, 20 km at 0.3 m) moved onto its edge.

    Such points stay in the scan (every point gets a label, and they count among the points outside
    the training clip box that prediction reports); without this one far point stops a whole batch.
    """
    limit = (VOXEL_INDEX_LIMIT * np.broadcast_to(np.asarray(voxel_size, dtype=np.float64), (3,))).astype(coord.dtype)
    xyz = coord[:, :3]
    if np.all(np.abs(xyz) <= limit):
        return coord
    coord = coord.copy()
    coord[:, :3] = np.clip(xyz, -limit, limit)
    return coord

Key = tuple[int, int, int]


@dataclass
class DomainSpec:
    """One dataset inside a joint run.

    Attributes:
        name: dataset registry name.
        dataset: a ``Dataset[Scan]`` (from ``m3net.data.datasets.build_dataset``); None where only
            single scans are turned into samples (prediction).
        transform: its pipeline (``m3net.data.transforms.build_transforms``).
        voxel_size: ``(sx, sy, sz)`` metres.
        to_unified: ``[C_d]`` int64 unified id of each train id of this dataset; None for a dataset
            outside the run's label space (its scans are predicted, never scored).
    """

    name: str
    dataset: Any
    transform: Compose
    voxel_size: tuple[float, float, float]
    to_unified: np.ndarray | None


def scan_to_sample(scan: Any, domain: int, to_unified: np.ndarray | None) -> Sample:
    """A :class:`~m3net.data.scan.Scan` -> sample dict (see m3net.data.transforms)."""
    semantic = scan.semantic
    sample: Sample = {
        "coord": np.asarray(scan.points, dtype=np.float32),
        "feat": np.asarray(scan.features, dtype=np.float32).reshape(len(scan.points), -1),
        "segment_local": None if semantic is None else np.asarray(semantic, dtype=np.int64),
        "segment": None,
        # instance ids (0 = none), only with semantic labels: what the panoptic loss and scores read
        "instance": None if semantic is None or scan.instance is None else np.asarray(scan.instance, dtype=np.int64),
        "domain": int(domain),
        "name": scan.frame_id or scan.source,
    }
    if semantic is not None and to_unified is not None:
        local = sample["segment_local"]
        sample["segment"] = np.where(local >= 0, to_unified[np.clip(local, 0, None)], -1).astype(np.int64)
    return sample


class JointDataset(Dataset):
    """Samples from several datasets, addressed by ``(domain, index, seed)`` keys."""

    def __init__(self, domains: Sequence[DomainSpec], feature_keys: Sequence[str], mix3d_p: float = 0.0,
                 cameras: Any = None):
        self.domains = list(domains)
        self.cameras = cameras  # a m3net.data.cameras.CameraLoader, or None: points only
        self.feature_keys = list(feature_keys)
        self.mix3d_p = float(mix3d_p)
        self.xyz_columns = [(i, "xyz".index(k)) for i, k in enumerate(self.feature_keys) if k in ("x", "y", "z")]

    @property
    def sizes(self) -> list[int]:
        return [len(d.dataset) for d in self.domains]

    def __len__(self) -> int:
        return sum(self.sizes)

    def sample_from_scan(self, domain: int, scan: Any, rng: np.random.Generator) -> Sample:
        """Label and transform a scan of dataset ``domain`` (no Mix3D, no model input yet)."""
        spec = self.domains[domain]
        sample = scan_to_sample(scan, domain, spec.to_unified)
        if self.cameras is not None:
            sample["cameras"] = self.cameras.describe(scan)
        return spec.transform(sample, rng)

    def load(self, domain: int, index: int, rng: np.random.Generator) -> Sample:
        """Read, label and transform scan ``index`` of dataset ``domain``."""
        return self.sample_from_scan(domain, self.domains[domain].dataset[index], rng)

    def finalize(self, sample: Sample) -> Sample:
        """Attach the model input features and the dataset's voxel size."""
        spec = self.domains[sample["domain"]]
        sample["coord"] = clamp_to_voxel_range(sample["coord"], spec.voxel_size)
        sample["input"] = input_features(sample["coord"], sample["feat"], self.feature_keys)
        sample["voxel_size"] = np.asarray(spec.voxel_size, dtype=np.float64)
        if self.cameras is not None:
            sample = self.cameras.finalize(sample)
        return sample

    def __getitem__(self, key: Key) -> Sample:
        domain, index, seed = (int(k) for k in key)
        rng = np.random.default_rng(seed)
        sample = self.load(domain, index, rng)
        if self.mix3d_p > 0 and rng.random() < self.mix3d_p:
            partner = int(rng.integers(len(self.domains[domain].dataset)))
            sample = mix3d(sample, self.load(domain, partner, rng))
        return self.finalize(sample)


class MultiDatasetBatchSampler(Sampler[list[Key]]):
    """Yields this rank's list of ``(domain, index, seed)`` keys per iteration.

    Args:
        sizes: number of scans of each dataset.
        ratios: relative sampling weight of each dataset (normalised; 1:1:1 = equal share).
        batch_size: samples per rank per iteration.
        iters_per_epoch: iterations in one epoch.
        mix: draw each slot's dataset independently (mixed batches), else one dataset per rank-batch.
        seed: base seed; rank/world_size: DDP slice of the global batch.
    """

    def __init__(
        self,
        sizes: Sequence[int],
        ratios: Sequence[float],
        batch_size: int,
        iters_per_epoch: int,
        mix: bool = True,
        seed: int = 0,
        rank: int = 0,
        world_size: int = 1,
    ):
        if len(sizes) != len(ratios) or not sizes:
            raise ValueError(f"need one ratio per dataset: sizes={list(sizes)} ratios={list(ratios)}")
        if any(s <= 0 for s in sizes):
            raise ValueError(f"every dataset needs at least one scan, sizes={list(sizes)}")
        weights = np.asarray(ratios, dtype=np.float64)
        if (weights < 0).any() or weights.sum() <= 0:
            raise ValueError(f"sampling ratios must be >= 0 with a positive sum, got {list(ratios)}")
        self.sizes = [int(s) for s in sizes]
        self.probs = weights / weights.sum()
        self.batch_size = int(batch_size)
        self.iters_per_epoch = int(iters_per_epoch)
        self.mix = bool(mix)
        self.seed = int(seed)
        self.rank, self.world_size = int(rank), int(world_size)
        self.epoch = 0
        self.start_iter = 0

    def set_epoch(self, epoch: int, start_iter: int = 0) -> None:
        """Select the epoch to plan and the iteration to start from (resume mid-epoch)."""
        self.epoch, self.start_iter = int(epoch), int(start_iter)

    def state_dict(self) -> dict:
        return {"epoch": self.epoch, "start_iter": self.start_iter, "seed": self.seed}

    def load_state_dict(self, state: dict) -> None:
        self.set_epoch(state["epoch"], state["start_iter"])

    def __len__(self) -> int:
        return max(self.iters_per_epoch - self.start_iter, 0)

    def plan_epoch(self, epoch: int) -> np.ndarray:
        """``[iters, world_size * batch_size, 3]`` int64 keys of the whole epoch (all ranks)."""
        rng = np.random.default_rng([self.seed, epoch])
        slots = self.world_size * self.batch_size
        shape = (self.iters_per_epoch, slots)
        if self.mix:
            domains = rng.choice(len(self.sizes), size=shape, p=self.probs)
        else:
            per_batch = rng.choice(len(self.sizes), size=(self.iters_per_epoch, self.world_size), p=self.probs)
            domains = np.repeat(per_batch, self.batch_size, axis=1)
        indices = np.empty(shape, dtype=np.int64)
        for d, size in enumerate(self.sizes):
            where = domains == d
            need = int(where.sum())
            if need:
                reps = -(-need // size)
                stream = np.concatenate([rng.permutation(size) for _ in range(reps)])[:need]
                indices[where] = stream
        seeds = rng.integers(0, 2**62, size=shape, dtype=np.int64)
        return np.stack([domains.astype(np.int64), indices, seeds], axis=-1)

    def __iter__(self) -> Iterator[list[Key]]:
        plan = self.plan_epoch(self.epoch)
        lo, hi = self.rank * self.batch_size, (self.rank + 1) * self.batch_size
        for it in range(self.start_iter, self.iters_per_epoch):
            keys = [tuple(int(v) for v in key) for key in plan[it, lo:hi]]
            # Samples grouped by dataset (stable): each dataset's voxels are then one contiguous
            # slice at every level, which per-dataset layers (decoupled norm) process with fused
            # native kernels. A batch is a set, so the order changes no result.
            yield sorted(keys, key=lambda key: key[0])


class SequentialEvalSampler(Sampler[list[Key]]):
    """Every scan of one dataset once, in order, in batches; DDP ranks take interleaved scans."""

    def __init__(self, domain: int, size: int, batch_size: int = 1, rank: int = 0, world_size: int = 1):
        self.keys = [(int(domain), i, 0) for i in range(rank, int(size), int(world_size))]
        self.batch_size = int(batch_size)

    def __len__(self) -> int:
        return -(-len(self.keys) // self.batch_size)

    def __iter__(self) -> Iterator[list[Key]]:
        for start in range(0, len(self.keys), self.batch_size):
            yield self.keys[start : start + self.batch_size]
