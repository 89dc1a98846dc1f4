// Sparse convolution, shared between the CPU and CUDA backends.
//
// A kernel map lists, for every kernel offset k, the pairs (input row -> output row) that offset
// connects. The pairs are laid out in *slots*: slot s holds the pairs of one offset (weight index
// slot_kernel[s]) padded with -1 rows to the row count of its *group*; the slots of group g all
// have group_rows[g] rows, so one batched GEMM (at::bmm) computes a whole group:
//
//   rows [0, Q) = group 0: slot 0 | slot 1 | ... | group 1: slot | slot | ...
//
// Convolution = gather(feats by in_idx) -> per-group bmm with the slots' weights -> reduce the
// product rows into their output rows. Only the gather and the reduction are backend kernels
// (RowKernels); the GEMMs go through ATen (cuBLAS tensor cores on CUDA, BLAS on CPU).
//
// The reduction is output-stationary by default: a CSR list per output row (out_ptr/out_pos,
// product rows in a fixed order) is summed in registers (fp32 for half types) together with the
// identity term and written once -- deterministic, no atomics, no wide temporary. The CUDA
// backend can instead scatter all product rows with float atomics (deterministic=false).
//
// An optional identity offset (the centre of a submanifold kernel, which maps every row to
// itself) is not stored as pairs: it is one plain GEMM out = feats @ weight[identity_offset].
#pragma once

#include <ATen/ATen.h>
#include <c10/util/Exception.h>

#include <array>
#include <cstdint>
#include <tuple>
#include <vector>

#include "m3net/checks.h"
#include "m3net/hash.h"

namespace m3net {

constexpr int64_t kMaxKernelSize = 7;  // kernel volume <= 343 offsets

// The backend primitives of the gather -> GEMM -> reduce pipeline.
struct RowKernels {
  // dst[q] = src[idx[q]] for idx[q] >= 0, zeros for idx[q] == -1. src [N, C] contiguous,
  // idx int32 [Q]; returns [Q, C] of src's dtype.
  at::Tensor (*gather)(const at::Tensor& src, const at::Tensor& idx);
  // out[r] = base[r] + sum_{j in [ptr[r], ptr[r+1])} src[pos[j]] (accumulated in opmath type),
  // r in [0, rows); base may be undefined (zeros). src [Q, C]; returns [rows, C] of src's dtype.
  at::Tensor (*reduce)(const at::Tensor& src, const at::Tensor& ptr, const at::Tensor& pos,
                       const at::Tensor& base, int64_t rows);
  // acc[idx[q]] += src[q] for every q with idx[q] >= 0, with atomics (acc: opmath dtype).
  // nullptr where the backend has no atomic path (then `reduce` is always used).
  void (*atomic_scatter_add)(const at::Tensor& src, const at::Tensor& idx, at::Tensor& acc);
};

// The slot/group layout of a kernel map's pair lists (see the file comment).
struct SlotLayout {
  std::vector<int64_t> group_slots;  // slots per group
  std::vector<int64_t> group_rows;   // rows per slot of the group
  int64_t num_slots = 0;
  int64_t num_rows = 0;  // Q
};

SlotLayout make_slot_layout(at::IntArrayRef group_slots, at::IntArrayRef group_rows, const char* op);

// ---- kernel_map_neighbors -------------------------------------------------------------------

inline void check_coords_tensor(const at::Tensor& coords, const char* op, const char* name) {
  check_dtype(coords, at::kInt, op, name);
  check_dim(coords, 2, op, name);
  TORCH_CHECK_VALUE(coords.size(1) == 4, op, ": `", name, "` must be [M, 4] (b, x, y, z), got shape ",
                    coords.sizes());
}

inline void check_kernel_map_neighbors_inputs(const at::Tensor& keys, const at::Tensor& values,
                                              const at::Tensor& out_coords, int64_t kernel_size,
                                              int64_t dilation) {
  constexpr const char* op = "m3net.kernel_map_neighbors";
  check_dtype(keys, at::kLong, op, "table_keys");
  check_dtype(values, at::kLong, op, "table_values");
  TORCH_CHECK_VALUE(keys.dim() == 1 && keys.sizes() == values.sizes(), op,
                    ": table_keys and table_values must be matching 1-D tensors (from hash_build)");
  const int64_t capacity = keys.size(0);
  TORCH_CHECK_VALUE(capacity > 0 && (capacity & (capacity - 1)) == 0, op,
                    ": table capacity must be a power of two (build the table with hash_build)");
  check_coords_tensor(out_coords, op, "out_coords");
  check_same_device(keys, values, op, "table_keys", "table_values");
  check_same_device(keys, out_coords, op, "table_keys", "out_coords");
  TORCH_CHECK_VALUE(kernel_size >= 1 && kernel_size <= kMaxKernelSize && kernel_size % 2 == 1, op,
                    ": `kernel_size` must be odd and in [1, ", kMaxKernelSize, "], got ", kernel_size);
  TORCH_CHECK_VALUE(dilation >= 1 && dilation <= 1024, op, ": `dilation` must be in [1, 1024], got ",
                    dilation);
  TORCH_CHECK_VALUE(capacity / 2 < (int64_t(1) << 31), op, ": tables of more than 2^31 rows are not supported");
}

// Offset k of a cubic kernel enumerates (dx, dy, dz) in [0, kernel_size)^3 with dz fastest, the
// order of torch.nn.functional.conv3d's weight[:, :, dx, dy, dz].
inline int64_t kernel_volume(int64_t kernel_size) { return kernel_size * kernel_size * kernel_size; }

// ---- sparse_conv ----------------------------------------------------------------------------

// Validation shared by the forward and backward (no device synchronisation: index values are
// trusted to come from the kernel-map builder; the CPU kernels additionally bound-check them and
// the CUDA kernels assert).
// The pair lists of one kernel map, as the ops receive them.
struct PairLists {
  at::Tensor in_idx, out_idx;  // int32 [Q]: input / output row of each pair row, -1 = padding
  at::Tensor in_ptr, in_pos;   // CSR by input row: int64 [num_in + 1], int32 [P] pair rows
  at::Tensor out_ptr, out_pos; // CSR by output row: int64 [num_out + 1], int32 [P]
  at::Tensor slot_kernel;      // int64 [S]
};

void check_sparse_conv_inputs(const at::Tensor& feats, const at::Tensor& weight, const PairLists& pairs,
                              const SlotLayout& layout, int64_t num_out, int64_t identity_offset,
                              const char* op);

at::Tensor sparse_conv_forward(const at::Tensor& feats, const at::Tensor& weight, const PairLists& pairs,
                               at::IntArrayRef group_slots, at::IntArrayRef group_rows, int64_t num_out,
                               int64_t identity_offset, bool deterministic, const RowKernels& kernels);

std::tuple<at::Tensor, at::Tensor> sparse_conv_backward(
    const at::Tensor& grad_out, const at::Tensor& feats, const at::Tensor& weight, const PairLists& pairs,
    at::IntArrayRef group_slots, at::IntArrayRef group_rows, int64_t identity_offset, bool deterministic,
    std::array<bool, 2> output_mask, const RowKernels& kernels);

// Accumulation dtype of the scatter: float for half/bfloat16 features, else the features' own.
inline at::ScalarType accumulate_dtype(at::ScalarType t) {
  return (t == at::kHalf || t == at::kBFloat16) ? at::kFloat : t;
}

}  // namespace m3net
