// Argument validation of every m3net op, shared by all backends: the CPU and the CUDA kernels call
// the same check, so an op fails with the same message wherever it runs.
//
// Two kinds of checks:
// - shape/dtype/device/size checks read only metadata: always run, on every backend;
// - value checks read index *contents* (every index a kernel reads or writes). On the CPU they
//   always run: here (a pass over the tensor), or fused into the kernel's own loop where a
//   separate pass would cost as much as the kernel (sparse_conv's pair lists; those kernels
//   report through index_out_of_range below). On CUDA a host-side check would cost a
//   device->host sync per op, so by default the CUDA kernels bound-check each index themselves
//   (a device-side assert naming the op: Python gets `RuntimeError: CUDA error: device-side
//   assert triggered`, and no memory outside the tensors is touched); with the environment
//   variable M3NET_CHECK_INDICES=1 the CUDA ops run the host-side checks as well, which raise the
//   CPU's ValueError naming the offending entry (a debug mode: one sync per checked tensor).
//
// Sections follow registration.cpp's op families; a new family adds its own section at the end.
#pragma once

#include <ATen/ATen.h>
#include <c10/util/Exception.h>

#include <cmath>
#include <cstdlib>
#include <limits>
#include <optional>
#include <string>
#include <vector>

#include "m3net/hash.h"

