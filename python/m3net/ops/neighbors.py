"""Neighbour ops for point transformers: exact kNN within each sample, the neighbour-row gather, and
grid pooling built from the voxel family.

Conventions (identical on CPU and CUDA):
- ``knn_query`` returns, for every point, its ``k`` nearest points *of the same sample* (the point
  itself included, at distance 0), ordered by (distance, index): ties go to the lower index, so the
  answer is deterministic and equal on every backend. A sample with fewer than ``k`` points pads
  its rows with index -1 and distance +inf; an empty sample simply has no rows. Indices are global
  rows of the input.
- ``gather_neighbors`` turns ``[M, C]`` rows and an ``[N, k]`` index into ``[N, k, C]`` (zeros for
  -1), differentiable in the rows; its backward is the deterministic segment sum.
- ``grid_pool`` partitions points into cubes of ``grid_size`` metres anchored at each sample's
  minimum corner (PTv2's grid pooling) with :func:`~m3net.ops.voxelize`; features are pooled and
  unpooled with :func:`~m3net.ops.pool_to_voxels` / :func:`~m3net.ops.unpool_to_points`.
"""
from __future__ import annotations

import math
import numbers
from typing import NamedTuple

import torch
from torch import Tensor

from .voxel import segment_reduce, voxelize

__all__ = ["GridPooling", "Neighbors", "gather_neighbors", "grid_pool", "knn_query", "relative_positions"]

MAX_K = 64


class Neighbors(NamedTuple):
    """``index`` int64 ``[N, k]`` (-1 = padding) and ``distance`` ``[N, k]`` (+inf = padding)."""

    index: Tensor
    distance: Tensor

    @property
    def valid(self) -> Tensor:
        """``[N, k]`` bool, False where the sample had fewer than k points."""
        return self.index >= 0


def knn_query(points: Tensor, batch: Tensor | None = None, k: int = 16) -> Neighbors:
    """Exact ``k`` nearest neighbours (``1 <= k <= 64``) of every point within its own sample.

    Args:
        points: ``[N, >=3]`` float32/float64; the first three columns are the position.
        batch: ``[N]`` int64 sample index in ``[0, 32767]`` (``None``: one sample). Points need
            not be grouped by sample.
        k: neighbours per point.

    A sorted-cell (linear octree) search, not an all-pairs distance matrix: memory is O(N k) and
    the time per query depends on the local density, not on the sample size (m coincident points
    cost O(m^2); the finest cell is a sample's longest side / 65536). Distances are not
    differentiable (the positions are detached).
    """
    if batch is None:
        batch = torch.zeros(points.shape[0], dtype=torch.long, device=points.device)
    return Neighbors(*torch.ops.m3net.knn_query.default(points.detach(), batch, int(k)))


@torch.library.register_fake("m3net::knn_query")
def _knn_query_fake(points, batch, k):
    n = points.shape[0]
    return points.new_empty((n, k), dtype=torch.long), points.new_empty((n, k))


def gather_neighbors(src: Tensor, index: Tensor) -> Tensor:
    """``out[n, s] = src[index[n, s]]`` (zeros where ``index[n, s] == -1``): ``[N, k, C]``. Differentiable."""
    return torch.ops.m3net.gather_neighbors.default(src, index)


@torch.library.register_fake("m3net::gather_neighbors")
def _gather_neighbors_fake(src, index):
    return src.new_empty((index.shape[0], index.shape[1], src.shape[1]))


def _gather_neighbors_setup(ctx, inputs, output):
    src, index = inputs
    ctx.num_rows = src.shape[0]
    ctx.save_for_backward(index)


def _gather_neighbors_backward(ctx, grad_out):
    (index,) = ctx.saved_tensors
    # Padding entries (-1) are summed into one extra segment that is dropped.
    flat = index.reshape(-1)
    segments = torch.where(flat >= 0, flat, torch.full_like(flat, ctx.num_rows))
    grad = segment_reduce(grad_out.reshape(flat.shape[0], grad_out.shape[-1]), segments, ctx.num_rows + 1, "sum")
    return grad[: ctx.num_rows], None


