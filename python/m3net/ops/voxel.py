"""Voxel hashing: voxelize, the (b, x, y, z) hash table, and point<->voxel feature transfer.

Conventions (identical on CPU and CUDA):
- voxel index ``x = floor(p_x / voxel_size_x)`` (negative allowed), each axis in [-32768, 32767];
  batch index in [0, 32767];
- ``voxelize`` returns voxels sorted by (b, x, y, z), so the output is deterministic and the same
  on every backend; ``point2voxel[i]`` is the row of point i's voxel;
- reductions are deterministic (rows are reduced in their input order, no atomics).
"""
from __future__ import annotations

from typing import NamedTuple, Sequence, Union

import torch
from torch import Tensor

VoxelSize = Union[float, Sequence[float], Tensor]

__all__ = [
    "HashTable",
    "gather_rows",
    "hash_build",
    "hash_query",
    "pool_to_voxels",
    "segment_reduce",
    "unpool_to_points",
    "voxelize",
]


def _as_voxel_size(voxel_size: VoxelSize, like: Tensor) -> Tensor:
    """A float, an (sx, sy, sz) triple, a [B] per-sample cube size or a [B, 3] table -> [B, 3]."""
    vs = torch.as_tensor(voxel_size, dtype=torch.float64, device=like.device)
    if vs.dim() == 0:
        return vs.expand(1, 3).contiguous()
    if vs.dim() == 1 and vs.numel() == 3 and not isinstance(voxel_size, Tensor):
        return vs.view(1, 3)
    if vs.dim() == 1:
        return vs.view(-1, 1).expand(-1, 3).contiguous()
    return vs


def voxelize(points: Tensor, batch: Tensor | None = None, voxel_size: VoxelSize = 0.05):
    """Group points into voxels.

    Args:
        points: ``[N, >=3]`` float32/float64; only the first three columns are used.
        batch: ``[N]`` int64 sample index (``None``: all points belong to sample 0).
        voxel_size: a float, an ``(sx, sy, sz)`` sequence, a ``[B]`` tensor of per-sample cube sizes
            or a ``[B, 3]`` tensor -- e.g. 0.05 m for a SemanticKITTI sample and 0.1 m for a
            nuScenes sample of the same batch.

    Returns:
        ``coords`` [M, 4] int32 ``(b, x, y, z)`` sorted lexicographically, ``point2voxel`` [N]
        int64, ``counts`` [M] int64 points per voxel.
    """
    if batch is None:
        batch = torch.zeros(points.shape[0], dtype=torch.long, device=points.device)
    return torch.ops.m3net.voxelize.default(points, batch, _as_voxel_size(voxel_size, points))


@torch.library.register_fake("m3net::voxelize")
def _voxelize_fake(points, batch, voxel_size):
    num_voxels = torch.library.get_ctx().new_dynamic_size()
    return (
        points.new_empty((num_voxels, 4), dtype=torch.int32),
        points.new_empty((points.shape[0],), dtype=torch.long),
        points.new_empty((num_voxels,), dtype=torch.long),
    )


class HashTable(NamedTuple):
    """Open-addressing table over unique (b, x, y, z) rows, held in two tensors."""

    keys: Tensor
    values: Tensor

    def query(self, coords: Tensor) -> Tensor:
        return hash_query(self, coords)


def hash_build(coords: Tensor) -> HashTable:
    """Build a table mapping each unique int32 row ``(b, x, y, z)`` of ``coords`` to its row index."""
    return HashTable(*torch.ops.m3net.hash_build.default(coords))


def hash_query(table: HashTable, coords: Tensor) -> Tensor:
    """Row index of each ``(b, x, y, z)`` query in ``table``; -1 where absent."""
    return torch.ops.m3net.hash_query.default(table.keys, table.values, coords)


@torch.library.register_fake("m3net::hash_build")
def _hash_build_fake(coords):
    capacity = torch.library.get_ctx().new_dynamic_size()
    return coords.new_empty((capacity,), dtype=torch.long), coords.new_empty((capacity,), dtype=torch.long)


@torch.library.register_fake("m3net::hash_query")
def _hash_query_fake(table_keys, table_values, coords):
    return coords.new_empty((coords.shape[0],), dtype=torch.long)


def segment_reduce(src: Tensor, index: Tensor, num_segments: int, reduce: str = "sum") -> Tensor:
    """``out[s] = reduce(src[i] for i with index[i] == s)``; empty segments give 0. Differentiable."""
    return torch.ops.m3net.segment_reduce.default(src, index, num_segments, reduce)[0]


def gather_rows(src: Tensor, index: Tensor) -> Tensor:
    """``out[i] = src[index[i]]``. Differentiable (its backward is a segment sum)."""
    return torch.ops.m3net.gather_rows.default(src, index)


def pool_to_voxels(feats: Tensor, point2voxel: Tensor, num_voxels: int, reduce: str = "mean") -> Tensor:
    """Point features ``[N, C]`` -> voxel features ``[M, C]`` (mean / max / sum of member points)."""
    return segment_reduce(feats, point2voxel, num_voxels, reduce)


def unpool_to_points(voxel_feats: Tensor, point2voxel: Tensor) -> Tensor:
    """Voxel features ``[M, C]`` -> point features ``[N, C]`` through the point->voxel map."""
    return gather_rows(voxel_feats, point2voxel)


@torch.library.register_fake("m3net::segment_reduce")
def _segment_reduce_fake(src, index, num_segments, reduce):
    out = src.new_empty((num_segments, src.shape[1]))
    argmax_shape = (num_segments, src.shape[1]) if reduce == "max" else (0,)
    return out, index.new_empty(argmax_shape)


@torch.library.register_fake("m3net::gather_rows")
def _gather_rows_fake(src, index):
    return src.new_empty((index.shape[0], src.shape[1]))


@torch.library.register_fake("m3net::_segment_max_backward")
def _segment_max_backward_fake(grad_out, argmax, num_rows):
    return grad_out.new_empty((num_rows, grad_out.shape[1]))


def _segment_reduce_setup(ctx, inputs, output):
    src, index, num_segments, reduce = inputs
    ctx.reduce = reduce
    ctx.num_rows = src.shape[0]
    ctx.num_segments = num_segments
    ctx.save_for_backward(index, output[1])


def _segment_reduce_backward(ctx, grad_out, _grad_argmax):
    index, argmax = ctx.saved_tensors
    if ctx.reduce == "max":
        grad_src = torch.ops.m3net._segment_max_backward.default(grad_out.contiguous(), argmax, ctx.num_rows)
    else:
        if ctx.reduce == "mean":
            counts = torch.bincount(index, minlength=ctx.num_segments).clamp_(min=1)
            grad_out = grad_out / counts.unsqueeze(1).to(grad_out.dtype)
        grad_src = gather_rows(grad_out, index)
    return grad_src, None, None, None


torch.library.register_autograd(
    "m3net::segment_reduce", _segment_reduce_backward, setup_context=_segment_reduce_setup
)


def _gather_rows_setup(ctx, inputs, output):
    src, index = inputs
    ctx.num_rows = src.shape[0]
    ctx.save_for_backward(index)


def _gather_rows_backward(ctx, grad_out):
    (index,) = ctx.saved_tensors
    return segment_reduce(grad_out, index, ctx.num_rows, "sum"), None


torch.library.register_autograd("m3net::gather_rows", _gather_rows_backward, setup_context=_gather_rows_setup)