namespace m3net {

constexpr int64_t kBatchMaxSamples = kBatchMax + 1;

// ---- generic -------------------------------------------------------------------------------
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

// The point ops' first two arguments: `points` [N, >=3] floating (x, y, z first) and `batch` [N]
// int64 (the sample of each point), on one device.
inline void check_points_and_batch(const at::Tensor& points, const at::Tensor& batch, const char* op) {
  check_floating(points, op, "points");
  check_dim(points, 2, op, "points");
  TORCH_CHECK_VALUE(points.size(1) >= 3, op, ": `points` must be [N, >=3], got shape ", points.sizes());
  check_dtype(batch, at::kLong, op, "batch");
  check_dim(batch, 1, op, "batch");
  TORCH_CHECK_VALUE(batch.size(0) == points.size(0), op, ": `batch` has ", batch.size(0), " entries but `points` has ",
                    points.size(0), " rows");
  check_same_device(points, batch, op, "points", "batch");
}

// M3NET_CHECK_INDICES=1: CUDA ops validate index values on the host too (see the file comment).
inline bool host_index_checks_requested() {
  static const bool requested = [] {
    const char* v = std::getenv("M3NET_CHECK_INDICES");
    return v != nullptr && v[0] != '\0' && std::string(v) != "0";
  }();
  return requested;
}

// Whether the values of `t` are checked on the host: always on the CPU, in debug mode on CUDA.
inline bool host_value_checks(const at::Tensor& t) { return t.is_cpu() || host_index_checks_requested(); }

// The one message of a bad index, from host checks and from the CPU kernels' fused checks alike.
[[noreturn]] inline void index_out_of_range(const char* op, const char* name, int64_t position, int64_t value,
                                            int64_t lo, int64_t hi) {
  TORCH_CHECK_VALUE(false, op, ": `", name, "`[", position, "] = ", value, " is outside [", lo, ", ", hi,
                    "); the indices do not belong to these tensors");
  __builtin_unreachable();
}

// Every value of the integer tensor `t` lies in [lo, hi) (a host check: syncs on CUDA).
inline void check_values_in_range(const at::Tensor& t, int64_t lo, int64_t hi, const char* op, const char* name) {
  if (t.numel() == 0) return;
  auto [min_t, max_t] = at::aminmax(t);
  if (min_t.item<int64_t>() >= lo && max_t.item<int64_t>() < hi) return;
  const auto flat = t.reshape(-1);
  const int64_t first = at::logical_or(flat < lo, flat >= hi).nonzero()[0][0].item<int64_t>();
  index_out_of_range(op, name, first, flat[first].item<int64_t>(), lo, hi);
}

// Index tensors into a row space [0, bound): int64, 1-D, same device; values range checked.
inline void check_index(const at::Tensor& index, int64_t bound, const char* op, const char* name) {
  check_dtype(index, at::kLong, op, name);
  check_dim(index, 1, op, name);
  if (host_value_checks(index)) check_values_in_range(index, 0, bound, op, name);
}

// CSR pointers of `rows` rows into `entries` listed entries: int64 [rows + 1] (shape only).
inline void check_csr_shape(const at::Tensor& ptr, int64_t rows, const char* op, const char* name) {
  check_dtype(ptr, at::kLong, op, name);
  check_dim(ptr, 1, op, name);
  TORCH_CHECK_VALUE(ptr.size(0) == rows + 1, op, ": `", name, "` must have ", rows + 1, " entries, got ", ptr.size(0));
}

// Row r's entries [ptr[r], ptr[r + 1]) lie inside [0, entries) (the bound every reader needs).
[[noreturn]] inline void csr_row_out_of_range(const char* op, const char* name, int64_t row, int64_t begin,
                                              int64_t end, int64_t entries) {
  TORCH_CHECK_VALUE(false, op, ": `", name, "` gives row ", row, " the entries [", begin, ", ", end,
                    "), which are not inside the ", entries, " listed entries");
  __builtin_unreachable();
}

// Host check of CSR pointer values: every row's range lies inside [0, entries) (syncs on CUDA).
inline void check_csr_values(const at::Tensor& ptr, int64_t entries, const char* op, const char* name) {
  const auto p = ptr.to(at::kCPU).contiguous();
  const int64_t* v = p.data_ptr<int64_t>();
  bool bad = false;
  for (int64_t r = 0; r + 1 < p.size(0); ++r) bad |= !(0 <= v[r] && v[r] <= v[r + 1] && v[r + 1] <= entries);
  if (!bad) return;
  for (int64_t r = 0;; ++r) {
    if (!(0 <= v[r] && v[r] <= v[r + 1] && v[r + 1] <= entries)) csr_row_out_of_range(op, name, r, v[r], v[r + 1], entries);
  }
}

// ---- voxel hashing -------------------------------------------------------------------------

inline void check_voxelize_inputs(const at::Tensor& points, const at::Tensor& batch, const at::Tensor& voxel_size) {
  constexpr const char* op = "m3net.voxelize";
  check_points_and_batch(points, batch, op);
  check_floating(voxel_size, op, "voxel_size");
  TORCH_CHECK_VALUE(voxel_size.dim() == 2 && voxel_size.size(1) == 3, op,
                    ": `voxel_size` must be [B, 3] (one row per sample), got shape ", voxel_size.sizes());
  TORCH_CHECK_VALUE(voxel_size.size(0) >= 1, op, ": `voxel_size` needs at least one row");
  TORCH_CHECK_VALUE(voxel_size.size(0) <= kBatchMaxSamples, op, ": at most ", kBatchMaxSamples,
                    " samples per batch, got ", voxel_size.size(0));
  TORCH_CHECK_VALUE(points.size(0) < (int64_t(1) << 32), op, ": at most 2^32 points");
  // A few floats: they may stay on the host (then reading them costs no device sync).
  TORCH_CHECK_VALUE(voxel_size.is_cpu() || voxel_size.device() == points.device(), op, ": `voxel_size` is on ",
                    voxel_size.device(), " but `points` is on ", points.device(),
                    "; keep it on the CPU or on the points' device");
}

// Every voxel size is a positive finite number. `voxel_size` must be a CPU tensor.
inline void check_voxel_size_values(const at::Tensor& voxel_size) {
  const auto vs = voxel_size.to(at::kDouble).contiguous();
  const double* v = vs.data_ptr<double>();
  for (int64_t r = 0; r < vs.size(0); ++r) {
    for (int d = 0; d < 3; ++d) {
      TORCH_CHECK_VALUE(std::isfinite(v[3 * r + d]) && v[3 * r + d] > 0, "m3net.voxelize: voxel_size row ", r, " is (",
                        v[3 * r], ", ", v[3 * r + 1], ", ", v[3 * r + 2],
                        "); every entry must be a positive finite number");
    }
  }
}

inline void check_coords(const at::Tensor& coords, const char* op, const char* name) {
  check_dtype(coords, at::kInt, op, name);
  check_dim(coords, 2, op, name);
  TORCH_CHECK_VALUE(coords.size(1) == 4, op, ": `", name, "` must be [M, 4] (b, x, y, z), got shape ",
                    coords.sizes());
}

// A hash table from hash_build: matching int64 1-D key/value tensors, power-of-two capacity.
inline void check_hash_table(const at::Tensor& keys, const at::Tensor& values, const char* op) {
  check_dtype(keys, at::kLong, op, "table_keys");
  check_dtype(values, at::kLong, op, "table_values");
  TORCH_CHECK_VALUE(keys.dim() == 1 && keys.sizes() == values.sizes(), op,
                    ": table_keys and table_values must be matching 1-D tensors (from hash_build)");
  const int64_t capacity = keys.size(0);
  TORCH_CHECK_VALUE(capacity > 0 && (capacity & (capacity - 1)) == 0, op,
                    ": table capacity must be a power of two (build the table with hash_build), got ", capacity);
  check_same_device(keys, values, op, "table_keys", "table_values");
}

inline void check_hash_query_inputs(const at::Tensor& keys, const at::Tensor& values, const at::Tensor& coords) {
  constexpr const char* op = "m3net.hash_query";
  check_hash_table(keys, values, op);
  check_coords(coords, op, "coords");
  check_same_device(keys, coords, op, "table_keys", "coords");
}

// `order`/`offsets`: a grouping of the rows by segment (rows of segment s are
// order[offsets[s] : offsets[s + 1]]), as voxelize returns it for its points.
inline void check_grouping(const at::Tensor& index, int64_t num_segments, const at::Tensor& order,
                           const at::Tensor& offsets, const char* op) {
  check_dtype(order, at::kLong, op, "order");
  check_dim(order, 1, op, "order");
  check_same_device(index, order, op, "index", "order");
  check_same_device(index, offsets, op, "index", "offsets");
  TORCH_CHECK_VALUE(order.size(0) == index.size(0), op, ": `order` has ", order.size(0), " entries but `index` has ",
                    index.size(0));
  check_csr_shape(offsets, num_segments, op, "offsets");
  if (!host_value_checks(order)) return;  // CUDA: the reduction kernel asserts the same
  check_csr_values(offsets, index.size(0), op, "offsets");
  TORCH_CHECK_VALUE(offsets[num_segments].item<int64_t>() == index.size(0), op, ": `offsets` lists ",
                    offsets[num_segments].item<int64_t>(), " rows but there are ", index.size(0));
  check_values_in_range(order, 0, index.size(0), op, "order");
  if (order.numel() == 0) return;
  // The grouping must describe `index` (the backward pass uses `index`): index[order[k]] is the
  // segment whose range holds k, and every row is listed (a permutation, given the counts).
  const auto seg = at::repeat_interleave(at::arange(num_segments, offsets.options()), offsets.diff(), /*dim=*/0,
                                         /*output_size=*/index.size(0));
  const auto mismatch = index.index_select(0, order) != seg.to(index.device());
  if (mismatch.any().item<bool>()) {
    const int64_t k = mismatch.nonzero()[0][0].item<int64_t>();
    TORCH_CHECK_VALUE(false, op, ": the grouping does not describe `index`: order[", k, "] = ", order[k].item<int64_t>(),
                      " lies in segment ", seg[k].item<int64_t>(), "'s range but index[",
                      order[k].item<int64_t>(), "] = ", index[order[k]].item<int64_t>());
  }
  TORCH_CHECK_VALUE(at::bincount(order, {}, index.size(0)).eq(1).all().item<bool>(), op,
                    ": `order` lists some row more than once (it must be a permutation of the rows)");
}

// Returns whether the rows come grouped by segment (`order` and `offsets` given).
inline bool check_segment_reduce_inputs(const at::Tensor& src, const at::Tensor& index, int64_t num_segments,
                                        const std::optional<at::Tensor>& order,
                                        const std::optional<at::Tensor>& offsets) {
  constexpr const char* op = "m3net.segment_reduce";
  TORCH_CHECK_VALUE(at::isFloatingType(src.scalar_type()), op, ": `src` must be a floating tensor, got ",
                    c10::toString(src.scalar_type()));
  check_dim(src, 2, op, "src");
  TORCH_CHECK_VALUE(num_segments >= 0, op, ": `num_segments` must be >= 0, got ", num_segments);
  check_same_device(src, index, op, "src", "index");
  check_index(index, num_segments, op, "index");
  TORCH_CHECK_VALUE(index.size(0) == src.size(0), op, ": `index` has ", index.size(0), " entries but `src` has ",
                    src.size(0), " rows");
  TORCH_CHECK_VALUE(order.has_value() == offsets.has_value(), op, ": give both `order` and `offsets` or neither");
  if (order.has_value()) check_grouping(index, num_segments, *order, *offsets, op);
  return order.has_value();
}

inline void check_gather_rows_inputs(const at::Tensor& src, const at::Tensor& index) {
  constexpr const char* op = "m3net.gather_rows";
  check_dim(src, 2, op, "src");
  check_same_device(src, index, op, "src", "index");
  check_index(index, src.size(0), op, "index");
}

inline void check_segment_max_backward_inputs(const at::Tensor& grad_out, const at::Tensor& argmax, int64_t num_rows) {
  constexpr const char* op = "m3net._segment_max_backward";
  TORCH_CHECK_VALUE(at::isFloatingType(grad_out.scalar_type()), op, ": `grad_out` must be a floating tensor, got ",
                    c10::toString(grad_out.scalar_type()));
  check_dim(grad_out, 2, op, "grad_out");
  check_dtype(argmax, at::kLong, op, "argmax");
  TORCH_CHECK_VALUE(argmax.sizes() == grad_out.sizes(), op, ": `argmax` has shape ", argmax.sizes(),
                    " but `grad_out` has shape ", grad_out.sizes());
  check_same_device(grad_out, argmax, op, "grad_out", "argmax");
  TORCH_CHECK_VALUE(num_rows >= 0, op, ": `num_rows` must be >= 0, got ", num_rows);
  if (host_value_checks(argmax)) check_values_in_range(argmax, -1, num_rows, op, "argmax");  // -1: empty segment
}

// ---- sparse convolution --------------------------------------------------------------------

constexpr int64_t kMaxKernelSize = 7;  // kernel volume <= 343 offsets
constexpr int64_t kMaxRows = (int64_t(1) << 31) - 1;  // rows are int32 in the pair lists

inline void check_kernel_map_neighbors_inputs(const at::Tensor& keys, const at::Tensor& values,
                                              const at::Tensor& out_coords, int64_t kernel_size, int64_t dilation) {
  constexpr const char* op = "m3net.kernel_map_neighbors";
  check_hash_table(keys, values, op);
  check_coords(out_coords, op, "out_coords");
  check_same_device(keys, out_coords, op, "table_keys", "out_coords");
  TORCH_CHECK_VALUE(kernel_size >= 1 && kernel_size <= kMaxKernelSize && kernel_size % 2 == 1, op,
                    ": `kernel_size` must be odd and in [1, ", kMaxKernelSize, "], got ", kernel_size);
  TORCH_CHECK_VALUE(dilation >= 1 && dilation <= 1024, op, ": `dilation` must be in [1, 1024], got ", dilation);
  TORCH_CHECK_VALUE(keys.size(0) / 2 <= kMaxRows, op, ": tables of more than 2^31 rows are not supported");
  // The neighbour table is int32: a stored row beyond it would be truncated, not found.
  if (values.numel() == 0 || !host_value_checks(values)) return;
  const auto bad = values.lt(-1).logical_or_(values.gt(kMaxRows));
  if (!bad.any().item<bool>()) return;
  const int64_t i = bad.nonzero().select(1, 0)[0].item<int64_t>();
  index_out_of_range(op, "table_values", i, values[i].item<int64_t>(), -1, kMaxRows + 1);
}

// The slot/group layout of a kernel map's pair lists (see sparse_conv.h).
struct SlotLayout {
  std::vector<int64_t> group_slots;  // slots per group
  std::vector<int64_t> group_rows;   // rows per slot of the group
  int64_t num_slots = 0;
  int64_t num_rows = 0;  // Q
};

// Parses and validates the group description (sizes bounded so no sum can overflow).
inline SlotLayout check_slot_layout(at::IntArrayRef group_slots, at::IntArrayRef group_rows, const char* op) {
  TORCH_CHECK_VALUE(group_slots.size() == group_rows.size(), op, ": `group_slots` has ", group_slots.size(),
                    " entries but `group_rows` has ", group_rows.size());
  SlotLayout layout;
  layout.group_slots.assign(group_slots.begin(), group_slots.end());
  layout.group_rows.assign(group_rows.begin(), group_rows.end());
  for (size_t g = 0; g < group_slots.size(); ++g) {
    TORCH_CHECK_VALUE(group_slots[g] >= 1 && group_slots[g] <= kMaxRows && group_rows[g] >= 0 &&
                          group_rows[g] <= kMaxRows, op, ": group ", g, " has ", group_slots[g], " slots of ",
                      group_rows[g], " rows; need 1..2^31-1 slots and 0..2^31-1 rows");
    layout.num_slots += group_slots[g];
    layout.num_rows += group_slots[g] * group_rows[g];  // < 2^62 + 2^62: no overflow before the check
    TORCH_CHECK_VALUE(layout.num_rows <= kMaxRows && layout.num_slots <= kMaxRows, op,
                      ": the groups describe more than 2^31 - 1 pair rows");
  }
  return layout;
}

// The pair lists of one kernel map, as the ops receive them.
struct PairLists {
  at::Tensor in_idx, out_idx;    // int32 [Q]: input / output row of each pair row, -1 = padding
  at::Tensor in_ptr, in_pos;     // CSR by input row: int64 [num_in + 1], int32 [P] pair rows
  at::Tensor out_ptr, out_pos;   // CSR by output row: int64 [num_out + 1], int32 [P]
  at::Tensor slot_kernel;        // int64 [S]
};

// Everything sparse_conv and its backward read: shapes, dtypes, devices; the pair-list values are
// checked by the CPU kernels as they read them (a separate pass would cost as much as the
// kernel), here only in CUDA debug mode.
// The two operands of every sparse convolution: feats [N, Cin] floating, weight [K, Cin, Cout] of
// the same dtype, on one device.
inline void check_conv_operands(const at::Tensor& feats, const at::Tensor& weight, const char* op) {
  const auto dt = feats.scalar_type();
  TORCH_CHECK_VALUE(dt == at::kFloat || dt == at::kDouble || dt == at::kHalf || dt == at::kBFloat16, op,
                    ": `feats` must be float32/float64/float16/bfloat16, got ", c10::toString(dt));
  check_dim(feats, 2, op, "feats");
  check_dim(weight, 3, op, "weight");
  TORCH_CHECK_VALUE(weight.scalar_type() == dt, op, ": `weight` is ", c10::toString(weight.scalar_type()),
                    " but `feats` is ", c10::toString(dt), "; cast them to one dtype");
  TORCH_CHECK_VALUE(weight.size(1) == feats.size(1), op, ": `weight` is [K, Cin, Cout] = ", weight.sizes(),
                    " but `feats` has ", feats.size(1), " channels");
  check_same_device(feats, weight, op, "feats", "weight");
}

inline void check_sparse_conv_inputs(const at::Tensor& feats, const at::Tensor& weight, const PairLists& pairs,
                                     const SlotLayout& layout, int64_t num_out, int64_t identity_offset,
                                     const char* op) {
  check_conv_operands(feats, weight, op);
  const struct { const at::Tensor* t; at::ScalarType dtype; const char* name; } index_args[] = {
      {&pairs.in_idx, at::kInt, "in_idx"},    {&pairs.out_idx, at::kInt, "out_idx"},
      {&pairs.in_ptr, at::kLong, "in_ptr"},   {&pairs.in_pos, at::kInt, "in_pos"},
      {&pairs.out_ptr, at::kLong, "out_ptr"}, {&pairs.out_pos, at::kInt, "out_pos"},
      {&pairs.slot_kernel, at::kLong, "slot_kernel"}};
  for (const auto& arg : index_args) {
    check_dtype(*arg.t, arg.dtype, op, arg.name);
    check_dim(*arg.t, 1, op, arg.name);
    check_same_device(feats, *arg.t, op, "feats", arg.name);
  }
  const int64_t num_in = feats.size(0);
  TORCH_CHECK_VALUE(pairs.in_idx.size(0) == layout.num_rows && pairs.out_idx.size(0) == layout.num_rows, op,
                    ": the groups describe ", layout.num_rows, " pair rows but in_idx has ", pairs.in_idx.size(0),
                    " and out_idx ", pairs.out_idx.size(0));
  TORCH_CHECK_VALUE(pairs.slot_kernel.size(0) == layout.num_slots, op, ": the groups describe ", layout.num_slots,
                    " slots but slot_kernel has ", pairs.slot_kernel.size(0), " entries");
  TORCH_CHECK_VALUE(num_out >= 0, op, ": `num_out` must be >= 0, got ", num_out);
  TORCH_CHECK_VALUE(num_in <= kMaxRows && num_out <= kMaxRows, op, ": at most 2^31 - 1 rows per tensor");
  TORCH_CHECK_VALUE(identity_offset >= -1 && identity_offset < weight.size(0), op,
                    ": `identity_offset` must be -1 or a weight index in [0, ", weight.size(0), "), got ",
                    identity_offset);
  TORCH_CHECK_VALUE(identity_offset < 0 || num_out == num_in, op,
                    ": an identity offset maps rows to themselves, so num_out (", num_out,
                    ") must equal the number of input rows (", num_in, ")");
  TORCH_CHECK_VALUE(pairs.in_pos.size(0) == pairs.out_pos.size(0) && pairs.in_pos.size(0) <= layout.num_rows, op,
                    ": in_pos and out_pos must list the same pairs (got ", pairs.in_pos.size(0), " and ",
                    pairs.out_pos.size(0), " entries for ", layout.num_rows, " pair rows)");
  check_csr_shape(pairs.in_ptr, num_in, op, "in_ptr");
  check_csr_shape(pairs.out_ptr, num_out, op, "out_ptr");
  if (host_value_checks(pairs.slot_kernel)) check_values_in_range(pairs.slot_kernel, 0, weight.size(0), op, "slot_kernel");
  if (!feats.is_cpu() && host_index_checks_requested()) {
    const int64_t listed = pairs.in_pos.size(0);
    check_csr_values(pairs.in_ptr, listed, op, "in_ptr");
    check_csr_values(pairs.out_ptr, listed, op, "out_ptr");
    check_values_in_range(pairs.in_idx, -1, num_in, op, "in_idx");
    check_values_in_range(pairs.out_idx, -1, num_out, op, "out_idx");
    check_values_in_range(pairs.in_pos, 0, layout.num_rows, op, "in_pos");
    check_values_in_range(pairs.out_pos, 0, layout.num_rows, op, "out_pos");
  }
}

// The output gradient of _sparse_conv_backward, after check_sparse_conv_inputs: [num_out, Cout]
// for weight [K, Cin, Cout].
inline void check_sparse_conv_grad_out(const at::Tensor& grad_out, const at::Tensor& weight, const char* op) {
  TORCH_CHECK_VALUE(grad_out.size(1) == weight.size(2), op, ": `grad_out` must be [num_out, Cout=", weight.size(2),
                    "], got ", grad_out.sizes());
}

// The neighbour table of submanifold_conv is its own transpose up to the offset order
// (nbr[o, k] == i  <=>  nbr[i, K-1-k] == o), which the backward relies on; a table built from other
// voxels, or with an asymmetric kernel, is refused naming one entry that breaks it. Values first
// checked to lie in [-1, N).
inline void check_neighbor_table_symmetric(const at::Tensor& nbr, const char* op) {
  const int64_t volume = nbr.size(1);
  if (nbr.numel() == 0) return;
  const auto flat = nbr.reshape(-1).to(at::kLong);
  const auto position = at::arange(flat.size(0), flat.options());
  const auto row = position.div(volume, "floor");
  const auto mirrored = (volume - 1) - position.remainder(volume);
  const auto back = flat.index_select(0, flat.clamp_min(0) * volume + mirrored);
  const auto bad = flat.ge(0).logical_and_(back.ne(row));
  if (!bad.any().item<bool>()) return;
  const int64_t first = bad.nonzero()[0][0].item<int64_t>();
  const int64_t o = first / volume, k = first % volume, i = flat[first].item<int64_t>();
  TORCH_CHECK_VALUE(false, op, ": `nbr` is not the neighbour table of a symmetric kernel over one voxel set: nbr[", o,
                    ", ", k, "] = ", i, " but nbr[", i, ", ", volume - 1 - k, "] = ", back[first].item<int64_t>(),
                    " (expected ", o, "); build it with kernel_map_neighbors from the input's own coordinates");
}

// submanifold_conv and its backward: feats [N, Cin], weight [K, Cin, Cout] of feats' dtype, nbr
// int32 [N, K] on the same device; nbr's values (in [-1, N), symmetric) on the host where
// host_value_checks says so, else by the CUDA kernels as they read them.
inline void check_submanifold_conv_inputs(const at::Tensor& feats, const at::Tensor& weight, const at::Tensor& nbr,
                                          const char* op) {
  check_conv_operands(feats, weight, op);
  check_dtype(nbr, at::kInt, op, "nbr");
  check_dim(nbr, 2, op, "nbr");
  check_same_device(feats, nbr, op, "feats", "nbr");
  TORCH_CHECK_VALUE(nbr.size(0) == feats.size(0) && nbr.size(1) == weight.size(0), op,
                    ": `nbr` must be [N, K] = [", feats.size(0), ", ", weight.size(0), "] for feats ", feats.sizes(),
                    " and weight ", weight.sizes(), ", got ", nbr.sizes());
  TORCH_CHECK_VALUE(feats.size(0) <= kMaxRows, op, ": at most 2^31 - 1 rows per tensor");
  if (host_value_checks(nbr)) {
    check_values_in_range(nbr, -1, feats.size(0), op, "nbr");
    check_neighbor_table_symmetric(nbr, op);
  }
}

// ---- point-to-pixel projection -------------------------------------------------------------

inline void check_image_hw(const at::Tensor& image_hw, int64_t num_cameras, const char* op) {
  check_dtype(image_hw, at::kLong, op, "image_hw");
  TORCH_CHECK_VALUE(image_hw.dim() == 2 && image_hw.size(1) == 2, op,
                    ": `image_hw` must be [K, 2] (height, width per camera), got shape ", image_hw.sizes());
  TORCH_CHECK_VALUE(image_hw.size(0) == num_cameras, op, ": `image_hw` has ", image_hw.size(0),
                    " rows but there are ", num_cameras, " cameras");
  // On CUDA outside debug mode the kernels treat a non-positive size as "no pixel inside".
  if (host_value_checks(image_hw) && image_hw.numel() > 0) {
    const int64_t smallest = image_hw.min().item<int64_t>();
    TORCH_CHECK_VALUE(smallest > 0, op, ": image sizes must be positive, got ", smallest);
  }
}

inline void check_project_points_inputs(const at::Tensor& points, const at::Tensor& lidar2img,
                                        const at::Tensor& image_hw, double min_depth) {
  constexpr const char* op = "m3net.project_points";
  check_floating(points, op, "points");
  check_dim(points, 2, op, "points");
  TORCH_CHECK_VALUE(points.size(1) >= 3, op, ": `points` must be [N, >=3], got shape ", points.sizes());
  check_floating(lidar2img, op, "lidar2img");
  TORCH_CHECK_VALUE(lidar2img.dim() == 3 && (lidar2img.size(1) == 3 || lidar2img.size(1) == 4) &&
                        lidar2img.size(2) == 4,
                    op, ": `lidar2img` must be [K, 3, 4] or [K, 4, 4], got shape ", lidar2img.sizes());
  check_same_device(points, lidar2img, op, "points", "lidar2img");
  check_same_device(points, image_hw, op, "points", "image_hw");
  check_image_hw(image_hw, lidar2img.size(0), op);
  TORCH_CHECK_VALUE(std::isfinite(min_depth), op, ": `min_depth` must be finite, got ", min_depth);
}

// Pixel coordinates are finite (a NaN pixel has no bilinear taps). Skipped on CUDA outside
// debug mode, where the sampling kernels assert instead.
inline void check_pixels_finite(const at::Tensor& uv, const char* op) {
  if (uv.numel() == 0 || !host_value_checks(uv)) return;
  const auto finite = at::isfinite(uv).all(1);
  if (finite.all().item<bool>()) return;
  const int64_t j = at::logical_not(finite).nonzero()[0][0].item<int64_t>();
  TORCH_CHECK_VALUE(false, op, ": pair ", j, " has a non-finite pixel coordinate (", uv[j][0].item<double>(), ", ",
                    uv[j][1].item<double>(), "); drop such pairs before sampling");
}

inline void check_sample_inputs(const at::Tensor& camera_index, const at::Tensor& uv, const at::Tensor& image_hw,
                                int64_t num_cameras, const char* op) {
  check_floating(uv, op, "uv");
  TORCH_CHECK_VALUE(uv.dim() == 2 && uv.size(1) == 2, op, ": `uv` must be [P, 2], got shape ", uv.sizes());
  check_same_device(uv, camera_index, op, "uv", "camera_index");
  check_same_device(uv, image_hw, op, "uv", "image_hw");
  check_index(camera_index, num_cameras, op, "camera_index");
  TORCH_CHECK_VALUE(camera_index.size(0) == uv.size(0), op, ": `camera_index` has ", camera_index.size(0),
                    " entries but `uv` has ", uv.size(0), " rows");
  check_image_hw(image_hw, num_cameras, op);
  check_pixels_finite(uv, op);
}

inline void check_sample_image_features_inputs(const at::Tensor& features, const at::Tensor& camera_index,
                                               const at::Tensor& uv, const at::Tensor& image_hw) {
  constexpr const char* op = "m3net.sample_image_features";
  check_floating(features, op, "features");
  check_dim(features, 4, op, "features");
  TORCH_CHECK_VALUE(features.size(2) > 0 && features.size(3) > 0, op, ": feature maps must be non-empty, got shape ",
                    features.sizes());
  check_same_device(features, uv, op, "features", "uv");
  TORCH_CHECK_VALUE(features.scalar_type() == uv.scalar_type(), op, ": `features` is ",
                    c10::toString(features.scalar_type()), " but `uv` is ", c10::toString(uv.scalar_type()),
                    "; use one dtype");
  check_sample_inputs(camera_index, uv, image_hw, features.size(0), op);
}

inline void check_sample_backward_inputs(const at::Tensor& grad_out, const at::Tensor& camera_index,
                                         const at::Tensor& uv, const at::Tensor& image_hw,
                                         at::IntArrayRef feature_shape) {
  constexpr const char* op = "m3net._sample_image_features_backward";
  TORCH_CHECK_VALUE(feature_shape.size() == 4 && feature_shape[0] >= 0 && feature_shape[1] >= 0 &&
                        feature_shape[2] > 0 && feature_shape[3] > 0,
                    op, ": `feature_shape` must be [K, C, h, w] with h, w > 0, got ", feature_shape);
  check_floating(grad_out, op, "grad_out");
  TORCH_CHECK_VALUE(grad_out.dim() == 2 && grad_out.size(0) == uv.size(0) && grad_out.size(1) == feature_shape[1],
                    op, ": `grad_out` must be [P, C], got shape ", grad_out.sizes());
  check_same_device(grad_out, uv, op, "grad_out", "uv");
  check_sample_inputs(camera_index, uv, image_hw, feature_shape[0], op);
}

// ---- mean-shift clustering -----------------------------------------------------------------

constexpr int kMeanShiftMaxDims = 8;
// |p| / h must stay below this so that bins, cells and cell +- 1 are exact int64 (and float32
// bins exact integers).
constexpr double kMeanShiftMaxScaledCoord = 1099511627776.0;  // 2^40
// |p| bound so that squared distances and window sums stay far from float64 overflow.
constexpr double kMeanShiftMaxCoord = 1e150;

// Values too, on every backend: the op synchronises for its output sizes anyway, and a bad sample
// index would otherwise reach ATen's gathers as a device-side assert.
inline void check_mean_shift_inputs(const at::Tensor& points, const at::Tensor& batch, const at::Tensor& bandwidth,
                                    int64_t min_bin_freq, int64_t max_iter) {
  constexpr const char* op = "m3net.mean_shift";
  check_floating(points, op, "points");
  check_dim(points, 2, op, "points");
  TORCH_CHECK_VALUE(points.size(1) >= 1 && points.size(1) <= kMeanShiftMaxDims, op,
                    ": `points` must be [N, D] with 1 <= D <= ", kMeanShiftMaxDims, ", got shape ", points.sizes());
  check_dtype(batch, at::kLong, op, "batch");
  TORCH_CHECK_VALUE(batch.dim() == 1 && batch.size(0) == points.size(0), op, ": `batch` must be [N] with N = ",
                    points.size(0), " (one sample index per point), got shape ", batch.sizes());
  check_floating(bandwidth, op, "bandwidth");
  check_dim(bandwidth, 1, op, "bandwidth");
  TORCH_CHECK_VALUE(bandwidth.size(0) >= 1 && bandwidth.size(0) <= kBatchMaxSamples, op,
                    ": `bandwidth` must hold one value per sample (1 to ", kBatchMaxSamples, " samples), got shape ",
                    bandwidth.sizes());
  check_same_device(points, batch, op, "points", "batch");
  check_same_device(points, bandwidth, op, "points", "bandwidth");
  check_values_in_range(batch, 0, bandwidth.size(0), op, "batch");
  TORCH_CHECK_VALUE(min_bin_freq >= 1, op, ": `min_bin_freq` must be >= 1, got ", min_bin_freq);
  TORCH_CHECK_VALUE(max_iter >= 0, op, ": `max_iter` must be >= 0, got ", max_iter);
  const auto bw = bandwidth.to(at::kDouble);
  const bool bw_ok = at::logical_and(at::isfinite(bw), bw > 0).all().item<bool>();
  TORCH_CHECK_VALUE(bw_ok, op, ": every bandwidth must be finite and > 0, got ", bw.cpu());
  if (points.size(0) == 0) return;
  const auto finite_rows = at::isfinite(points).all(1);
  if (!finite_rows.all().item<bool>()) {
    const auto bad = at::logical_not(finite_rows);
    TORCH_CHECK_VALUE(false, op, ": `points` has ", bad.sum().item<int64_t>(),
                      " rows with NaN or inf (first at row ", bad.nonzero()[0][0].item<int64_t>(), ")");
  }
  const auto magnitude = points.to(at::kDouble).abs().amax(1);
  const double largest = magnitude.max().item<double>();
  TORCH_CHECK_VALUE(largest <= kMeanShiftMaxCoord, op, ": a coordinate has magnitude ", largest, "; at most ",
                    kMeanShiftMaxCoord, " is supported (sums of squares must not overflow)");
  const double scaled = (magnitude / bw.index_select(0, batch)).max().item<double>();
  TORCH_CHECK_VALUE(scaled <= kMeanShiftMaxScaledCoord, op, ": a coordinate is ", scaled,
                    " bandwidths from the origin; at most 2^40 are supported (centre the points first)");
}

// ---- neighbours ----------------------------------------------------------------------------

constexpr int64_t kKnnMaxK = 64;

// Values too (the first offending point is named): one device synchronisation on CUDA.
inline void check_knn_query_inputs(const at::Tensor& points, const at::Tensor& batch, int64_t k) {
  constexpr const char* op = "m3net.knn_query";
  check_points_and_batch(points, batch, op);
  TORCH_CHECK_VALUE(k >= 1 && k <= kKnnMaxK, op, ": `k` must be in [1, ", kKnnMaxK, "], got ", k);
  TORCH_CHECK_VALUE(points.size(0) < (int64_t(1) << 40), op, ": too many points (", points.size(0), ")");
  if (points.size(0) == 0) return;
  const auto bad_batch = batch.lt(0).logical_or_(batch.gt(kBatchMax));
  if (bad_batch.any().item<bool>()) {
    const int64_t i = bad_batch.nonzero().select(1, 0)[0].item<int64_t>();
    TORCH_CHECK_VALUE(false, op, ": point ", i, " has batch index ", batch[i].item<int64_t>(),
                      "; batch indices must lie in [0, ", kBatchMax, "]");
  }
  const auto coords = points.narrow(1, 0, 3);
  const auto non_finite = coords.isfinite().all(1).logical_not_();
  if (non_finite.any().item<bool>()) {
    const int64_t i = non_finite.nonzero().select(1, 0)[0].item<int64_t>();
    const auto row = coords[i].to(at::kCPU, at::kDouble);
    TORCH_CHECK_VALUE(false, op, ": point ", i, " has a non-finite coordinate (", row[0].item<double>(), ", ",
                      row[1].item<double>(), ", ", row[2].item<double>(), ")");
  }
}

// out[n, s] = src[index[n, s]] (zeros where index[n, s] == -1). Values too: one device
// synchronisation on CUDA, where the kernel also asserts each index.
inline void check_gather_neighbors_inputs(const at::Tensor& src, const at::Tensor& index) {
  constexpr const char* op = "m3net.gather_neighbors";
  const auto dt = src.scalar_type();
  TORCH_CHECK_VALUE(dt == at::kFloat || dt == at::kDouble || dt == at::kHalf || dt == at::kBFloat16, op,
                    ": `src` must be float32/float64/float16/bfloat16, got ", c10::toString(dt));
  check_dim(src, 2, op, "src");
  check_dtype(index, at::kLong, op, "index");
  check_dim(index, 2, op, "index");
  check_same_device(src, index, op, "src", "index");
  if (index.numel() == 0) return;
  auto [lo, hi] = at::aminmax(index);
  const int64_t lo_v = lo.item<int64_t>(), hi_v = hi.item<int64_t>();
  TORCH_CHECK_VALUE(lo_v >= -1 && hi_v < src.size(0), op, ": `index` values must lie in [-1, ", src.size(0),
                    ") (-1 = no neighbour), got range [", lo_v, ", ", hi_v, "]");
}

// ---- serialization -------------------------------------------------------------------------

constexpr int64_t kSerializeMaxDepth = 16;
constexpr int64_t kPatchMaxSize = int64_t(1) << 20;

// Largest batch index whose code b << (3 * depth) | curve still fits the non-negative int64 range.
inline int64_t serialize_max_batch(int64_t depth) {
  const int64_t bits = 63 - 3 * depth;
  return bits >= 15 ? kBatchMax : (int64_t(1) << bits) - 1;
}

// Whether one (b, x, y, z) row lies inside the encodable range for `depth`.
M3NET_HD bool serialize_row_in_range(const int32_t* row, int64_t depth, int64_t max_batch) {
  const int64_t side = int64_t(1) << depth;
  return row[0] >= 0 && row[0] <= max_batch && row[1] >= 0 && row[1] < side && row[2] >= 0 && row[2] < side &&
         row[3] >= 0 && row[3] < side;
}

// Shape/dtype checks, then (on the CPU, or on CUDA with M3NET_CHECK_INDICES=1) the first row
// outside the encodable range, named with its values.
inline void check_serialize_inputs(const at::Tensor& coords, int64_t depth) {
  constexpr const char* op = "m3net.serialize";
  check_coords(coords, op, "coords");
  TORCH_CHECK_VALUE(depth >= 1 && depth <= kSerializeMaxDepth, op, ": `depth` must be in [1, ", kSerializeMaxDepth,
                    "], got ", depth);
  if (coords.size(0) == 0 || !host_value_checks(coords)) return;
  const int64_t side = int64_t(1) << depth, max_batch = serialize_max_batch(depth);
  const auto b = coords.select(1, 0), xyz = coords.narrow(1, 1, 3);
  const auto bad = b.lt(0).logical_or_(b.gt(max_batch)).logical_or_(xyz.lt(0).any(1)).logical_or_(xyz.ge(side).any(1));
  if (!bad.any().item<bool>()) return;
  const int64_t i = bad.nonzero().select(1, 0)[0].item<int64_t>();
  const auto row = coords[i].to(at::kCPU);
  const int32_t* r = row.const_data_ptr<int32_t>();
  TORCH_CHECK_VALUE(false, op, ": coords row ", i, " = (", r[0], ", ", r[1], ", ", r[2], ", ", r[3],
                    ") is outside the encodable range: batch in [0, ", max_batch, "] and x, y, z in [0, ", side,
                    ") for depth ", depth, " (shift each sample to its minimum corner first)");
}

// offsets: int64 [B + 1] with offsets[0] == 0 and non-decreasing entries, read on the host (the
// caller needs the padded size there anyway); returns that host copy.
inline at::Tensor check_patch_partition_inputs(const at::Tensor& offsets, int64_t patch_size) {
  constexpr const char* op = "m3net.patch_partition";
  check_dtype(offsets, at::kLong, op, "offsets");
  check_dim(offsets, 1, op, "offsets");
  TORCH_CHECK_VALUE(offsets.size(0) >= 1, op, ": `offsets` must have B + 1 >= 1 entries, got none");
  TORCH_CHECK_VALUE(patch_size >= 1 && patch_size <= kPatchMaxSize, op, ": `patch_size` must be in [1, ",
                    kPatchMaxSize, "], got ", patch_size);
  const auto host = offsets.to(at::kCPU).contiguous();
  const int64_t* v = host.const_data_ptr<int64_t>();
  TORCH_CHECK_VALUE(v[0] == 0, op, ": `offsets`[0] must be 0, got ", v[0]);
  for (int64_t r = 0; r + 1 < host.size(0); ++r) {
    TORCH_CHECK_VALUE(v[r] <= v[r + 1], op, ": `offsets` must be non-decreasing, but offsets[", r, "] = ", v[r],
                      " > offsets[", r + 1, "] = ", v[r + 1]);
  }
  return host;
}

}  // namespace m3net
