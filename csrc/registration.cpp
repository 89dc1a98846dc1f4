// The one schema block of the m3net operator library. Each backend file registers its kernels
// with its own TORCH_LIBRARY_IMPL(m3net, CPU|CUDA, m); Python adds fake kernels and autograd
// formulas (python/m3net/ops/). Ops whose name starts with `_` exist for backward passes only.
// One section per op family, in this order: voxel hashing, sparse convolution, point-to-pixel
// projection, mean-shift clustering; the neighbour-search (kNN) and the serialization families
// add their sections after them. Argument checks live in csrc/include/m3net/checks.h, in the same sections.
#include <Python.h>
#include <torch/library.h>

// Importing `m3net._C` loads this shared object, which runs the registrations below. The module
// itself is empty: no libtorch_python linkage, no pybind11 ABI coupling.
extern "C" {
PyObject* PyInit__C(void) {
  static struct PyModuleDef module_def = {PyModuleDef_HEAD_INIT, "_C", nullptr, -1, nullptr};
  return PyModule_Create(&module_def);
}
}

// Each section names the Python module that registers its ops' fake kernels
// (m.set_python_module applies to the ops def'ed after it): loading _C on its own, e.g. with
// torch.ops.load_library, then makes torch import that module when an op first needs its fake.
TORCH_LIBRARY(m3net, m) {
  // ---- voxel hashing ---------------------------------------------------------------------
  m.set_python_module("m3net.ops.voxel");
  // Unique voxels sorted by (b, x, y, z); point2voxel maps each point to its voxel row;
  // point_order lists the points grouped by voxel (ascending within each): with
  // offsets = [0, cumsum(counts)] it is the CSR grouping the reductions below accept.
  // voxel_size may stay on the CPU for points on any device.
  m.def("voxelize(Tensor points, Tensor batch, Tensor voxel_size) -> "
        "(Tensor coords, Tensor point2voxel, Tensor counts, Tensor point_order)");
  // Hash table over unique (b, x, y, z) int32 rows: (keys int64 [cap], values int64 [cap]).
  m.def("hash_build(Tensor coords) -> (Tensor table_keys, Tensor table_values)");
  // Row index of each query coordinate in the table, -1 where absent.
  m.def("hash_query(Tensor table_keys, Tensor table_values, Tensor coords) -> Tensor");
  // Row reduction into segments (reduce = sum | mean | max); argmax is [S, C] for max, else [0].
  // order/offsets (optional): the rows grouped by segment (order[offsets[s]:offsets[s+1]] are
  // segment s's rows, e.g. voxelize's point_order), used instead of grouping `index` again.
  m.def("segment_reduce(Tensor src, Tensor index, SymInt num_segments, str reduce, Tensor? order=None, "
        "Tensor? offsets=None) -> (Tensor out, Tensor argmax)");
  // out[i] = src[index[i]]; order/offsets (optional): `index` grouped by value, for the backward.
  m.def("gather_rows(Tensor src, Tensor index, Tensor? order=None, Tensor? offsets=None) -> Tensor");
  m.def("_segment_max_backward(Tensor grad_out, Tensor argmax, SymInt num_rows) -> Tensor");

  // ---- sparse convolution ----------------------------------------------------------------
  m.set_python_module("m3net.ops.kernel_map");
  // Neighbour table of a stride-1 convolution: nbr int32 [M, K], nbr[o, k] = row (in the table)
  // of the voxel at out_coords[o] + dilation * (offset_k - kernel_size // 2), or -1. Offsets k
  // enumerate (dx, dy, dz) in [0, kernel_size)^3, dz fastest (conv3d's weight order).
  m.def("kernel_map_neighbors(Tensor table_keys, Tensor table_values, Tensor out_coords, int kernel_size, "
        "int dilation) -> Tensor");
  // out[o] = sum over pair rows q with out_idx[q] == o of feats[in_idx[q]] @ weight[k(q)], plus
  // feats[o] @ weight[identity_offset] when identity_offset >= 0. Pair rows are slots (slot s uses
  // weight[slot_kernel[s]]) in groups of group_slots[g] slots x group_rows[g] rows; -1 pads.
  // (in|out)_ptr/_pos: the pair rows of each input/output row (CSR) for the atomic-free reductions.
  m.set_python_module("m3net.ops.sparse_conv");
  m.def("sparse_conv(Tensor feats, Tensor weight, Tensor in_idx, Tensor out_idx, Tensor in_ptr, Tensor in_pos, "
        "Tensor out_ptr, Tensor out_pos, Tensor slot_kernel, int[] group_slots, int[] group_rows, SymInt num_out, "
        "int identity_offset, bool deterministic) -> Tensor");
  m.def("_sparse_conv_backward(Tensor grad_out, Tensor feats, Tensor weight, Tensor in_idx, Tensor out_idx, "
        "Tensor in_ptr, Tensor in_pos, Tensor out_ptr, Tensor out_pos, Tensor slot_kernel, int[] group_slots, "
        "int[] group_rows, int identity_offset, bool deterministic, bool[2] output_mask) -> "
        "(Tensor grad_feats, Tensor grad_weight)");
  // The submanifold convolution from its neighbour table nbr int32 [N, K] (kernel_map_neighbors of
  // the input's own voxels, centre included): out[o] = sum_k feats[nbr[o, k]] @ weight[k] over
  // nbr[o, k] >= 0, without pair lists (an implicit GEMM; deterministic). The backward reads the same
  // table, which must be symmetric: nbr[o, k] == i <=> nbr[i, K-1-k] == o.
  m.def("submanifold_conv(Tensor feats, Tensor weight, Tensor nbr) -> Tensor");
  m.def("_submanifold_conv_backward(Tensor grad_out, Tensor feats, Tensor weight, Tensor nbr, bool[2] output_mask) "
        "-> (Tensor grad_feats, Tensor grad_weight)");

  // ---- point-to-pixel projection ---------------------------------------------------------
  m.set_python_module("m3net.ops.projection");
  // Compact (point, camera) pairs with depth > min_depth inside the image, ordered by (camera,
  // point): point_index int64 [P], camera_index int64 [P], uv [P, 2] (pixels), depth [P].
  m.def("project_points(Tensor points, Tensor lidar2img, Tensor image_hw, float min_depth) -> "
        "(Tensor point_index, Tensor camera_index, Tensor uv, Tensor depth)");
  // Bilinear sample of feature maps [K, C, h, w] at pixel uv of camera camera_index -> [P, C].
  m.def("sample_image_features(Tensor features, Tensor camera_index, Tensor uv, Tensor image_hw) -> Tensor");
  m.def("_sample_image_features_backward(Tensor grad_out, Tensor camera_index, Tensor uv, "
        "Tensor image_hw, SymInt[] feature_shape) -> Tensor");

  // ---- mean-shift clustering -------------------------------------------------------------
  m.set_python_module("m3net.ops.mean_shift");
  // scikit-learn's MeanShift(bandwidth, bin_seeding=True, min_bin_freq, cluster_all, max_iter)
  // per sample (batch [N] in [0, B), bandwidth [B]): labels [N] int64 index the batch-wide
  // centers [K, D] (-1 = unassigned), center_batch [K] the sample of each centre.
  m.def("mean_shift(Tensor points, Tensor batch, Tensor bandwidth, int min_bin_freq, bool cluster_all, "
        "int max_iter) -> (Tensor labels, Tensor centers, Tensor center_batch)");

  // ---- neighbours ------------------------------------------------------------------------
  // Exact k nearest neighbours of every point among the points of its own sample (batch index),
  // k <= 64, ordered by (distance, index): index int64 [N, k] (global rows; -1 where the sample has
  // fewer than k points), distance [N, k] Euclidean (+inf where index is -1).
  m.set_python_module("m3net.ops.neighbors");
  m.def("knn_query(Tensor points, Tensor batch, int k) -> (Tensor index, Tensor distance)");
  // out[n, s] = src[index[n, s]], zeros where index[n, s] == -1: [N, k, C] from [M, C] and [N, k].
  m.def("gather_neighbors(Tensor src, Tensor index) -> Tensor");

  // ---- serialization ---------------------------------------------------------------------
  // Space-filling-curve codes of int32 (b, x, y, z) voxel rows, x, y, z in [0, 2^depth):
  // int64 b << (3 * depth) | curve(x, y, z); order = z | z-trans | hilbert | hilbert-trans
  // (-trans: x and y swapped). Sorting the codes orders each sample along the curve.
  m.set_python_module("m3net.ops.serialization");
  m.def("serialize(Tensor coords, str order, int depth) -> Tensor");
  // Patches of exactly patch_size slots over the sorted rows of each sample (offsets int64 [B + 1],
  // CSR): pad_index [S] the row each slot reads, unpad_index [N] the slot of each row, key_valid
  // [S] false for the repeated slots of samples with fewer than patch_size rows.
  m.def("patch_partition(Tensor offsets, int patch_size) -> (Tensor pad_index, Tensor unpad_index, Tensor key_valid)");
}
