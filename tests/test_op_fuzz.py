"""Hostile inputs for every registered m3net op, the internal ``_`` ops included.

Each case runs in a child process, so a case that corrupts memory shows up as a signal
(SIGSEGV, SIGABRT, ...) instead of taking pytest down. To stay fast, the cases share one child;
when a child dies, the cases after the one that killed it run in a fresh child. Every case must
either raise the expected Python exception with a message that names the op and the problem, or
return a defined result (checked by the case). The op list comes from the dispatcher, so an op
registered without fuzz cases fails ``test_every_registered_op_is_fuzzed``.
"""
from __future__ import annotations

import json
import re
import subprocess
import sys

import pytest
import torch

import m3net  # noqa: F401  -- registers the ops

# Shared by every case: small valid inputs that the cases then corrupt.
PRELUDE = """
import torch, m3net
from m3net.ops.kernel_map import build_downsample_map, build_submanifold_map
ops = torch.ops.m3net
NAN, INF = float("nan"), float("inf")
pts = torch.rand(20, 3) * 4
batch0 = torch.zeros(20, dtype=torch.long)
vs = torch.tensor([[0.5, 0.5, 0.5]])
coords = torch.tensor([[0, 0, 0, 0], [0, 1, 0, 0], [0, 0, 1, 0], [0, 1, 1, 0], [1, 5, 5, 5]], dtype=torch.int32)
keys, values = ops.hash_build(coords)
kmap = build_submanifold_map(coords, 3)
feats, weight = torch.randn(5, 2), torch.randn(27, 2, 3)

def conv_args(**override):
    args = dict(feats=feats, weight=weight, in_idx=kmap.in_idx, out_idx=kmap.out_idx, in_ptr=kmap.in_ptr,
                in_pos=kmap.in_pos, out_ptr=kmap.out_ptr, out_pos=kmap.out_pos, slot_kernel=kmap.slot_kernel,
                group_slots=list(kmap.group_slots), group_rows=list(kmap.group_rows), num_out=kmap.num_out,
                identity_offset=kmap.identity_offset, deterministic=True)
    args.update(override)
    return list(args.values())

def conv(**override):
    return ops.sparse_conv(*conv_args(**override))

def conv_backward(grad=None, **override):
    a = conv_args(**override)
    grad = torch.randn(a[11], 3) if grad is None else grad
    return ops._sparse_conv_backward(grad, *a[:11], a[12], a[13], [True, True])

nbr = kmap.neighbors

def asymmetric(table):
    table = table.clone()
    table[4, 0] = 0  # voxel 4 is isolated: voxel 0 does not list it back
    return table

def bad_ptr(ptr, row, value):
    ptr = ptr.clone()
    ptr[row] = value
    return ptr

mats = torch.eye(4).expand(2, 4, 4).contiguous()
mats[:, 0, 2] = 1.0
hw = torch.tensor([[8, 10], [6, 6]])
bw1 = torch.tensor([1.0], dtype=torch.float64)
maps = torch.randn(2, 3, 4, 5)
cam = torch.tensor([0, 1, 1, 0])
uv = torch.tensor([[1.0, 2.0], [0.5, 0.5], [3.0, 4.0], [9.0, 7.0]])
"""

