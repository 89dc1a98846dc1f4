// CUDA row kernels of the sparse-convolution pipeline (gather rows, scatter-add rows) and the
// CUDA registration. The GEMMs between them are ATen's (cuBLAS, tensor cores for fp16/bf16 and
// for fp32 when TF32 is allowed); the pipeline itself lives in gather_gemm_scatter.cpp.
#include <ATen/ATen.h>
#include <ATen/Dispatch.h>
#include <ATen/OpMathType.h>
#include <c10/cuda/CUDAException.h>
#include <c10/cuda/CUDAGuard.h>
#include <c10/cuda/CUDAStream.h>
#include <torch/library.h>

#include <cstdint>

#include "sparse_conv.h"

namespace m3net {
namespace {

constexpr int kThreads = 256;
constexpr int64_t kMaxBlocks = 65535 * 4;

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
                                   int64_t rows, int64_t words_per_row, int lane_bits, int64_t num_src) {
  const int64_t lanes = int64_t(1) << lane_bits;
  const int64_t lane = threadIdx.x & (lanes - 1);
  const int64_t rows_per_block = blockDim.x >> lane_bits;
  for (int64_t r = blockIdx.x * rows_per_block + (threadIdx.x >> lane_bits); r < rows;
       r += static_cast<int64_t>(gridDim.x) * rows_per_block) {
    const int32_t s = idx[r];
    CUDA_KERNEL_ASSERT(s < num_src);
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
void launch_gather(const at::Tensor& src, const at::Tensor& idx, at::Tensor& dst, int64_t row_bytes) {
  const int64_t words = row_bytes / static_cast<int64_t>(sizeof(V));
  const auto tiling = tile_rows(idx.size(0), words);
  gather_rows_kernel<V><<<static_cast<unsigned>(tiling.blocks), kThreads, 0, c10::cuda::getCurrentCUDAStream()>>>(
      static_cast<const V*>(src.const_data_ptr()), idx.const_data_ptr<int32_t>(), static_cast<V*>(dst.data_ptr()),
      idx.size(0), words, tiling.lane_bits, src.size(0));
  C10_CUDA_KERNEL_LAUNCH_CHECK();
}

bool aligned_to(const void* p, int64_t row_bytes, int64_t bytes) {
  return reinterpret_cast<uintptr_t>(p) % bytes == 0 && row_bytes % bytes == 0;
}

at::Tensor gather_cuda(const at::Tensor& src, const at::Tensor& idx_in) {
  const c10::cuda::CUDAGuard device_guard(src.device());
  const auto idx = idx_in.contiguous();
  auto dst = at::empty({idx.size(0), src.size(1)}, src.options());
  const int64_t row_bytes = src.size(1) * src.element_size();
  if (idx.size(0) == 0 || row_bytes == 0) return dst;
  // The widest word that divides a row and matches both pointers' alignment (dtype-agnostic copy).
  const void* s = src.const_data_ptr();
  const void* d = dst.const_data_ptr();
  if (aligned_to(s, row_bytes, 16) && aligned_to(d, row_bytes, 16)) {
    launch_gather<uint4>(src, idx, dst, row_bytes);
  } else if (aligned_to(s, row_bytes, 8) && aligned_to(d, row_bytes, 8)) {
    launch_gather<uint2>(src, idx, dst, row_bytes);
  } else if (aligned_to(s, row_bytes, 4) && aligned_to(d, row_bytes, 4)) {
    launch_gather<uint32_t>(src, idx, dst, row_bytes);
  } else if (aligned_to(s, row_bytes, 2) && aligned_to(d, row_bytes, 2)) {
    launch_gather<uint16_t>(src, idx, dst, row_bytes);
  } else {
    launch_gather<uint8_t>(src, idx, dst, row_bytes);
  }
  return dst;
}

// acc[idx[r]] += src[r] for r in [begin, end); acc_t is the accumulation type (float for halves).
template <typename scalar_t, typename acc_t, bool kAtomic>
__global__ void scatter_add_rows_kernel(const scalar_t* __restrict__ src, const int32_t* __restrict__ idx,
                                        acc_t* __restrict__ acc, int64_t begin, int64_t end, int64_t channels,
                                        int lane_bits, int64_t num_acc) {
  const int64_t lanes = int64_t(1) << lane_bits;
  const int64_t lane = threadIdx.x & (lanes - 1);
  const int64_t rows_per_block = blockDim.x >> lane_bits;
  for (int64_t r = begin + blockIdx.x * rows_per_block + (threadIdx.x >> lane_bits); r < end;
       r += static_cast<int64_t>(gridDim.x) * rows_per_block) {
    const int32_t o = idx[r];
    if (o < 0) continue;
    CUDA_KERNEL_ASSERT(o < num_acc);
    const scalar_t* s = src + r * channels;
    acc_t* a = acc + static_cast<int64_t>(o) * channels;
    for (int64_t c = lane; c < channels; c += lanes) {
      const acc_t v = static_cast<acc_t>(s[c]);
      if constexpr (kAtomic) {
        atomicAdd(a + c, v);
      } else {
        a[c] += v;
      }
    }
  }
}

void scatter_add_cuda(const at::Tensor& src_in, const at::Tensor& idx_in, at::Tensor& acc, int64_t begin, int64_t end,
                      bool atomic) {
  const c10::cuda::CUDAGuard device_guard(src_in.device());
  if (end <= begin || src_in.size(1) == 0) return;
  const auto src = src_in.contiguous();
  const auto idx = idx_in.contiguous();
  TORCH_INTERNAL_ASSERT(acc.is_contiguous());
  const int64_t channels = src.size(1);
  const auto tiling = tile_rows(end - begin, channels);
  const auto stream = c10::cuda::getCurrentCUDAStream();
  AT_DISPATCH_FLOATING_TYPES_AND2(at::kHalf, at::kBFloat16, src.scalar_type(), "sparse_conv_scatter_cuda", [&] {
    using acc_t = at::opmath_type<scalar_t>;
    TORCH_INTERNAL_ASSERT(acc.scalar_type() == c10::CppTypeToScalarType<acc_t>::value);
    const auto* sp = src.const_data_ptr<scalar_t>();
    const auto* ip = idx.const_data_ptr<int32_t>();
    auto* ap = acc.data_ptr<acc_t>();
    if (atomic) {
      scatter_add_rows_kernel<scalar_t, acc_t, true><<<static_cast<unsigned>(tiling.blocks), kThreads, 0, stream>>>(
          sp, ip, ap, begin, end, channels, tiling.lane_bits, acc.size(0));
    } else {
      scatter_add_rows_kernel<scalar_t, acc_t, false><<<static_cast<unsigned>(tiling.blocks), kThreads, 0, stream>>>(
          sp, ip, ap, begin, end, channels, tiling.lane_bits, acc.size(0));
    }
    C10_CUDA_KERNEL_LAUNCH_CHECK();
  });
}

const RowKernels kCudaRowKernels{&gather_cuda, &scatter_add_cuda, /*has_atomic_scatter=*/true};

at::Tensor sparse_conv_cuda(const at::Tensor& feats, const at::Tensor& weight, const at::Tensor& in_idx,
                            const at::Tensor& out_idx, const at::Tensor& slot_kernel, at::IntArrayRef group_slots,
                            at::IntArrayRef group_rows, int64_t num_out, int64_t identity_offset, bool deterministic) {
  const c10::cuda::CUDAGuard device_guard(feats.device());
  return sparse_conv_forward(feats, weight, in_idx, out_idx, slot_kernel, group_slots, group_rows, num_out,
                             identity_offset, deterministic, kCudaRowKernels);
}

std::tuple<at::Tensor, at::Tensor> sparse_conv_backward_cuda(
    const at::Tensor& grad_out, const at::Tensor& feats, const at::Tensor& weight, const at::Tensor& in_idx,
    const at::Tensor& out_idx, const at::Tensor& slot_kernel, at::IntArrayRef group_slots,
    at::IntArrayRef group_rows, int64_t identity_offset, bool deterministic, std::array<bool, 2> output_mask) {
  const c10::cuda::CUDAGuard device_guard(feats.device());
  return sparse_conv_backward(grad_out, feats, weight, in_idx, out_idx, slot_kernel, group_slots, group_rows,
                              identity_offset, deterministic, output_mask, kCudaRowKernels);
}

}  // namespace

TORCH_LIBRARY_IMPL(m3net, CUDA, m) {
  m.impl("sparse_conv", &sparse_conv_cuda);
  m.impl("_sparse_conv_backward", &sparse_conv_backward_cuda);
}

}  // namespace m3net
