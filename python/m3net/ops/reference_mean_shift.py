"""Plain numpy/torch oracles for :func:`m3net.ops.mean_shift`: slow, obviously correct, dense.

- :func:`mean_shift_reference` follows scikit-learn's ``MeanShift(bin_seeding=True)`` step by step
  (a dict of bins in first-appearance order, every seed climbed with a dense seeds x points distance
  matrix, the ``{centre: intensity}`` dict sorted by ``(intensity, centre)`` descending, a greedy
  duplicate pass, nearest-centre labels), sample by sample. Tests and benchmarks use it.
- :func:`dense_flat_kernel_shift` is the all-pairs way DS-Net shifts points in PyTorch: every point
  is a seed and each step multiplies by the N x N flat-kernel matrix. It is the N² baseline of the
  benchmark (shifting only: no de-duplication or labels), not an oracle (it uses the
  ``|x|^2 + |y|^2 - 2xy`` distance shortcut, as DS-Net does).
"""
from __future__ import annotations

import numpy as np
import torch
from torch import Tensor

__all__ = ["dense_flat_kernel_shift", "mean_shift_reference"]


def _distances(a: Tensor, b: Tensor) -> Tensor:
    # Direct differences, never the |a|^2 + |b|^2 - 2ab shortcut (it loses the bits that decide
    # whether a point lies within the bandwidth).
    return torch.cdist(a, b, compute_mode="donot_use_mm_for_euclid_dist")


def _bin_seeds(x: np.ndarray, bandwidth: float, min_bin_freq: int) -> np.ndarray:
    counts: dict[tuple, int] = {}
    for row in np.round(x / bandwidth):
        key = tuple(row)
        counts[key] = counts.get(key, 0) + 1
    kept = [key for key, freq in counts.items() if freq >= min_bin_freq]
    if len(kept) == len(x):  # scikit-learn's "binning failed": the points are the seeds
        return x
    seeds = np.array(kept, dtype=np.float32).reshape(-1, x.shape[1])
    return (seeds * np.float32(bandwidth)).astype(np.float64)  # float32 product, as scikit-learn


def _climb(seeds: Tensor, x: Tensor, bandwidth: float, max_iter: int) -> tuple[Tensor, Tensor]:
    means = seeds.clone()
    intensity = torch.zeros(seeds.shape[0], dtype=torch.long)
    active = torch.ones(seeds.shape[0], dtype=torch.bool)
    completed = 0
    while bool(active.any()):
        rows = active.nonzero().squeeze(1)
        within = _distances(means[rows], x) <= bandwidth
        count = within.sum(1)
        empty = count == 0
        new = (within.double() @ x) / count.clamp(min=1).unsqueeze(1).double()
        shift = torch.linalg.vector_norm(new - means[rows], dim=1)
        means[rows[~empty]] = new[~empty]
        intensity[rows] = torch.where(empty, 0, count)
        finished = empty | (shift <= 1e-3 * bandwidth) | (completed == max_iter)
        active[rows[finished]] = False
        completed += 1
    return means, intensity


def _cluster_one(x: np.ndarray, bandwidth: float, min_bin_freq: int, cluster_all: bool, max_iter: int):
    xt = torch.from_numpy(x)
    seeds = torch.from_numpy(_bin_seeds(x, bandwidth, min_bin_freq))
    means, intensity = _climb(seeds, xt, bandwidth, max_iter)
    centre_intensity: dict[tuple, int] = {}
    for mean, inten in zip(means.tolist(), intensity.tolist()):
        if inten:
            centre_intensity[tuple(mean)] = inten
    ranked = sorted(centre_intensity.items(), key=lambda item: (item[1], item[0]), reverse=True)
    kept: list[tuple] = []
    for centre, _ in ranked:
        c = np.asarray(centre)
        if all(np.linalg.norm(c - np.asarray(k)) > bandwidth for k in kept):
            kept.append(centre)
    centers = torch.tensor(kept, dtype=torch.float64).reshape(-1, x.shape[1])
    labels = torch.full((x.shape[0],), -1, dtype=torch.long)
    if len(kept):
        dist = _distances(xt, centers)
        nearest, labels = dist.min(dim=1)  # first minimum on ties
        if not cluster_all:
            labels = torch.where(nearest <= bandwidth, labels, -1)
    return labels, centers


def mean_shift_reference(points: Tensor, batch: Tensor | None, bandwidth, *, min_bin_freq: int = 1,
                         cluster_all: bool = True, max_iter: int = 300):
    """Same signature and outputs as :func:`m3net.ops.mean_shift` (labels, centers, center_batch)."""
    x_all = points.detach().cpu().double()
    batch = torch.zeros(x_all.shape[0], dtype=torch.long) if batch is None else batch.cpu()
    bw = torch.as_tensor(bandwidth, dtype=torch.float64).reshape(-1)
    num_samples = bw.numel() if bw.numel() > 1 else (int(batch.max()) + 1 if batch.numel() else 1)
    bw = bw.expand(num_samples)
    labels = torch.full((x_all.shape[0],), -1, dtype=torch.long)
    centers, center_batch = [], []
    offset = 0
    for b in range(num_samples):
        rows = (batch == b).nonzero().squeeze(1)
        if rows.numel() == 0:
            continue
        lab, cen = _cluster_one(x_all[rows].numpy(), float(bw[b]), min_bin_freq, cluster_all, max_iter)
        labels[rows] = torch.where(lab >= 0, lab + offset, -1)
        centers.append(cen)
        center_batch.append(torch.full((cen.shape[0],), b, dtype=torch.long))
        offset += cen.shape[0]
    dims = x_all.shape[1]
    return (
        labels,
        torch.cat(centers).to(points.dtype) if centers else points.new_zeros((0, dims)),
        torch.cat(center_batch) if center_batch else torch.zeros(0, dtype=torch.long),
    )


def dense_flat_kernel_shift(points: Tensor, bandwidth: float, max_iter: int = 300, chunk: int = 4096) -> Tensor:
    """Shift every point with the N x N flat kernel, DS-Net's way (``network/modules/
    pytorch_meanshift.py``): squared distances as ``|x|^2 + |y|^2 - 2 x y^T``, ``K = d^2 <= h^2``,
    ``X <- K X / K 1``, in the points' dtype, until no point moves by more than ``1e-3 * bandwidth``
    (or ``max_iter + 1`` steps). Rows go in chunks of ``chunk`` so memory stays O(chunk * N).
    Returns the shifted points."""
    x = points
    norms = (x * x).sum(1)
    current = x.clone()
    for _ in range(max_iter + 1):
        new = torch.empty_like(current)
        for start in range(0, current.shape[0], chunk):
            rows = current[start : start + chunk]
            d2 = (rows * rows).sum(1, keepdim=True) + norms.unsqueeze(0) - 2.0 * rows @ x.t()
            kernel = (d2 <= bandwidth * bandwidth).to(x.dtype)
            new[start : start + chunk] = (kernel @ x) / kernel.sum(1, keepdim=True).clamp(min=1)
        moved = torch.linalg.vector_norm(new - current, dim=1).max() if current.shape[0] else torch.tensor(0.0)
        current = new
        if float(moved) <= 1e-3 * bandwidth:
            break
    return current
