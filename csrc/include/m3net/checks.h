// Input validation shared by every backend: both the CPU and the CUDA kernels call these, so an
// op fails with the same message wherever it runs.
#pragma once

#include <ATen/ATen.h>
#include <c10/util/Exception.h>

#include <string>

#include "m3net/hash.h"

namespace m3net {

constexpr int64_t kBatchMaxSamples = kBatchMax + 1;

// TORCH_CHECK_VALUE raises ValueError in Python; TORCH_CHECK raises RuntimeError.
inline void check_dtype(const at::Tensor& t, at::ScalarType dtype, const char* op, const char* name) {
  TORCH_CHECK_VALUE(t.scalar_type() == dtype, op, ": `", name, "` must be ", c10::toString(dtype),
                    ", got ", c10::toString(t.scalar_type()));
}

inline void check_floating(const at::Tensor& t, const char* op, const char* name) {
  TORCH_CHECK_VALUE(t.scalar_type() == at::kFloat || t.scalar_type() == at::kDouble, op, ": `",
                    name, "` must be float32 or float64, got ", c10::toString(t.scalar_type()));
}

inline void check_dim(const at::Tensor& t, int64_t dim, const char* op, const char* name) {
  TORCH_CHECK_VALUE(t.dim() == dim, op, ": `", name, "` must have ", dim, " dimensions, got shape ",
                    t.sizes());
}

inline void check_same_device(const at::Tensor& a, const at::Tensor& b, const char* op,
                              const char* name_a, const char* name_b) {
  TORCH_CHECK_VALUE(a.device() == b.device(), op, ": `", name_a, "` is on ", a.device(), " but `",
                    name_b, "` is on ", b.device(), "; move both to the same device");
}

inline void check_voxelize_inputs(const at::Tensor& points, const at::Tensor& batch,
                                  const at::Tensor& voxel_size) {
  constexpr const char* op = "m3net.voxelize";
  check_floating(points, op, "points");
  check_dim(points, 2, op, "points");
  TORCH_CHECK_VALUE(points.size(1) >= 3, op, ": `points` must be [N, >=3], got shape ",
                    points.sizes());
  check_dtype(batch, at::kLong, op, "batch");
  check_dim(batch, 1, op, "batch");
  TORCH_CHECK_VALUE(batch.size(0) == points.size(0), op, ": `batch` has ", batch.size(0),
                    " entries but `points` has ", points.size(0), " rows");
  check_floating(voxel_size, op, "voxel_size");
  TORCH_CHECK_VALUE(voxel_size.dim() == 2 && voxel_size.size(1) == 3, op,
                    ": `voxel_size` must be [B, 3] (one row per sample), got shape ",
                    voxel_size.sizes());
  TORCH_CHECK_VALUE(voxel_size.size(0) >= 1, op, ": `voxel_size` needs at least one row");
  TORCH_CHECK_VALUE(voxel_size.size(0) <= kBatchMaxSamples, op, ": at most ", kBatchMaxSamples,
                    " samples per batch, got ", voxel_size.size(0));
  check_same_device(points, batch, op, "points", "batch");
  check_same_device(points, voxel_size, op, "points", "voxel_size");
}

// Index tensors into a segment/row space [0, bound): int64, 1-D, same device; range checked.
inline void check_index(const at::Tensor& index, int64_t bound, const char* op, const char* name) {
  check_dtype(index, at::kLong, op, name);
  check_dim(index, 1, op, name);
  if (index.numel() == 0) return;
  auto [lo, hi] = at::aminmax(index);
  const int64_t lo_v = lo.item<int64_t>(), hi_v = hi.item<int64_t>();
  TORCH_CHECK_VALUE(lo_v >= 0 && hi_v < bound, op, ": `", name, "` values must lie in [0, ", bound,
                    "), got range [", lo_v, ", ", hi_v, "]");
}

}  // namespace m3net