# (case id, statement(s) run in the child, expected outcome). The outcome is either
# (exception type name, regex the message must match) or ("result", expression that must be true,
# evaluated with the statement's last value bound to `out`).
CASES: list[tuple[str, str, tuple[str, str]]] = [
    # ---- voxelize
    ("voxelize/nan-point", "ops.voxelize(pts.index_fill(0, torch.tensor([3]), NAN), batch0, vs)",
     ("ValueError", r"m3net.voxelize: point 3 has a non-finite coordinate")),
    ("voxelize/inf-point", "ops.voxelize(pts.index_fill(0, torch.tensor([4]), -INF), batch0, vs)",
     ("ValueError", r"point 4 has a non-finite coordinate")),
    ("voxelize/huge-point", "ops.voxelize(pts * 1e30, batch0, vs)", ("ValueError", r"outside the voxel index range")),
    ("voxelize/negative-batch", "ops.voxelize(pts, batch0 - 1, vs)", ("ValueError", r"point 0 has batch index -1")),
    ("voxelize/huge-batch", "ops.voxelize(pts, batch0 + 2**40, vs)", ("ValueError", r"point 0 has batch index")),
    ("voxelize/batch-beyond-sizes", "ops.voxelize(pts, batch0.index_fill(0, torch.tensor([9]), 1), vs.repeat(1, 1))",
     ("result", "out[0].shape[1] == 4")),  # one shared size row: any batch index <= 32767 is valid
    ("voxelize/batch-beyond-rows", "ops.voxelize(pts, batch0.index_fill(0, torch.tensor([9]), 2), vs.repeat(2, 1))",
     ("ValueError", r"point 9 has batch index 2")),
    ("voxelize/zero-size", "ops.voxelize(pts, batch0, vs * 0)", ("ValueError", r"positive finite")),
    ("voxelize/nan-size", "ops.voxelize(pts, batch0, vs * NAN)", ("ValueError", r"positive finite")),
    ("voxelize/tiny-size", "ops.voxelize(pts, batch0, vs.double() * 1e-300)", ("ValueError", r"outside the voxel index range")),
    ("voxelize/no-size-rows", "ops.voxelize(pts, batch0, vs[:0])", ("ValueError", r"at least one row")),
    ("voxelize/too-many-size-rows", "ops.voxelize(pts, batch0, vs.expand(40000, 3))", ("ValueError", r"at most 32768")),
    ("voxelize/int-points", "ops.voxelize(pts.int(), batch0, vs)", ("ValueError", r"float32 or float64")),
    ("voxelize/short-batch", "ops.voxelize(pts, batch0[:5], vs)", ("ValueError", r"entries but `points` has")),
    ("voxelize/empty", "ops.voxelize(pts[:0], batch0[:0], vs)", ("result", "out[0].shape == (0, 4)")),
    # ---- hash_build / hash_query
    ("hash_build/out-of-range", "ops.hash_build(torch.tensor([[0, 40000, 0, 0]], dtype=torch.int32))",
     ("ValueError", r"m3net.hash_build: row 0 .* outside the key range")),
    ("hash_build/negative-batch", "ops.hash_build(torch.tensor([[-1, 0, 0, 0]], dtype=torch.int32))",
     ("ValueError", r"outside the key range")),
    ("hash_build/duplicates", "ops.hash_build(coords[[0, 1, 0]])", ("ValueError", r"appears more than once")),
    ("hash_build/wrong-shape", "ops.hash_build(coords[:, :3])", ("ValueError", r"must be \[M, 4\]")),
    ("hash_build/empty", "ops.hash_build(coords[:0])", ("result", "out[0].numel() >= 16")),
    ("hash_query/capacity-not-power-of-two", "ops.hash_query(keys[:-1], values[:-1], coords)",
     ("ValueError", r"m3net.hash_query: table capacity must be a power of two")),
    ("hash_query/mismatched-table", "ops.hash_query(keys, values[:8], coords)", ("ValueError", r"matching 1-D")),
    ("hash_query/full-table", "ops.hash_query(torch.full((16,), 7, dtype=torch.long), torch.full((16,), 2**40, dtype=torch.long), coords)",
     ("result", "out.tolist() == [-1] * 5")),  # no empty slot: the probe loop still ends
    ("hash_query/garbage-values", "ops.hash_query(keys, torch.full_like(values, -2**62), coords)",
     ("result", "out.tolist() == [-2**62] * 5")),  # values are returned, never dereferenced
    ("hash_query/out-of-range-query", "ops.hash_query(keys, values, torch.tensor([[-5, 2**31 - 1, 0, 0]], dtype=torch.int32))",
     ("result", "out.tolist() == [-1]")),
    # ---- segment_reduce / gather_rows / _segment_max_backward
    ("segment_reduce/index-too-large", "ops.segment_reduce(torch.randn(4, 2), torch.tensor([0, 1, 9, 2]), 3, 'sum')",
     ("ValueError", r"m3net.segment_reduce: `index`\[2\] = 9 is outside \[0, 3\)")),
    ("segment_reduce/index-negative", "ops.segment_reduce(torch.randn(4, 2), torch.tensor([0, -1, 1, 2]), 3, 'max')",
     ("ValueError", r"`index`\[1\] = -1 is outside")),
    ("segment_reduce/index-huge", "ops.segment_reduce(torch.randn(2, 2), torch.tensor([2**62, 0]), 3, 'mean')",
     ("ValueError", r"is outside \[0, 3\)")),
    ("segment_reduce/negative-segments", "ops.segment_reduce(torch.randn(2, 2), torch.tensor([0, 0]), -1, 'sum')",
     ("ValueError", r"`num_segments` must be >= 0")),
    ("segment_reduce/huge-segments", "ops.segment_reduce(torch.randn(2, 2), torch.tensor([0, 0]), 2**50, 'sum')",
     ("RuntimeError", r"alloc|memory|size")),
    ("segment_reduce/bad-reduce", "ops.segment_reduce(torch.randn(2, 2), torch.tensor([0, 0]), 1, 'median')",
     ("ValueError", r"'sum', 'mean' or 'max'")),
    ("segment_reduce/nan-max", "ops.segment_reduce(torch.tensor([[1.0], [NAN], [3.0]]), torch.tensor([0, 0, 0]), 1, 'max')",
     ("result", "torch.isnan(out[0]).all() and out[1].tolist() == [[1]]")),
    ("segment_reduce/int-src", "ops.segment_reduce(torch.ones(2, 2, dtype=torch.long), torch.tensor([0, 0]), 1, 'sum')",
     ("ValueError", r"must be a floating tensor")),
    ("segment_reduce/1d-src", "ops.segment_reduce(torch.randn(4), torch.tensor([0, 0, 0, 0]), 1, 'sum')",
     ("ValueError", r"`src` must have 2 dimensions")),
    ("segment_reduce/grouping-order-out-of-range",
     "ops.segment_reduce(torch.randn(3, 1), torch.tensor([0, 0, 1]), 2, 'sum', torch.tensor([0, 7, 2]), torch.tensor([0, 2, 3]))",
     ("ValueError", r"`order`\[1\] = 7 is outside \[0, 3\)")),
    ("segment_reduce/grouping-interior-offset",
     "ops.segment_reduce(torch.randn(3, 1), torch.tensor([0, 0, 1]), 2, 'mean', torch.tensor([0, 1, 2]), torch.tensor([0, 9, 3]))",
     ("ValueError", r"`offsets` gives row [01] the entries")),
    ("segment_reduce/grouping-of-other-rows",
     "ops.segment_reduce(torch.randn(3, 1), torch.tensor([0, 0, 1]), 2, 'max', torch.tensor([2, 1, 0]), torch.tensor([0, 2, 3]))",
     ("ValueError", r"the grouping does not describe `index`")),
    ("segment_reduce/grouping-repeats-a-row",
     "ops.segment_reduce(torch.randn(3, 1), torch.tensor([0, 0, 1]), 2, 'sum', torch.tensor([0, 0, 2]), torch.tensor([0, 2, 3]))",
     ("ValueError", r"more than once")),
    ("segment_reduce/grouping-half-given",
     "ops.segment_reduce(torch.randn(3, 1), torch.tensor([0, 0, 1]), 2, 'sum', torch.tensor([0, 1, 2]))",
     ("ValueError", r"both `order` and `offsets`")),
    ("segment_reduce/short-index", "ops.segment_reduce(torch.randn(4, 2), torch.tensor([0]), 1, 'sum')",
     ("ValueError", r"entries but `src` has")),
    ("gather_rows/index-too-large", "ops.gather_rows(torch.randn(3, 2), torch.tensor([0, 3]))",
     ("ValueError", r"m3net.gather_rows: `index`\[1\] = 3 is outside \[0, 3\)")),
    ("gather_rows/index-negative", "ops.gather_rows(torch.randn(3, 2), torch.tensor([-2**40]))",
     ("ValueError", r"`index`\[0\] = -1099511627776 is outside")),
    ("gather_rows/empty-source", "ops.gather_rows(torch.randn(0, 2), torch.tensor([0]))", ("ValueError", r"is outside \[0, 0\)")),
    ("gather_rows/int32-index", "ops.gather_rows(torch.randn(3, 2), torch.tensor([0], dtype=torch.int32))",
     ("ValueError", r"`index` must be Long")),
    ("_segment_max_backward/argmax-too-large", "ops._segment_max_backward(torch.randn(2, 2), torch.tensor([[0, 1], [5, 0]]), 3)",
     ("ValueError", r"m3net._segment_max_backward: `argmax`\[2\] = 5 is outside \[-1, 3\)")),
    ("_segment_max_backward/argmax-below-minus-one", "ops._segment_max_backward(torch.randn(1, 2), torch.tensor([[-2, 0]]), 3)",
     ("ValueError", r"`argmax`\[0\] = -2 is outside")),
    ("_segment_max_backward/negative-rows", "ops._segment_max_backward(torch.randn(1, 1), torch.tensor([[0]]), -4)",
     ("ValueError", r"`num_rows` must be >= 0")),
    ("_segment_max_backward/shape-mismatch", "ops._segment_max_backward(torch.randn(2, 2), torch.tensor([[0, 1]]), 3)",
     ("ValueError", r"`argmax` has shape")),
    ("_segment_max_backward/1d", "ops._segment_max_backward(torch.randn(4), torch.tensor([0, 1, 2, 0]), 3)",
     ("ValueError", r"must have 2 dimensions")),
    ("_segment_max_backward/repeated-rows", "ops._segment_max_backward(torch.ones(3, 1), torch.tensor([[1], [1], [-1]]), 2)",
     ("result", "out.tolist() == [[0.0], [2.0]]")),  # defined: the repeated row accumulates
    # ---- kernel_map_neighbors
    ("kernel_map_neighbors/even-kernel", "ops.kernel_map_neighbors(keys, values, coords, 2, 1)",
     ("ValueError", r"m3net.kernel_map_neighbors: `kernel_size` must be odd")),
    ("kernel_map_neighbors/huge-kernel", "ops.kernel_map_neighbors(keys, values, coords, 2**31 + 1, 1)",
     ("ValueError", r"`kernel_size` must be odd and in \[1, 7\]")),
    ("kernel_map_neighbors/zero-dilation", "ops.kernel_map_neighbors(keys, values, coords, 3, 0)",
     ("ValueError", r"`dilation` must be in \[1, 1024\]")),
    ("kernel_map_neighbors/bad-table", "ops.kernel_map_neighbors(keys[:3], values[:3], coords, 3, 1)",
     ("ValueError", r"power of two")),
    ("kernel_map_neighbors/edge-of-range", "ops.kernel_map_neighbors(keys, values, torch.tensor([[32767, 32767, -32768, 32767]], dtype=torch.int32), 7, 1024)",
     ("result", "out.shape == (1, 343) and (out == -1).all()")),
    ("kernel_map_neighbors/garbage-table", "ops.kernel_map_neighbors(torch.full((16,), 3, dtype=torch.long), torch.full((16,), 2**40, dtype=torch.long), coords, 3, 1)",
     ("ValueError", r"m3net.kernel_map_neighbors: `table_values`\[0\] = 1099511627776 is outside \[-1, 2147483648\)")),
    # ---- sparse_conv / _sparse_conv_backward
    ("sparse_conv/in_idx-too-large", "conv(in_idx=kmap.in_idx.clone().fill_(99))",
     ("ValueError", r"m3net.sparse_conv: `in_idx/out_idx`\[0\] = 99 is outside \[-1, 5\)")),
    ("sparse_conv/in_idx-below-minus-one", "conv(in_idx=kmap.in_idx.clone().fill_(-7))", ("ValueError", r"= -7 is outside \[-1, 5\)")),
    ("sparse_conv/interior-ptr-too-large", "conv(out_ptr=bad_ptr(kmap.out_ptr, 2, 10**6))",
     ("ValueError", r"m3net.sparse_conv: `in_ptr/out_ptr` gives row [12] the entries")),
    ("sparse_conv/interior-ptr-negative", "conv(out_ptr=bad_ptr(kmap.out_ptr, 1, -3))", ("ValueError", r"gives row 0 the entries \[0, -3\)")),
    ("sparse_conv/pos-out-of-range", "conv(out_pos=kmap.out_pos.clone().fill_(2**30))",
     ("ValueError", r"`in_pos/out_pos`\[\d+\] = 1073741824 is outside")),
    ("sparse_conv/slot-kernel-out-of-range", "conv(slot_kernel=kmap.slot_kernel.clone().fill_(27))",
     ("ValueError", r"`slot_kernel`\[0\] = 27 is outside \[0, 27\)")),
    ("sparse_conv/group-rows-overflow", "conv(group_slots=[2**40, 2**40], group_rows=[2**40, 2**40])",
     ("ValueError", r"need 1..2\^31-1 slots")),
    ("sparse_conv/zero-slots", "conv(group_slots=[0] * len(kmap.group_slots))", ("ValueError", r"need 1..2\^31-1 slots")),
    ("sparse_conv/ptr-too-short", "conv(in_ptr=kmap.in_ptr[:-1])", ("ValueError", r"`in_ptr` must have 6 entries")),
    ("sparse_conv/negative-num-out", "conv(num_out=-1, identity_offset=-1)", ("ValueError", r"`num_out` must be >= 0")),
    ("sparse_conv/identity-out-of-range", "conv(identity_offset=27)", ("ValueError", r"`identity_offset` must be -1 or")),
    ("sparse_conv/dtype-mismatch", "conv(weight=weight.double())", ("ValueError", r"cast them to one dtype")),
    ("sparse_conv/int-features", "conv(feats=feats.long(), weight=weight.long())", ("ValueError", r"must be float32/float64")),
    ("sparse_conv/nan-features", "conv(feats=feats.clone().fill_(NAN))", ("result", "torch.isnan(out).all()")),
    # The backward reads out_idx (gathering grad_out), in_ptr/in_pos (reducing into grad_feats) and
    # in_idx (gathering feats for grad_weight); each error names the backward op, not the forward.
    ("_sparse_conv_backward/interior-ptr", "conv_backward(in_ptr=bad_ptr(kmap.in_ptr, 3, 10**9))",
     ("ValueError", r"^m3net\._sparse_conv_backward: `in_ptr/out_ptr` gives row 2 the entries")),
    ("_sparse_conv_backward/out_idx-too-large", "conv_backward(out_idx=kmap.out_idx.clone().fill_(5))",
     ("ValueError", r"^m3net\._sparse_conv_backward: `in_idx/out_idx`\[0\] = 5 is outside \[-1, 5\)")),
    ("_sparse_conv_backward/in_idx-too-large", "conv_backward(in_idx=kmap.in_idx.clone().fill_(7))",
     ("ValueError", r"^m3net\._sparse_conv_backward: `in_idx/out_idx`\[0\] = 7 is outside \[-1, 5\)")),
    ("_sparse_conv_backward/in_pos-out-of-range", "conv_backward(in_pos=kmap.in_pos.clone().fill_(2**30))",
     ("ValueError", r"^m3net\._sparse_conv_backward: `in_pos/out_pos`\[\d+\] = 1073741824 is outside")),
    ("_sparse_conv_backward/bad-grad-shape", "conv_backward(grad=torch.randn(5, 4))",
     ("ValueError", r"^m3net\._sparse_conv_backward: `grad_out` must be \[num_out, Cout=3\]")),
    ("_sparse_conv_backward/scalar-grad", "conv_backward(grad=torch.tensor(1.0))",
     ("ValueError", r"^m3net\._sparse_conv_backward: `grad_out` must have 2 dimensions, got shape \[\]")),
    ("_sparse_conv_backward/grad-rows", "conv_backward(grad=torch.randn(4, 3))",
     ("ValueError", r"^m3net\._sparse_conv_backward: an identity offset maps rows to themselves, so num_out \(4\)")),
    ("_sparse_conv_backward/weight-rank", "conv_backward(weight=torch.randn(27, 2))",
     ("ValueError", r"^m3net\._sparse_conv_backward: `weight` must have 3 dimensions")),
    ("_sparse_conv_backward/slot-kernel", "conv_backward(slot_kernel=kmap.slot_kernel.clone().fill_(-1))",
     ("ValueError", r"^m3net\._sparse_conv_backward: `slot_kernel`\[0\] = -1 is outside")),
    # ---- submanifold_conv / _submanifold_conv_backward
    ("submanifold_conv/nbr-too-large", "ops.submanifold_conv(feats, weight, nbr.clone().fill_(9))",
     ("ValueError", r"m3net.submanifold_conv: `nbr`\[0\] = 9 is outside \[-1, 5\)")),
    ("submanifold_conv/nbr-below-minus-one", "ops.submanifold_conv(feats, weight, nbr.clone().fill_(-3))",
     ("ValueError", r"`nbr`\[0\] = -3 is outside \[-1, 5\)")),
    ("submanifold_conv/nbr-asymmetric", "ops.submanifold_conv(feats, weight, asymmetric(nbr))",
     ("ValueError", r"m3net.submanifold_conv: `nbr` is not the neighbour table of a symmetric kernel over one voxel set: "
                    r"nbr\[4, 0\] = 0 but nbr\[0, 26\] = -1 \(expected 4\)")),
    ("submanifold_conv/nbr-wrong-volume", "ops.submanifold_conv(feats, weight, nbr[:, :8].contiguous())",
     ("ValueError", r"`nbr` must be \[N, K\] = \[5, 27\]")),
    ("submanifold_conv/nbr-int64", "ops.submanifold_conv(feats, weight, nbr.long())", ("ValueError", r"`nbr` must be Int")),
    ("submanifold_conv/dtype-mismatch", "ops.submanifold_conv(feats, weight.double(), nbr)", ("ValueError", r"cast them to one dtype")),
    ("submanifold_conv/nan-features", "ops.submanifold_conv(feats.clone().fill_(NAN), weight, nbr)",
     ("result", "torch.isnan(out).all()")),
    ("submanifold_conv/empty", "ops.submanifold_conv(feats[:0], weight, nbr[:0])", ("result", "out.shape == (0, 3)")),
    ("_submanifold_conv_backward/nbr-too-large", "ops._submanifold_conv_backward(torch.randn(5, 3), feats, weight, nbr.clone().fill_(5), [True, True])",
     ("ValueError", r"^m3net\._submanifold_conv_backward: `nbr`\[0\] = 5 is outside \[-1, 5\)")),
    ("_submanifold_conv_backward/grad-shape", "ops._submanifold_conv_backward(torch.randn(5, 4), feats, weight, nbr, [True, True])",
     ("ValueError", r"^m3net\._submanifold_conv_backward: `grad_out` must be \[N=5, Cout=3\]")),
    ("_submanifold_conv_backward/asymmetric", "ops._submanifold_conv_backward(torch.randn(5, 3), feats, weight, asymmetric(nbr), [True, False])",
     ("ValueError", r"^m3net\._submanifold_conv_backward: `nbr` is not the neighbour table")),
    # ---- project_points / sample_image_features / _sample_image_features_backward
    ("project_points/nan-points", "ops.project_points(torch.full((5, 3), NAN), mats, hw, 0.0)",
     ("result", "out[0].numel() == 0")),  # a NaN point is in no image
    ("project_points/nan-matrix", "ops.project_points(pts, mats * NAN, hw, 0.0)", ("result", "out[0].numel() == 0")),
    ("project_points/zero-image", "ops.project_points(pts, mats, hw * 0, 0.0)", ("ValueError", r"m3net.project_points: image sizes must be positive")),
    ("project_points/nan-min-depth", "ops.project_points(pts, mats, hw, NAN)", ("ValueError", r"`min_depth` must be finite")),
    ("project_points/bad-matrix-shape", "ops.project_points(pts, mats[:, :2], hw, 0.0)", ("ValueError", r"must be \[K, 3, 4\] or \[K, 4, 4\]")),
    ("project_points/camera-count-mismatch", "ops.project_points(pts, mats, hw[:1], 0.0)", ("ValueError", r"rows but there are 2 cameras")),
    ("sample_image_features/nan-pixel", "ops.sample_image_features(maps, cam, uv.index_fill(0, torch.tensor([2]), NAN), hw)",
     ("ValueError", r"m3net.sample_image_features: pair 2 has a non-finite pixel coordinate")),
    ("sample_image_features/inf-pixel", "ops.sample_image_features(maps, cam, uv.index_fill(0, torch.tensor([1]), INF), hw)",
     ("ValueError", r"pair 1 has a non-finite pixel coordinate")),
    ("sample_image_features/camera-out-of-range", "ops.sample_image_features(maps, cam + 2, uv, hw)",
     ("ValueError", r"`camera_index`\[0\] = 2 is outside \[0, 2\)")),
    ("sample_image_features/zero-image", "ops.sample_image_features(maps, cam, uv, hw * 0)", ("ValueError", r"image sizes must be positive")),
    ("sample_image_features/empty-map", "ops.sample_image_features(maps[:, :, :0], cam, uv, hw)", ("ValueError", r"feature maps must be non-empty")),
    ("sample_image_features/far-pixel", "ops.sample_image_features(maps, cam, uv * 1e30, hw)",
     ("result", "torch.isfinite(out).all()")),  # finite but far: clamped to the border
    ("_sample_image_features_backward/nan-pixel",
     "ops._sample_image_features_backward(torch.randn(4, 3), cam, uv.index_fill(0, torch.tensor([0]), NAN), hw, [2, 3, 4, 5])",
     ("ValueError", r"m3net._sample_image_features_backward: pair 0 has a non-finite pixel coordinate")),
    ("_sample_image_features_backward/zero-width-map",
     "ops._sample_image_features_backward(torch.randn(4, 3), cam, uv, hw, [2, 3, 4, 0])", ("ValueError", r"with h, w > 0")),
    ("_sample_image_features_backward/negative-shape",
     "ops._sample_image_features_backward(torch.randn(4, 3), cam, uv, hw, [-2, 3, 4, 5])", ("ValueError", r"with h, w > 0")),
    ("_sample_image_features_backward/camera-out-of-range",
     "ops._sample_image_features_backward(torch.randn(4, 3), cam * 9, uv, hw, [2, 3, 4, 5])", ("ValueError", r"`camera_index`\[1\] = 9 is outside")),
    ("_sample_image_features_backward/grad-shape",
     "ops._sample_image_features_backward(torch.randn(3, 3), cam, uv, hw, [2, 3, 4, 5])", ("ValueError", r"`grad_out` must be \[P, C\]")),
    # ---- mean_shift (tests/hostile_mean_shift.py holds the op's full hostile list)
    ("mean_shift/nan-point", "ops.mean_shift(pts.double().index_fill(0, torch.tensor([3]), NAN), batch0, bw1, 1, True, 300)",
     ("ValueError", r"m3net.mean_shift: `points` has 1 rows with NaN or inf \(first at row 3\)")),
    ("mean_shift/zero-bandwidth", "ops.mean_shift(pts.double(), batch0, bw1 * 0, 1, True, 300)",
     ("ValueError", r"every bandwidth must be finite and > 0")),
    ("mean_shift/nan-bandwidth", "ops.mean_shift(pts.double(), batch0, bw1 * NAN, 1, True, 300)",
     ("ValueError", r"every bandwidth must be finite and > 0")),
    ("mean_shift/negative-batch", "ops.mean_shift(pts.double(), batch0 - 1, bw1, 1, True, 300)", ("ValueError", r"`batch`\[0\] = -1 is outside")),
    ("mean_shift/batch-beyond-bandwidths", "ops.mean_shift(pts.double(), batch0 + 1, bw1, 1, True, 300)",
     ("ValueError", r"`batch`\[0\] = 1 is outside \[0, 1\)")),
    ("mean_shift/nine-dims", "ops.mean_shift(torch.rand(20, 9, dtype=torch.float64), batch0, bw1, 1, True, 300)",
     ("ValueError", r"1 <= D <= 8")),
    ("mean_shift/overflowing-coordinates", "ops.mean_shift(pts.double() * 1e300, batch0, bw1 * 1e-300, 1, True, 300)",
     ("ValueError", r"at most 1e\+150 is supported")),
    ("mean_shift/negative-max-iter", "ops.mean_shift(pts.double(), batch0, bw1, 1, True, -1)", ("ValueError", r"`max_iter` must be >= 0")),
    ("mean_shift/empty", "ops.mean_shift(pts.double()[:0], batch0[:0], bw1, 1, True, 300)",
     ("result", "out[0].shape == (0,) and out[1].shape == (0, 3)")),
    # ---- knn_query
    ("knn_query/nan-point", "ops.knn_query(pts.index_fill(0, torch.tensor([3]), NAN), batch0, 4)",
     ("ValueError", r"m3net.knn_query: point 3 has a non-finite coordinate")),
    ("knn_query/k-zero", "ops.knn_query(pts, batch0, 0)", ("ValueError", r"`k` must be in \[1, 64\], got 0")),
    ("knn_query/k-too-large", "ops.knn_query(pts, batch0, 65)", ("ValueError", r"`k` must be in \[1, 64\], got 65")),
    ("knn_query/negative-batch", "ops.knn_query(pts, batch0 - 1, 4)", ("ValueError", r"point 0 has batch index -1")),
    ("knn_query/huge-batch", "ops.knn_query(pts, batch0 + 2**40, 4)", ("ValueError", r"point 0 has batch index 1099511627776")),
    ("knn_query/far-outlier", "ops.knn_query(torch.cat([pts, torch.tensor([[3e38, 0.0, 0.0]])]), torch.zeros(21, dtype=torch.long), 4)",
     ("result", "out[0][-1, 0] == 20 and torch.isfinite(out[1]).all()")),
    ("knn_query/fewer-points-than-k", "ops.knn_query(pts[:3], batch0[:3], 5)",
     ("result", "(out[0][:, 3:] == -1).all() and torch.isinf(out[1][:, 3:]).all()")),
    ("knn_query/empty", "ops.knn_query(pts[:0], batch0[:0], 4)", ("result", "out[0].shape == (0, 4)")),
    # ---- gather_neighbors
    ("gather_neighbors/index-out-of-range", "ops.gather_neighbors(torch.randn(5, 3), torch.tensor([[0, 5]]))",
     ("ValueError", r"m3net.gather_neighbors: `index` values must lie in \[-1, 5\)")),
    ("gather_neighbors/index-below-padding", "ops.gather_neighbors(torch.randn(5, 3), torch.tensor([[0, -2]]))",
     ("ValueError", r"`index` values must lie in \[-1, 5\)")),
    ("gather_neighbors/empty-source", "ops.gather_neighbors(torch.randn(0, 3), torch.tensor([[0]]))",
     ("ValueError", r"`index` values must lie in \[-1, 0\)")),
    ("gather_neighbors/one-dim-index", "ops.gather_neighbors(torch.randn(5, 3), torch.tensor([0, 1]))",
     ("ValueError", r"`index` must have 2 dimensions")),
    ("gather_neighbors/padding", "ops.gather_neighbors(torch.randn(5, 3), torch.tensor([[0, -1]]))",
     ("result", "out.shape == (1, 2, 3) and (out[0, 1] == 0).all()")),    # ---- serialize
    ("serialize/negative-coordinate", "ops.serialize(coords * torch.tensor([1, 1, -1, 1], dtype=torch.int32), 'z', 4)",
     ("ValueError", r"m3net.serialize: coords row 2 = \(0, 0, -1, 0\) is outside the encodable range")),
    ("serialize/beyond-depth", "ops.serialize(coords.abs(), 'hilbert', 2)",
     ("ValueError", r"m3net.serialize: coords row 4 = \(1, 5, 5, 5\) is outside the encodable range")),
    ("serialize/huge-batch", "ops.serialize(torch.tensor([[2**31 - 1, 0, 0, 0]], dtype=torch.int32), 'z', 16)",
     ("ValueError", r"batch in \[0, 32767\]")),
    ("serialize/depth-zero", "ops.serialize(coords.abs(), 'z', 0)", ("ValueError", r"`depth` must be in \[1, 16\], got 0")),
    ("serialize/unknown-order", "ops.serialize(coords.abs(), 'peano', 8)", ("ValueError", r"`order` must be 'z'")),
    ("serialize/int64-coords", "ops.serialize(coords.long(), 'z', 8)", ("ValueError", r"`coords` must be Int")),
    ("serialize/empty", "ops.serialize(coords[:0], 'hilbert', 16)", ("result", "out.shape == (0,)")),
    ("serialize/non-contiguous", "ops.serialize(torch.cat([coords.abs(), coords.abs()], 1)[:, ::2], 'z', 8)",
     ("result", "torch.equal(out, ops.serialize(coords.abs()[:, [0, 2, 0, 2]].contiguous(), 'z', 8))")),
    # ---- patch_partition
    ("patch_partition/decreasing", "ops.patch_partition(torch.tensor([0, 5, 2]), 4)",
     ("ValueError", r"m3net.patch_partition: `offsets` must be non-decreasing, but offsets\[1\] = 5 > offsets\[2\] = 2")),
    ("patch_partition/nonzero-start", "ops.patch_partition(torch.tensor([-3, 5]), 4)",
     ("ValueError", r"`offsets`\[0\] must be 0, got -3")),
    ("patch_partition/patch-zero", "ops.patch_partition(torch.tensor([0, 5]), 0)", ("ValueError", r"`patch_size` must be in \[1, ")),
    ("patch_partition/patch-huge", "ops.patch_partition(torch.tensor([0, 5]), 2**40)", ("ValueError", r"`patch_size` must be in \[1, ")),
    ("patch_partition/empty-offsets", "ops.patch_partition(torch.zeros(0, dtype=torch.long), 4)", ("ValueError", r"B \+ 1 >= 1")),
    ("patch_partition/float-offsets", "ops.patch_partition(torch.tensor([0.0, 5.0]), 4)", ("ValueError", r"`offsets` must be Long")),
    ("patch_partition/no-samples", "ops.patch_partition(torch.tensor([0]), 4)", ("result", "out[0].shape == (0,) and out[1].shape == (0,)")),
]

