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

// The two ops that run the pipeline. Both share the row kernels, so each kernel call says which
// op it serves and the kernels' fused index checks name that op. The names are macros because a
// CUDA device-side assert message must be a string literal.
#define M3NET_SPARSE_CONV_OP "m3net.sparse_conv"
#define M3NET_SPARSE_CONV_BACKWARD_OP "m3net._sparse_conv_backward"
#define M3NET_SUBMANIFOLD_CONV_OP "m3net.submanifold_conv"
#define M3NET_SUBMANIFOLD_CONV_BACKWARD_OP "m3net._submanifold_conv_backward"

enum class ConvOp : int32_t { kForward, kBackward, kSubmanifold, kSubmanifoldBackward };

inline const char* conv_op_name(ConvOp op) {
  switch (op) {
    case ConvOp::kBackward: return M3NET_SPARSE_CONV_BACKWARD_OP;
    case ConvOp::kSubmanifold: return M3NET_SUBMANIFOLD_CONV_OP;
    case ConvOp::kSubmanifoldBackward: return M3NET_SUBMANIFOLD_CONV_BACKWARD_OP;
    default: return M3NET_SPARSE_CONV_OP;
  }
}

// The backend primitives of the gather -> GEMM -> reduce pipeline. `op` is the op served, named by
// the kernels' index checks.
struct RowKernels {
  // dst[q] = src[idx[q]] for idx[q] >= 0, zeros for idx[q] == -1. src [N, C] contiguous,
  // idx int32 [Q]; returns [Q, C] of src's dtype.
  at::Tensor (*gather)(const at::Tensor& src, const at::Tensor& idx, ConvOp op);
  // out[r] = base[r] + sum_{j in [ptr[r], ptr[r+1])} src[pos[j]] (accumulated in opmath type),
  // r in [0, rows); base may be undefined (zeros). src [Q, C]; returns [rows, C] of src's dtype.
  at::Tensor (*reduce)(const at::Tensor& src, const at::Tensor& ptr, const at::Tensor& pos,
                       const at::Tensor& base, int64_t rows, ConvOp op);
  // acc[idx[q]] += src[q] for every q with idx[q] >= 0, with atomics (acc: opmath dtype).
  // nullptr where the backend has no atomic path (then `reduce` is always used).
  void (*atomic_scatter_add)(const at::Tensor& src, const at::Tensor& idx, at::Tensor& acc, ConvOp op);
};

// The backends' row kernels, for the other pipelines of the family (submanifold_conv's chunked path).
const RowKernels& cpu_row_kernels();
#ifdef M3NET_WITH_CUDA
const RowKernels& cuda_row_kernels();
#endif

// The index argument a gather reads, as the errors name it: the pair lists, or submanifold_conv's table.
inline const char* gather_index_name(ConvOp op) {
  return (op == ConvOp::kSubmanifold || op == ConvOp::kSubmanifoldBackward) ? "nbr" : "in_idx/out_idx";
}

// Offset k of a cubic kernel enumerates (dx, dy, dz) in [0, kernel_size)^3 with dz fastest, the
// order of torch.nn.functional.conv3d's weight[:, :, dx, dy, dz].
inline int64_t kernel_volume(int64_t kernel_size) { return kernel_size * kernel_size * kernel_size; }

// Key of the voxel that offset k of a stride-1 kernel centred on voxel row `centre` reads:
// centre + dilation * ((dx, dy, dz) - kernel_size / 2). False where it lies outside the key range.
M3NET_HD bool neighbor_key(const int32_t* centre, int64_t k, int64_t kernel_size, int64_t dilation, int64_t* key) {
  const int64_t half = kernel_size / 2;
  const int64_t dx = k / (kernel_size * kernel_size) - half, dy = (k / kernel_size) % kernel_size - half,
                dz = k % kernel_size - half;
  return voxel_key(centre[0], centre[1] + dilation * dx, centre[2] + dilation * dy, centre[3] + dilation * dz, key);
}

