// CUDA row kernels of the sparse-convolution pipeline (gather rows; reduce product rows into
// output rows, or scatter them with atomics) and the
// CUDA registration. The GEMMs between them are ATen's (cuBLAS, tensor cores for fp16/bf16 and
// for fp32 when TF32 is allowed); the pipeline itself lives in gather_gemm_scatter.cpp.
#include <ATen/ATen.h>
#include <ATen/Dispatch.h>
#include <ATen/OpMathType.h>
#include <c10/cuda/CUDAGuard.h>
#include <torch/library.h>

#include <cstdint>

#include "m3net/cuda_launch.cuh"
#include "sparse_conv.h"

namespace m3net {
namespace {

using cuda::kThreads;
constexpr int64_t kMaxBlocks = 65535 * 4;

// M3NET_DEVICE_CHECK naming the op the kernel serves; the assert message must be a literal, so
// each op has its own.
#define M3NET_CONV_DEVICE_CHECK(op, cond, what)                                \
  do {                                                                         \
    if ((op) == ConvOp::kBackward) {                                           \
      M3NET_DEVICE_CHECK(cond, M3NET_SPARSE_CONV_BACKWARD_OP ": " what);      \
    } else {                                                                   \
      M3NET_DEVICE_CHECK(cond, M3NET_SPARSE_CONV_OP ": " what);               \
    }                                                                          \
  } while (0)

// The gather also serves submanifold_conv's chunked path, where the index is the neighbour table.
#define M3NET_GATHER_DEVICE_CHECK(op, cond)                                                          \
  do {                                                                                               \
    if ((op) == ConvOp::kSubmanifold) {                                                              \
      M3NET_DEVICE_CHECK(cond, M3NET_SUBMANIFOLD_CONV_OP ": nbr value outside [-1, rows)");          \
    } else if ((op) == ConvOp::kSubmanifoldBackward) {                                               \
      M3NET_DEVICE_CHECK(cond, M3NET_SUBMANIFOLD_CONV_BACKWARD_OP ": nbr value outside [-1, rows)"); \
    } else {                                                                                         \
      M3NET_CONV_DEVICE_CHECK(op, cond, "in_idx/out_idx value outside [-1, rows)");                  \
    }                                                                                                \
  } while (0)

// Rows are processed by 2^lane_bits consecutive threads each (lanes = smallest power of two
// covering a row's vectors, at most a warp), so short rows (32 fp16 channels = 4 x 16 bytes) still
// keep every thread of a block busy.
struct RowTiling {
  int lane_bits;
  int64_t blocks;
};

RowTiling tile_rows(int64_t rows, int64_t items_per_row) {
  int lane_bits = 0;
  while (lane_bits < 5 && (int64_t(1) << lane_bits) < items_per_row) ++lane_bits;
  const int64_t rows_per_block = kThreads >> lane_bits;
  const int64_t blocks = std::max<int64_t>(1, std::min<int64_t>((rows + rows_per_block - 1) / rows_per_block, kMaxBlocks));
  return {lane_bits, blocks};
}

// dst[r] = src[idx[r]] (or zeros for idx[r] < 0), moved as V-sized words.
template <typename V>
__global__ void gather_rows_kernel(const V* __restrict__ src, const int32_t* __restrict__ idx, V* __restrict__ dst,
                                   int64_t rows, int64_t words_per_row, int lane_bits, int64_t num_src,
                                   ConvOp op) {
  const int64_t lanes = int64_t(1) << lane_bits;
  const int64_t lane = threadIdx.x & (lanes - 1);
  const int64_t rows_per_block = blockDim.x >> lane_bits;
  for (int64_t r = blockIdx.x * rows_per_block + (threadIdx.x >> lane_bits); r < rows;
       r += static_cast<int64_t>(gridDim.x) * rows_per_block) {
    const int32_t s = idx[r];
    M3NET_GATHER_DEVICE_CHECK(op, s >= -1 && s < num_src);
    V* d = dst + r * words_per_row;
    if (s >= 0) {
      const V* sp = src + static_cast<int64_t>(s) * words_per_row;
      for (int64_t w = lane; w < words_per_row; w += lanes) d[w] = sp[w];
    } else {
      for (int64_t w = lane; w < words_per_row; w += lanes) d[w] = V{};
    }
  }
}

template <typename V>
void launch_gather(const at::Tensor& src, const at::Tensor& idx, at::Tensor& dst, int64_t row_bytes, ConvOp op) {
  const int64_t words = row_bytes / static_cast<int64_t>(sizeof(V));
  const auto tiling = tile_rows(idx.size(0), words);
  cuda::launch(gather_rows_kernel<V>, static_cast<unsigned>(tiling.blocks), static_cast<const V*>(src.const_data_ptr()),
               idx.const_data_ptr<int32_t>(), static_cast<V*>(dst.data_ptr()), idx.size(0), words, tiling.lane_bits,
               src.size(0), op);
}

bool aligned_to(const void* p, int64_t row_bytes, int64_t bytes) {
  return reinterpret_cast<uintptr_t>(p) % bytes == 0 && row_bytes % bytes == 0;
}

at::Tensor gather_cuda(const at::Tensor& src, const at::Tensor& idx_in, ConvOp op) {
  const c10::cuda::CUDAGuard device_guard(src.device());
  const auto idx = idx_in.contiguous();
  auto dst = at::empty({idx.size(0), src.size(1)}, src.options());
  const int64_t row_bytes = src.size(1) * src.element_size();
  if (idx.size(0) == 0 || row_bytes == 0) return dst;
  // The widest word that divides a row and matches both pointers' alignment (dtype-agnostic copy).
  const void* s = src.const_data_ptr();
  const void* d = dst.const_data_ptr();
  if (aligned_to(s, row_bytes, 16) && aligned_to(d, row_bytes, 16)) {
    launch_gather<uint4>(src, idx, dst, row_bytes, op);
  } else if (aligned_to(s, row_bytes, 8) && aligned_to(d, row_bytes, 8)) {
    launch_gather<uint2>(src, idx, dst, row_bytes, op);
  } else if (aligned_to(s, row_bytes, 4) && aligned_to(d, row_bytes, 4)) {
    launch_gather<uint32_t>(src, idx, dst, row_bytes, op);
  } else if (aligned_to(s, row_bytes, 2) && aligned_to(d, row_bytes, 2)) {
    launch_gather<uint16_t>(src, idx, dst, row_bytes, op);
  } else {
    launch_gather<uint8_t>(src, idx, dst, row_bytes, op);
  }
  return dst;
}

// kVec consecutive channels moved as one aligned word.
template <typename scalar_t, int kVec>
struct alignas(sizeof(scalar_t) * kVec) Pack {
  scalar_t v[kVec];
};

// out[r] = base[r] + sum_{j in [ptr[r], ptr[r+1])} src[pos[j]], summed in acc_t registers, kVec
// channels per thread; each output row is written once (no atomics, fixed order).
template <typename scalar_t, typename acc_t, int kVec>
__global__ void reduce_rows_kernel(const scalar_t* __restrict__ src, const int64_t* __restrict__ ptr,
                                   const int32_t* __restrict__ pos, const scalar_t* __restrict__ base,
                                   scalar_t* __restrict__ out, int64_t rows, int64_t words, int lane_bits,
                                   int64_t num_src, int64_t num_pos, ConvOp op) {
  using P = Pack<scalar_t, kVec>;
  const int64_t lanes = int64_t(1) << lane_bits;
  const int64_t lane = threadIdx.x & (lanes - 1);
  const int64_t rows_per_block = blockDim.x >> lane_bits;
  const P* src_w = reinterpret_cast<const P*>(src);
  const P* base_w = reinterpret_cast<const P*>(base);
  P* out_w = reinterpret_cast<P*>(out);
  for (int64_t r = blockIdx.x * rows_per_block + (threadIdx.x >> lane_bits); r < rows;
       r += static_cast<int64_t>(gridDim.x) * rows_per_block) {
    const int64_t begin = ptr[r], end = ptr[r + 1];
    M3NET_CONV_DEVICE_CHECK(op, 0 <= begin && begin <= end && end <= num_pos,
                            "in_ptr/out_ptr row range outside the listed pairs");
    for (int64_t w = lane; w < words; w += lanes) {
      acc_t acc[kVec];
      if (base != nullptr) {
        const P b = base_w[r * words + w];
#pragma unroll
        for (int i = 0; i < kVec; ++i) acc[i] = static_cast<acc_t>(b.v[i]);
      } else {
#pragma unroll
        for (int i = 0; i < kVec; ++i) acc[i] = acc_t(0);
      }
      for (int64_t j = begin; j < end; ++j) {
        const int32_t q = pos[j];
        M3NET_CONV_DEVICE_CHECK(op, q >= 0 && q < num_src, "in_pos/out_pos value outside the pair rows");
        const P x = src_w[static_cast<int64_t>(q) * words + w];
#pragma unroll
        for (int i = 0; i < kVec; ++i) acc[i] += static_cast<acc_t>(x.v[i]);
      }
      P o;
#pragma unroll
      for (int i = 0; i < kVec; ++i) o.v[i] = static_cast<scalar_t>(acc[i]);
      out_w[r * words + w] = o;
    }
  }
}

template <typename scalar_t, int kVec>
void launch_reduce(const at::Tensor& src, const at::Tensor& ptr, const at::Tensor& pos, const at::Tensor& base,
                   at::Tensor& out, int64_t rows, ConvOp op) {
  using acc_t = at::opmath_type<scalar_t>;
  const int64_t words = src.size(1) / kVec;
  const auto tiling = tile_rows(rows, words);
  cuda::launch(reduce_rows_kernel<scalar_t, acc_t, kVec>, static_cast<unsigned>(tiling.blocks),
               src.const_data_ptr<scalar_t>(), ptr.const_data_ptr<int64_t>(), pos.const_data_ptr<int32_t>(),
               base.defined() ? base.const_data_ptr<scalar_t>() : nullptr, out.data_ptr<scalar_t>(), rows, words,
               tiling.lane_bits, src.size(0), pos.size(0), op);
}

at::Tensor reduce_cuda(const at::Tensor& src_in, const at::Tensor& ptr_in, const at::Tensor& pos_in,
                       const at::Tensor& base_in, int64_t rows, ConvOp op) {
  const c10::cuda::CUDAGuard device_guard(src_in.device());
  const auto src = src_in.contiguous();
  const auto ptr = ptr_in.contiguous();
  const auto pos = pos_in.contiguous();
  const auto base = base_in.defined() ? base_in.contiguous() : at::Tensor();
  auto out = at::empty({rows, src.size(1)}, src.options());
  if (rows == 0 || src.size(1) == 0) return out;
  const int64_t channels = src.size(1);
  AT_DISPATCH_FLOATING_TYPES_AND2(at::kHalf, at::kBFloat16, src.scalar_type(), "sparse_conv_reduce_cuda", [&] {
    // The widest pack (<= 16 bytes) that divides the channels and keeps every row aligned.
    const void* ptrs[] = {src.const_data_ptr(), out.const_data_ptr(),
                          base.defined() ? base.const_data_ptr() : out.const_data_ptr()};
    auto fits = [&](int vec) {
      const int64_t bytes = vec * static_cast<int64_t>(sizeof(scalar_t));
      if (bytes > 16 || channels % vec != 0) return false;
      for (const void* p : ptrs) {
        if (reinterpret_cast<uintptr_t>(p) % bytes != 0) return false;
      }
      return true;
    };
    if (fits(8)) {
      launch_reduce<scalar_t, 8>(src, ptr, pos, base, out, rows, op);
    } else if (fits(4)) {
      launch_reduce<scalar_t, 4>(src, ptr, pos, base, out, rows, op);
    } else if (fits(2)) {
      launch_reduce<scalar_t, 2>(src, ptr, pos, base, out, rows, op);
    } else {
      launch_reduce<scalar_t, 1>(src, ptr, pos, base, out, rows, op);
    }
  });
  return out;
}

// acc[idx[r]] += src[r] with float atomics (acc_t: fp32 for half types).
template <typename scalar_t, typename acc_t>
__global__ void atomic_scatter_add_kernel(const scalar_t* __restrict__ src, const int32_t* __restrict__ idx,
                                          acc_t* __restrict__ acc, int64_t rows, int64_t channels, int lane_bits,
                                          int64_t num_acc, ConvOp op) {
  const int64_t lanes = int64_t(1) << lane_bits;
  const int64_t lane = threadIdx.x & (lanes - 1);
  const int64_t rows_per_block = blockDim.x >> lane_bits;
  for (int64_t r = blockIdx.x * rows_per_block + (threadIdx.x >> lane_bits); r < rows;
       r += static_cast<int64_t>(gridDim.x) * rows_per_block) {
    const int32_t o = idx[r];
    M3NET_CONV_DEVICE_CHECK(op, o >= -1 && o < num_acc, "in_idx/out_idx value outside [-1, rows)");
    if (o < 0) continue;
    const scalar_t* s = src + r * channels;
    acc_t* a = acc + static_cast<int64_t>(o) * channels;
    for (int64_t c = lane; c < channels; c += lanes) atomicAdd(a + c, static_cast<acc_t>(s[c]));
  }
}

void atomic_scatter_add_cuda(const at::Tensor& src_in, const at::Tensor& idx_in, at::Tensor& acc, ConvOp op) {
  const c10::cuda::CUDAGuard device_guard(src_in.device());
  const int64_t rows = src_in.size(0), channels = src_in.size(1);
  if (rows == 0 || channels == 0) return;
  const auto src = src_in.contiguous();
  const auto idx = idx_in.contiguous();
  TORCH_INTERNAL_ASSERT(acc.is_contiguous());
  const auto tiling = tile_rows(rows, channels);
  AT_DISPATCH_FLOATING_TYPES_AND2(at::kHalf, at::kBFloat16, src.scalar_type(), "sparse_conv_scatter_cuda", [&] {
    using acc_t = at::opmath_type<scalar_t>;
    TORCH_INTERNAL_ASSERT(acc.scalar_type() == c10::CppTypeToScalarType<acc_t>::value);
    cuda::launch(atomic_scatter_add_kernel<scalar_t, acc_t>, static_cast<unsigned>(tiling.blocks),
                 src.const_data_ptr<scalar_t>(), idx.const_data_ptr<int32_t>(), acc.data_ptr<acc_t>(), rows, channels,
                 tiling.lane_bits, acc.size(0), op);
  });
}

const RowKernels kCudaRowKernels{&gather_cuda, &reduce_cuda, &atomic_scatter_add_cuda};

at::Tensor sparse_conv_cuda(const at::Tensor& feats, const at::Tensor& weight, const at::Tensor& in_idx,
                            const at::Tensor& out_idx, const at::Tensor& in_ptr, const at::Tensor& in_pos,
                            const at::Tensor& out_ptr, const at::Tensor& out_pos, const at::Tensor& slot_kernel,
                            at::IntArrayRef group_slots, at::IntArrayRef group_rows, int64_t num_out,
                            int64_t identity_offset, bool deterministic) {
  const c10::cuda::CUDAGuard device_guard(feats.device());
  const PairLists pairs{in_idx, out_idx, in_ptr, in_pos, out_ptr, out_pos, slot_kernel};
  return sparse_conv_forward(feats, weight, pairs, group_slots, group_rows, num_out, identity_offset, deterministic,
                             kCudaRowKernels);
}

std::tuple<at::Tensor, at::Tensor> sparse_conv_backward_cuda(
    const at::Tensor& grad_out, const at::Tensor& feats, const at::Tensor& weight, const at::Tensor& in_idx,
    const at::Tensor& out_idx, const at::Tensor& in_ptr, const at::Tensor& in_pos, const at::Tensor& out_ptr,
    const at::Tensor& out_pos, const at::Tensor& slot_kernel, at::IntArrayRef group_slots,
    at::IntArrayRef group_rows, int64_t identity_offset, bool deterministic, std::array<bool, 2> output_mask) {
  const c10::cuda::CUDAGuard device_guard(feats.device());
  const PairLists pairs{in_idx, out_idx, in_ptr, in_pos, out_ptr, out_pos, slot_kernel};
  return sparse_conv_backward(grad_out, feats, weight, pairs, group_slots, group_rows, identity_offset,
                              deterministic, output_mask, kCudaRowKernels);
}

}  // namespace

const RowKernels& cuda_row_kernels() { return kCudaRowKernels; }

TORCH_LIBRARY_IMPL(m3net, CUDA, m) {
  m.impl("sparse_conv", &sparse_conv_cuda);
  m.impl("_sparse_conv_backward", &sparse_conv_backward_cuda);
}

}  // namespace m3net
