// Segment (CSR) layout of an index vector, built with device-agnostic ATen calls so the CPU and
// CUDA reductions share it. Rows of segment s are order[offsets[s] : offsets[s+1]], in their
// original relative order (stable sort) -- which makes every reduction deterministic.
#pragma once

#include <ATen/ATen.h>

namespace m3net {

struct SegmentLayout {
  at::Tensor order;    // int64 [N]: row ids grouped by segment
  at::Tensor offsets;  // int64 [S + 1]
};

inline SegmentLayout build_segment_layout(const at::Tensor& index, int64_t num_segments) {
  SegmentLayout layout;
  auto counts = at::bincount(index, /*weights=*/{}, /*minlength=*/num_segments);
  layout.offsets = at::zeros({num_segments + 1}, index.options());
  if (num_segments > 0) layout.offsets.narrow(0, 1, num_segments).copy_(counts.cumsum(0));
  layout.order = std::get<1>(at::sort(index, /*stable=*/true, /*dim=*/0, /*descending=*/false));
  return layout;
}

enum class Reduce { Sum, Mean, Max };

inline Reduce parse_reduce(const std::string& reduce) {
  if (reduce == "sum") return Reduce::Sum;
  if (reduce == "mean") return Reduce::Mean;
  if (reduce == "max") return Reduce::Max;
  TORCH_CHECK_VALUE(false, "m3net.segment_reduce: `reduce` must be 'sum', 'mean' or 'max', got '",
                    reduce, "'");
}

inline void check_segment_reduce_inputs(const at::Tensor& src, const at::Tensor& index,
                                        int64_t num_segments) {
  constexpr const char* op = "m3net.segment_reduce";
  TORCH_CHECK_VALUE(at::isFloatingType(src.scalar_type()), op,
                    ": `src` must be a floating tensor, got ", c10::toString(src.scalar_type()));
  check_dim(src, 2, op, "src");
  TORCH_CHECK_VALUE(num_segments >= 0, op, ": `num_segments` must be >= 0, got ", num_segments);
  check_same_device(src, index, op, "src", "index");
  check_index(index, num_segments, op, "index");
  TORCH_CHECK_VALUE(index.size(0) == src.size(0), op, ": `index` has ", index.size(0),
                    " entries but `src` has ", src.size(0), " rows");
}

inline void check_gather_rows_inputs(const at::Tensor& src, const at::Tensor& index) {
  constexpr const char* op = "m3net.gather_rows";
  check_dim(src, 2, op, "src");
  check_same_device(src, index, op, "src", "index");
  check_index(index, src.size(0), op, "index");
}

inline void check_coords(const at::Tensor& coords, const char* op, const char* name) {
  check_dtype(coords, at::kInt, op, name);
  check_dim(coords, 2, op, name);
  TORCH_CHECK_VALUE(coords.size(1) == 4, op, ": `", name, "` must be [M, 4] (b, x, y, z), got shape ",
                    coords.sizes());
}

inline void check_hash_query_inputs(const at::Tensor& keys, const at::Tensor& values, const at::Tensor& coords) {
  constexpr const char* op = "m3net.hash_query";
  check_dtype(keys, at::kLong, op, "table_keys");
  check_dtype(values, at::kLong, op, "table_values");
  TORCH_CHECK_VALUE(keys.dim() == 1 && keys.sizes() == values.sizes(), op,
                    ": table_keys and table_values must be matching 1-D tensors");
  const int64_t capacity = keys.size(0);
  TORCH_CHECK_VALUE(capacity > 0 && (capacity & (capacity - 1)) == 0, op,
                    ": table capacity must be a power of two (build it with hash_build)");
  check_coords(coords, op, "coords");
  check_same_device(keys, coords, op, "table_keys", "coords");
}

}  // namespace m3net