// ---- sparse_conv ----------------------------------------------------------------------------
// (SlotLayout, PairLists and the argument checks live in m3net/checks.h.)

at::Tensor sparse_conv_forward(const at::Tensor& feats, const at::Tensor& weight, const PairLists& pairs,
                               at::IntArrayRef group_slots, at::IntArrayRef group_rows, int64_t num_out,
                               int64_t identity_offset, bool deterministic, const RowKernels& kernels);

std::tuple<at::Tensor, at::Tensor> sparse_conv_backward(
    const at::Tensor& grad_out, const at::Tensor& feats, const at::Tensor& weight, const PairLists& pairs,
    at::IntArrayRef group_slots, at::IntArrayRef group_rows, int64_t identity_offset, bool deterministic,
    std::array<bool, 2> output_mask, const RowKernels& kernels);

// ---- submanifold_conv: the output-stationary form over the neighbour table ----------------------
// out[o] = sum_k feats[nbr[o, k]] @ weight[k] over the entries nbr[o, k] >= 0 of a neighbour table
// int32 [N, K] (kernel_map_neighbors of the input's own voxels, centre included). No pair lists: each
// output row gathers its inputs while it is computed (an implicit GEMM), so there is no [pairs, C]
// temporary and no reduction pass, and the sum over k runs in a fixed order (deterministic).
//
// The table of a symmetric kernel over one voxel set is its own transpose up to the offset order,
// nbr[o, k] == i  <=>  nbr[i, K-1-k] == o, so the backward reads the same table:
//   grad_feats = the same convolution of grad_out with weight'[k] = weight[K-1-k]^T,
//   grad_weight[k] = sum_o feats[nbr[o, k]]^T grad_out[o].
// check_neighbor_table_symmetric verifies the property on the host (always on the CPU).
struct NeighborKernels {
  // out[o] = sum_k src[nbr[o, k]] @ w[k]: src [N, A], w [K, A, B], nbr [N, K], all contiguous;
  // returns [N, B] of src's dtype (products accumulated in the opmath type).
  at::Tensor (*conv)(const at::Tensor& src, const at::Tensor& w, const at::Tensor& nbr, ConvOp op);
  // grad_w[k] = sum_o src[nbr[o, k]]^T grad[o]: src [N, A], grad [N, B]; returns [K, A, B] of
  // src's dtype (accumulated in the opmath type).
  at::Tensor (*weight_grad)(const at::Tensor& src, const at::Tensor& grad, const at::Tensor& nbr, ConvOp op);
};

at::Tensor submanifold_conv_forward(const at::Tensor& feats, const at::Tensor& weight, const at::Tensor& nbr,
                                    const NeighborKernels& kernels);

std::tuple<at::Tensor, at::Tensor> submanifold_conv_backward(const at::Tensor& grad_out, const at::Tensor& feats,
                                                             const at::Tensor& weight, const at::Tensor& nbr,
                                                             std::array<bool, 2> output_mask,
                                                             const NeighborKernels& kernels);

// The backend-neutral leaf kernels, in chunks of rows through `gather` and ATen GEMMs
// (gather rows [chunk * K] -> [chunk, K * A] @ w viewed [K * A, B]): the CPU's kernels, and the
// CUDA backend's where its tensor-core kernels do not apply (fp32/fp64, channels not a multiple of 16).
at::Tensor neighbor_conv_by_chunks(const at::Tensor& src, const at::Tensor& w, const at::Tensor& nbr, ConvOp op,
                                   const RowKernels& rows);
at::Tensor neighbor_weight_grad_by_chunks(const at::Tensor& src, const at::Tensor& grad, const at::Tensor& nbr,
                                          ConvOp op, const RowKernels& rows);

// Accumulation dtype of the scatter: float for half/bfloat16 features, else the features' own.
inline at::ScalarType accumulate_dtype(at::ScalarType t) {
  return (t == at::kHalf || t == at::kBFloat16) ? at::kFloat : t;
}

}  // namespace m3net