CHILD = """
import json, sys
{prelude}
cases = json.loads(sys.stdin.read())
for case_id, statement in cases:
    print(json.dumps({{"start": case_id}}), flush=True)
    scope = dict(globals())
    try:
        exec(compile(statement if "\\n" in statement else "out = " + statement, case_id, "exec"), scope)
        print(json.dumps({{"case": case_id, "raised": None, "scope_out": "out" in scope}}), flush=True)
        expectation = EXPECT.get(case_id)
        ok = bool(eval(expectation, dict(scope))) if expectation else None
        print(json.dumps({{"case": case_id, "check": ok}}), flush=True)
    except Exception as exc:
        print(json.dumps({{"case": case_id, "raised": type(exc).__name__, "message": str(exc)[:2000]}}), flush=True)
"""


def _run(cases: list[tuple[str, str, tuple[str, str]]]) -> dict[str, dict]:
    """Run the cases, resuming in a fresh child after one that kills its child."""
    expect = {cid: outcome[1] for cid, _, outcome in cases if outcome[0] == "result"}
    script = CHILD.format(prelude=PRELUDE + f"\nEXPECT = {expect!r}\n")
    results: dict[str, dict] = {}
    pending = [(cid, stmt) for cid, stmt, _ in cases]
    while pending:
        proc = subprocess.run([sys.executable, "-c", script], input=json.dumps(pending), capture_output=True,
                              text=True, timeout=300)
        started = None
        for line in proc.stdout.splitlines():
            record = json.loads(line)
            if "start" in record:
                started = record["start"]
                results.setdefault(started, {})
            else:
                results[record["case"]].update({k: v for k, v in record.items() if k != "case"})
        done = [cid for cid, _ in pending if "raised" in results.get(cid, {})]
        if proc.returncode != 0:  # killed mid-case (a signal) or crashed: record it, continue after it
            results.setdefault(started, {})["died"] = (proc.returncode, proc.stderr[-2000:])
            done.append(started)
        pending = [(cid, stmt) for cid, stmt in pending if cid not in done]
        if proc.returncode == 0 and pending:
            raise AssertionError(f"child exited early without running {[cid for cid, _ in pending]}: {proc.stderr}")
    return results


