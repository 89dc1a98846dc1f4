"""Typed wrappers around the m3net custom ops (torch.ops.m3net.*)."""
from .voxel import (
    HashTable,
    gather_rows,
    hash_build,
    hash_query,
    pool_to_voxels,
    segment_reduce,
    unpool_to_points,
    voxelize,
)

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