torch.library.register_autograd(
    "m3net::gather_neighbors", _gather_neighbors_backward, setup_context=_gather_neighbors_setup
)


def relative_positions(positions: Tensor, index: Tensor) -> Tensor:
    """``[N, k, 3]`` offsets ``p[index[n, s]] - p[n]`` (zeros for padding), for position encodings."""
    gathered = gather_neighbors(positions, index)
    return torch.where((index >= 0).unsqueeze(-1), gathered - positions.unsqueeze(1), torch.zeros_like(gathered))


class GridPooling(NamedTuple):
    """One grid-pooling step: ``cluster`` [N] int64 (cell of every point), pooled ``positions``
    [M, 3] (mean of the member points), ``batch`` [M] int64 and ``counts`` [M] of the cells."""

    cluster: Tensor
    positions: Tensor
    batch: Tensor
    counts: Tensor

    @property
    def num_cells(self) -> int:
        return int(self.counts.shape[0])


def grid_pool(positions: Tensor, batch: Tensor, grid_size: float) -> GridPooling:
    """Partition points into cubes of edge ``grid_size`` anchored at each sample's minimum corner.

    Cells come out sorted by (sample, x, y, z), as :func:`~m3net.ops.voxelize` orders them; the
    pooled position of a cell is the mean of its points. Pool features with
    ``pool_to_voxels(feats, cluster, num_cells, "max")`` and bring them back with
    ``unpool_to_points(cell_feats, cluster)``.
    """
    if isinstance(grid_size, bool) or not isinstance(grid_size, numbers.Real) or not 0 < grid_size < math.inf:
        raise ValueError(f"grid_pool: grid_size must be a positive finite number, got {grid_size!r}")
    grid_size = float(grid_size)
    if positions.dim() != 2 or positions.shape[1] < 3 or not positions.is_floating_point():
        raise ValueError(f"grid_pool: positions must be a float [N, >=3] tensor, got {positions.dtype} {tuple(positions.shape)}")
    if batch.dtype != torch.long or batch.shape != (positions.shape[0],) or batch.device != positions.device:
        raise ValueError(f"grid_pool: batch must be an int64 [N] tensor on the device of positions (N = "
                         f"{positions.shape[0]}), got {batch.dtype} {tuple(batch.shape)} on {batch.device}")
    if positions.shape[0] == 0:
        empty = batch.new_empty((0,))
        return GridPooling(empty, positions.new_empty((0, 3)), empty, empty)
    xyz = positions[:, :3].detach()
    # Checked here, not left to voxelize: a NaN poisons its sample's minimum corner, so voxelize
    # would blame another point of the sample.
    nonfinite = ~torch.isfinite(xyz).all(dim=1)
    first_nonfinite = torch.where(nonfinite.any(), nonfinite.int().argmax(), -1)
    low, high, bad = (int(v) for v in torch.stack([*torch.aminmax(batch), first_nonfinite]).tolist())  # one sync
    if low < 0 or high > 32767:
        raise ValueError(f"grid_pool: batch indices must be in [0, 32767], got {low}..{high}")
    if bad >= 0:
        raise ValueError(f"grid_pool: point {bad} has a non-finite coordinate {tuple(xyz[bad].tolist())}; "
                         "drop NaN/inf points first")
    num_samples = high + 1
    start = torch.full((num_samples, 3), float("inf"), dtype=xyz.dtype, device=xyz.device)
    start = start.scatter_reduce(0, batch.view(-1, 1).expand(-1, 3), xyz, "amin")
    try:
        coords, cluster, counts = voxelize(xyz - start[batch], batch, grid_size)
    except ValueError as exc:  # the only one left: a point past the cell index range
        raise ValueError(f"grid_pool: the points of a sample span more cells of {grid_size} than the cell grid "
                         f"holds (65536 per axis); use a larger grid_size ({exc})") from None
    pooled = segment_reduce(positions[:, :3], cluster, int(coords.shape[0]), "mean")
    return GridPooling(cluster, pooled, coords[:, 0].long(), counts)