@pytest.fixture(scope="module")
def results() -> dict[str, dict]:
    return _run(CASES)


def _registered_ops() -> set[str]:
    return {name.split("::", 1)[1] for name in torch._C._dispatch_get_all_op_names() if name.startswith("m3net::")}


def test_every_registered_op_is_fuzzed():
    fuzzed = {cid.split("/", 1)[0] for cid, _, _ in CASES}
    missing = _registered_ops() - fuzzed
    assert not missing, f"registered ops without fuzz cases: {sorted(missing)}"


@pytest.mark.parametrize("case_id,statement,outcome", CASES, ids=[c[0] for c in CASES])
def test_hostile_input(case_id, statement, outcome, results):
    import re

    result = results[case_id]
    assert "died" not in result, f"{case_id}: the child died (exit {result['died'][0]}): {result['died'][1]}"
    kind, expected = outcome
    if kind == "result":
        assert result["raised"] is None, f"{case_id}: expected a defined result, got {result['raised']}: {result.get('message')}"
        assert result["check"] is True, f"{case_id}: result check `{expected}` failed"
        return
    assert result["raised"] == kind, f"{case_id}: expected {kind}, got {result['raised']}: {result.get('message')}"
    assert re.search(expected, result["message"]), f"{case_id}: message {result['message']!r} does not match {expected!r}"
    op = case_id.split("/", 1)[0]
    if kind == "ValueError":  # a clear message names the op it came from, not one that shares its kernels
        assert result["message"].startswith(f"m3net.{op}: "), result["message"]


def test_a_crashing_case_is_reported_as_a_signal():
    """The harness itself: a child killed by SIGSEGV is caught and the later cases still run."""
    cases = [("crash/segv", "import os, signal\nos.kill(os.getpid(), signal.SIGSEGV)", ("ValueError", "")),
             ("after/ok", "ops.gather_rows(torch.randn(3, 2), torch.tensor([9]))", ("ValueError", ""))]
    out = _run(cases)
    assert out["crash/segv"]["died"][0] == -11
    assert out["after/ok"]["raised"] == "ValueError"



CUDA_CASES = [
    ("gather_rows", "ops.gather_rows(torch.randn(3, 2, device='cuda'), torch.tensor([0, 3], device='cuda'))",
     r"m3net.gather_rows: `index`\[1\] = 3 is outside \[0, 3\)"),
    ("segment_reduce", "ops.segment_reduce(torch.randn(3, 2, device='cuda'), torch.tensor([0, 5, 1], device='cuda'), 2, 'sum')",
     r"`index`\[1\] = 5 is outside \[0, 2\)"),
    ("_segment_max_backward", "ops._segment_max_backward(torch.randn(1, 1, device='cuda'), torch.tensor([[4]], device='cuda'), 2)",
     r"`argmax`\[0\] = 4 is outside"),
    ("sparse_conv", "conv(feats=feats.cuda(), weight=weight.cuda(), in_idx=kmap.in_idx.cuda().fill_(9), out_idx=kmap.out_idx.cuda(), "
     "in_ptr=kmap.in_ptr.cuda(), in_pos=kmap.in_pos.cuda(), out_ptr=bad_ptr(kmap.out_ptr, 1, 10**6).cuda(), "
     "out_pos=kmap.out_pos.cuda(), slot_kernel=kmap.slot_kernel.cuda())", r"m3net.sparse_conv: `(in_ptr|out_ptr|in_idx)`"),
    ("_sparse_conv_backward", "conv_backward(grad=torch.randn(5, 3, device='cuda'), feats=feats.cuda(), weight=weight.cuda(), "
     "in_idx=kmap.in_idx.cuda(), out_idx=kmap.out_idx.cuda().fill_(9), in_ptr=kmap.in_ptr.cuda(), in_pos=kmap.in_pos.cuda(), "
     "out_ptr=kmap.out_ptr.cuda(), out_pos=kmap.out_pos.cuda(), slot_kernel=kmap.slot_kernel.cuda())",
     r"^m3net\._sparse_conv_backward: `out_idx`\[0\] = 9 is outside \[-1, 5\)"),
    ("submanifold_conv", "ops.submanifold_conv(torch.randn(5, 16, device='cuda', dtype=torch.half), "
     "torch.randn(27, 16, 16, device='cuda', dtype=torch.half), nbr.cuda().fill_(9))",
     r"m3net.submanifold_conv: `nbr`\[0\] = 9 is outside \[-1, 5\)"),
    ("submanifold_conv-chunked", "ops.submanifold_conv(feats.cuda(), weight.cuda(), nbr.cuda().fill_(9))",
     r"m3net.submanifold_conv: `nbr`\[0\] = 9 is outside \[-1, 5\)"),
    ("_submanifold_conv_backward", "ops._submanifold_conv_backward(torch.randn(5, 16, device='cuda', dtype=torch.half), "
     "torch.randn(5, 16, device='cuda', dtype=torch.half), torch.randn(27, 16, 16, device='cuda', dtype=torch.half), "
     "nbr.cuda().fill_(7), [True, True])", r"^m3net\._submanifold_conv_backward: `nbr`\[0\] = 7 is outside \[-1, 5\)"),
    ("sample_image_features", "ops.sample_image_features(maps.cuda(), cam.cuda(), uv.cuda() * NAN, hw.cuda())",
     r"non-finite pixel coordinate"),
    ("serialize", "ops.serialize(coords.abs().cuda(), 'hilbert', 2)", r"m3net.serialize: coords row 4 = \(1, 5, 5, 5\)"),
]


# The device-side assert's own text (printed by the CUDA runtime, not in the Python exception) of
# the cases whose kernels serve more than one op: it must name the op that ran them.
CUDA_DEVICE_MESSAGES = {"sparse_conv": r"m3net\.sparse_conv: in_", "_sparse_conv_backward": r"m3net\._sparse_conv_backward: in_",
                        "submanifold_conv": r"m3net\.submanifold_conv: nbr value",
                        "submanifold_conv-chunked": r"m3net\.submanifold_conv: nbr value",
                        "_submanifold_conv_backward": r"m3net\._submanifold_conv_backward: nbr value"}

# The child prints the exception's class hierarchy, so a subclass counts as its base: torch 2.11
# raises a device-side assert as torch.AcceleratorError, a RuntimeError subclass.
REPORT_EXCEPTION = "print(','.join(c.__name__ for c in type(exc).__mro__), '|', str(exc).replace(chr(10), ' '))"


def raised_as(report_line: str, expected_type: str, pattern: str) -> bool:
    """Whether a child's ``REPORT_EXCEPTION`` line shows an ``expected_type`` (or subclass) whose
    message matches ``pattern``."""
    classes, sep, text = report_line.partition(" | ")
    return bool(sep) and expected_type in classes.split(",") and re.search(pattern, text) is not None


def test_raised_as_accepts_subclasses_and_rejects_other_types():
    accelerator = "AcceleratorError,RuntimeError,Exception,BaseException,object | CUDA error: device-side assert triggered"
    assert raised_as(accelerator, "RuntimeError", "device-side assert")
    assert not raised_as(accelerator, "ValueError", "device-side assert")
    assert not raised_as("TypeError,Exception,BaseException,object | device-side assert", "RuntimeError", "device-side assert")
    assert not raised_as("RuntimeError,Exception,BaseException,object | out of memory", "RuntimeError", "device-side assert")
    assert not raised_as("NO ERROR", "RuntimeError", "")


@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs a CUDA GPU")
@pytest.mark.parametrize("name,statement,message", CUDA_CASES, ids=[c[0] for c in CUDA_CASES])
def test_cuda_bad_indices_fail_cleanly(name, statement, message):
    """CUDA: by default a device-side assert (a RuntimeError or subclass, no memory corruption);
    with M3NET_CHECK_INDICES=1 the CPU's ValueError naming the entry. Each in its own child (an
    assert leaves the CUDA context unusable)."""
    import os

    # cuBLAS is initialised before the bad launch, as in any run that reaches these ops: a handle
    # created after the assert would be the first call to see the poisoned context and report
    # CUBLAS_STATUS_INTERNAL_ERROR instead (the backward runs a bad gather before its first GEMM).
    warm_cublas = "(torch.ones(2, 2, device='cuda') @ torch.ones(2, 2, device='cuda')).sum().item()"
    script = PRELUDE + f"\n{warm_cublas}\ntry:\n    {statement}\n    torch.cuda.synchronize()\n    print('NO ERROR')\n" \
             f"except Exception as exc:\n    {REPORT_EXCEPTION}\n"
    for debug, expected_type, expected in (("0", "RuntimeError", "device-side assert"), ("1", "ValueError", message)):
        env = {**os.environ, "M3NET_CHECK_INDICES": debug}
        proc = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True, timeout=300, env=env)
        assert proc.returncode == 0, f"M3NET_CHECK_INDICES={debug}: child died ({proc.returncode}): {proc.stderr[-2000:]}"
        last = proc.stdout.strip().splitlines()[-1]
        assert raised_as(last, expected_type, expected), f"M3NET_CHECK_INDICES={debug}: {proc.stdout[-2000:]}"
        if debug == "0" and name in CUDA_DEVICE_MESSAGES:
            assert re.search(CUDA_DEVICE_MESSAGES[name], proc.stdout + proc.stderr), proc.stderr[-2000:]
