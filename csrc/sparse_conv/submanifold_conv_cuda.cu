// CUDA leaf kernels of submanifold_conv (see sparse_conv.h): tensor-core implicit GEMMs over the
// neighbour table, for fp16/bf16 features (channel counts zero-padded to multiples of 16).
//
// conv:        out[o] = sum_k src[nbr[o, k]] @ w[k]. A block owns 64 output rows x BN output
//              channels and keeps them in fp32 accumulator fragments for the whole sum: for each
//              offset k it reads the 64 table entries, skips k when none of them has a neighbour,
//              and otherwise gathers the neighbours' rows straight into the shared-memory A tile
//              (zeros for -1), so there is no [pairs, C] temporary and each output row is written
//              once, in a fixed order of k (deterministic).
// weight_grad: grad_w[k] = sum_o src[nbr[o, k]]^T grad[o]. A block owns one (k, TM x TN) tile of
//              the weight over one range of output rows; the ranges' fp32 partial tiles are
//              summed afterwards (no atomics: deterministic).
// fp32/fp64 use the chunked gather + GEMM leaf (submanifold_conv.cpp).
#include <ATen/ATen.h>
#include <c10/cuda/CUDAFunctions.h>
#include <c10/cuda/CUDAGuard.h>
#include <cuda_runtime.h>
#include <cuda_bf16.h>
#include <cuda_fp16.h>
#include <mma.h>
#include <torch/library.h>

#include <algorithm>
#include <cstdint>
#include <type_traits>

#include "m3net/cuda_launch.cuh"
#include "sparse_conv.h"

namespace m3net {
namespace {

namespace wmma = nvcuda::wmma;

#define M3NET_NBR_DEVICE_CHECK(op, cond)                                                             \
  do {                                                                                               \
    if ((op) == ConvOp::kSubmanifoldBackward) {                                                      \
      M3NET_DEVICE_CHECK(cond, M3NET_SUBMANIFOLD_CONV_BACKWARD_OP ": nbr value outside [-1, rows)"); \
    } else {                                                                                         \
      M3NET_DEVICE_CHECK(cond, M3NET_SUBMANIFOLD_CONV_OP ": nbr value outside [-1, rows)");          \
    }                                                                                                \
  } while (0)

// The CUDA type the tensor cores take for each ATen half type (same bits).
template <typename scalar_t>
struct TensorCoreType;
template <>
struct TensorCoreType<at::Half> {
  using type = __half;
};
template <>
struct TensorCoreType<at::BFloat16> {
  using type = __nv_bfloat16;
};

// Padding (in elements) of every shared-memory row: keeps the fragment loads off a single bank
// while each 16-row block stays 32-byte aligned, as wmma::load_matrix_sync requires.
constexpr int kPad = 8;
constexpr int kVec = 8;  // 16-byte words of 8 half-precision values
constexpr int kConvRows = 64;
constexpr int kGradRows = 32;

template <typename scalar_t>
struct alignas(16) Word {
  scalar_t v[kVec];
};

__device__ __forceinline__ uint4 load_word(const void* p) { return *reinterpret_cast<const uint4*>(p); }
__device__ __forceinline__ void store_word(void* p, uint4 v) { *reinterpret_cast<uint4*>(p) = v; }

// The 16-byte word at `offset` of row `i` of a row-major [rows, channels] tensor, zeros for i == -1.
template <typename scalar_t>
__device__ __forceinline__ uint4 gather_word(const scalar_t* src, int32_t i, int64_t channels, int64_t offset) {
  return i >= 0 ? load_word(src + static_cast<int64_t>(i) * channels + offset) : make_uint4(0, 0, 0, 0);
}

template <int M, int N>
__device__ __forceinline__ void zero_accumulators(wmma::fragment<wmma::accumulator, 16, 16, 16, float> (&acc)[M][N]) {
#pragma unroll
  for (int i = 0; i < M; ++i)
#pragma unroll
    for (int j = 0; j < N; ++j) wmma::fill_fragment(acc[i][j], 0.0f);
}

// acc[i][j] += A_i B_j for one 16-deep step of a warp: fragment A_i starts at a + i * a_step
// (layout LayoutA, leading dimension lda), B_j at b + 16 j (row-major, ldb).
template <typename LayoutA, typename T, int M, int N>
__device__ __forceinline__ void mma_step(wmma::fragment<wmma::accumulator, 16, 16, 16, float> (&acc)[M][N],
                                         const T* a, int a_step, int lda, const T* b, int ldb) {
  wmma::fragment<wmma::matrix_a, 16, 16, 16, T, LayoutA> fa[M];
  wmma::fragment<wmma::matrix_b, 16, 16, 16, T, wmma::row_major> fb[N];
#pragma unroll
  for (int i = 0; i < M; ++i) wmma::load_matrix_sync(fa[i], a + i * a_step, lda);
#pragma unroll
  for (int j = 0; j < N; ++j) wmma::load_matrix_sync(fb[j], b + j * 16, ldb);
#pragma unroll
  for (int i = 0; i < M; ++i)
#pragma unroll
    for (int j = 0; j < N; ++j) wmma::mma_sync(acc[i][j], fa[i], fb[j], acc[i][j]);
}

// neighbor[t] = nbr[first + t, k] for the tile's kRows rows (-1 from `end` on), each value checked;
// returns, to every thread of the block, whether any of them has a neighbour (a block barrier).
template <int kRows, int kThreads>
__device__ __forceinline__ bool load_neighbor_column(const int32_t* __restrict__ nbr, int64_t first, int64_t end,
                                                     int64_t volume, int64_t k, int64_t rows, int32_t* neighbor,
                                                     ConvOp op) {
  bool any = false;
  for (int t = threadIdx.x; t < kRows; t += kThreads) {
    const int64_t o = first + t;
    int32_t i = -1;
    if (o < end) {
      i = nbr[o * volume + k];
      M3NET_NBR_DEVICE_CHECK(op, i >= -1 && i < rows);
    }
    neighbor[t] = i;
    any |= i >= 0;
  }
  return __syncthreads_or(any);
}

// 4 warps over a 64 x BN tile: 2 x 2 warps of 32 x BN/2 (BN >= 32), or 4 x 1 of 16 x 16 (BN == 16).
template <int BN>
struct ConvTiling {
  static constexpr int kWarpsN = BN >= 32 ? 2 : 1;
  static constexpr int kWarpsM = 4 / kWarpsN;
  static constexpr int kWarpRows = kConvRows / kWarpsM;
  static constexpr int kWarpCols = BN / kWarpsN;
  static constexpr int kFragsM = kWarpRows / 16;
  static constexpr int kFragsN = kWarpCols / 16;
  static constexpr int kThreads = 128;
};

template <typename scalar_t, int BN, int BK>
__global__ void __launch_bounds__(128)
    neighbor_conv_kernel(const scalar_t* __restrict__ src, const scalar_t* __restrict__ w,
                         const int32_t* __restrict__ nbr, scalar_t* __restrict__ out, int64_t rows, int64_t volume,
                         int64_t in_channels, int64_t out_channels, ConvOp op) {
  using T = typename TensorCoreType<scalar_t>::type;
  using Tiling = ConvTiling<BN>;
  constexpr int kLdA = BK + kPad, kLdB = BN + kPad, kLdC = BN + 4;
  constexpr int kOperandBytes = (kConvRows * kLdA + BK * kLdB) * static_cast<int>(sizeof(T));
  constexpr int kResultBytes = kConvRows * kLdC * static_cast<int>(sizeof(float));
  __shared__ __align__(128) unsigned char smem[kOperandBytes > kResultBytes ? kOperandBytes : kResultBytes];
  __shared__ int32_t neighbor[kConvRows];
  T* a_tile = reinterpret_cast<T*>(smem);
  T* b_tile = a_tile + kConvRows * kLdA;
  float* c_tile = reinterpret_cast<float*>(smem);

  const int tid = threadIdx.x, warp = tid / 32;
  const int warp_m = warp / Tiling::kWarpsN, warp_n = warp % Tiling::kWarpsN;
  const int64_t row0 = static_cast<int64_t>(blockIdx.x) * kConvRows;
  const int64_t col0 = static_cast<int64_t>(blockIdx.y) * BN;

#if defined(__CUDA_ARCH__) && __CUDA_ARCH__ < 800
  if constexpr (std::is_same_v<scalar_t, at::BFloat16>) {
    __trap();  // the host never launches bf16 tensor-core kernels below sm_80
  } else
#endif
  {
    wmma::fragment<wmma::accumulator, 16, 16, 16, float> acc[Tiling::kFragsM][Tiling::kFragsN];
    zero_accumulators(acc);

    for (int64_t k = 0; k < volume; ++k) {
      // No row of this tile has offset k: skip its GEMM.
      if (!load_neighbor_column<kConvRows, Tiling::kThreads>(nbr, row0, rows, volume, k, rows, neighbor, op)) continue;
      for (int64_t c0 = 0; c0 < in_channels; c0 += BK) {
        for (int v = tid; v < kConvRows * (BK / kVec); v += Tiling::kThreads) {
          const int r = v / (BK / kVec), c = (v % (BK / kVec)) * kVec;
          store_word(a_tile + r * kLdA + c, gather_word(src, neighbor[r], in_channels, c0 + c));
        }
        for (int v = tid; v < BK * (BN / kVec); v += Tiling::kThreads) {
          const int r = v / (BN / kVec), c = (v % (BN / kVec)) * kVec;
          store_word(b_tile + r * kLdB + c, load_word(w + (k * in_channels + c0 + r) * out_channels + col0 + c));
        }
        __syncthreads();
#pragma unroll
        for (int kk = 0; kk < BK; kk += 16) {
          mma_step<wmma::row_major>(acc, a_tile + warp_m * Tiling::kWarpRows * kLdA + kk, 16 * kLdA, kLdA,
                                    b_tile + kk * kLdB + warp_n * Tiling::kWarpCols, kLdB);
        }
        __syncthreads();
      }
    }

    __syncthreads();  // the operand tiles become the result tile
#pragma unroll
    for (int i = 0; i < Tiling::kFragsM; ++i)
#pragma unroll
      for (int j = 0; j < Tiling::kFragsN; ++j)
        wmma::store_matrix_sync(c_tile + (warp_m * Tiling::kWarpRows + i * 16) * kLdC + warp_n * Tiling::kWarpCols + j * 16,
                                acc[i][j], kLdC, wmma::mem_row_major);
    __syncthreads();
    for (int v = tid; v < kConvRows * (BN / kVec); v += Tiling::kThreads) {
      const int r = v / (BN / kVec), c = (v % (BN / kVec)) * kVec;
      const int64_t o = row0 + r;
      if (o >= rows) continue;
      Word<scalar_t> word;
#pragma unroll
      for (int e = 0; e < kVec; ++e) word.v[e] = static_cast<scalar_t>(c_tile[r * kLdC + c + e]);
      *reinterpret_cast<Word<scalar_t>*>(out + o * out_channels + col0 + c) = word;
    }
  }
}

// Warps over a TM x TN weight tile: up to 2 x 2 warps, each 16 or 32 wide per side.
template <int TM, int TN>
struct GradTiling {
  static constexpr int kWarpsM = TM >= 32 ? 2 : 1;
  static constexpr int kWarpsN = TN >= 32 ? 2 : 1;
  static constexpr int kWarpRows = TM / kWarpsM;
  static constexpr int kWarpCols = TN / kWarpsN;
  static constexpr int kFragsM = kWarpRows / 16;
  static constexpr int kFragsN = kWarpCols / 16;
  static constexpr int kThreads = 32 * kWarpsM * kWarpsN;
};

// partial[split, k, m0:m0+TM, n0:n0+TN] = sum over the split's rows o of src[nbr[o, k], m]^T grad[o, n].
template <typename scalar_t, int TM, int TN>
__global__ void __launch_bounds__(128)
    neighbor_weight_grad_kernel(const scalar_t* __restrict__ src, const scalar_t* __restrict__ grad,
                                const int32_t* __restrict__ nbr, float* __restrict__ partial, int64_t rows,
                                int64_t volume, int64_t in_channels, int64_t out_channels, int64_t rows_per_split,
                                ConvOp op) {
  using T = typename TensorCoreType<scalar_t>::type;
  using Tiling = GradTiling<TM, TN>;
  constexpr int kLdA = TM + kPad, kLdB = TN + kPad;
  __shared__ __align__(128) T a_tile[kGradRows * kLdA];
  __shared__ __align__(128) T b_tile[kGradRows * kLdB];
  __shared__ int32_t neighbor[kGradRows];

  const int tid = threadIdx.x, warp = tid / 32;
  const int warp_m = warp / Tiling::kWarpsN, warp_n = warp % Tiling::kWarpsN;
  const int64_t split = blockIdx.x, k = blockIdx.y;
  const int64_t tiles_n = out_channels / TN;
  const int64_t m0 = (blockIdx.z / tiles_n) * TM, n0 = (blockIdx.z % tiles_n) * TN;
  const int64_t begin = split * rows_per_split;
  const int64_t end = begin + rows_per_split < rows ? begin + rows_per_split : rows;

#if defined(__CUDA_ARCH__) && __CUDA_ARCH__ < 800
  if constexpr (std::is_same_v<scalar_t, at::BFloat16>) {
    __trap();
  } else
#endif
  {
    wmma::fragment<wmma::accumulator, 16, 16, 16, float> acc[Tiling::kFragsM][Tiling::kFragsN];
    zero_accumulators(acc);

    for (int64_t o0 = begin; o0 < end; o0 += kGradRows) {
      if (!load_neighbor_column<kGradRows, Tiling::kThreads>(nbr, o0, end, volume, k, rows, neighbor, op)) continue;
      for (int v = tid; v < kGradRows * (TM / kVec); v += Tiling::kThreads) {
        const int r = v / (TM / kVec), c = (v % (TM / kVec)) * kVec;
        store_word(a_tile + r * kLdA + c, gather_word(src, neighbor[r], in_channels, m0 + c));
      }
      // Rows without a neighbour contribute nothing; zeroing their gradient too keeps an inf or
      // NaN there out of the sum, as the pair lists (which omit such rows) do.
      for (int v = tid; v < kGradRows * (TN / kVec); v += Tiling::kThreads) {
        const int r = v / (TN / kVec), c = (v % (TN / kVec)) * kVec;
        store_word(b_tile + r * kLdB + c,
                   neighbor[r] >= 0 ? load_word(grad + (o0 + r) * out_channels + n0 + c) : make_uint4(0, 0, 0, 0));
      }
      __syncthreads();
#pragma unroll
      for (int kk = 0; kk < kGradRows; kk += 16) {
        // A^T (channels x rows) is the row-major [rows, channels] tile read column-major.
        mma_step<wmma::col_major>(acc, a_tile + kk * kLdA + warp_m * Tiling::kWarpRows, 16, kLdA,
                                  b_tile + kk * kLdB + warp_n * Tiling::kWarpCols, kLdB);
      }
      __syncthreads();
    }

    float* dst = partial + ((split * volume + k) * in_channels + m0) * out_channels + n0;
#pragma unroll
    for (int i = 0; i < Tiling::kFragsM; ++i)
#pragma unroll
      for (int j = 0; j < Tiling::kFragsN; ++j)
        wmma::store_matrix_sync(dst + (warp_m * Tiling::kWarpRows + i * 16) * out_channels + warp_n * Tiling::kWarpCols + j * 16,
                                acc[i][j], out_channels, wmma::mem_row_major);
  }
}

// The widest tile side (64, 32 or 16) that divides `channels`.
int tile_side(int64_t channels) { return channels % 64 == 0 ? 64 : (channels % 32 == 0 ? 32 : 16); }

// The current device's compute capability (major) and SM count, read once per device.
struct DeviceInfo {
  int major = 0;
  int sm_count = 0;
};

DeviceInfo current_device_info() {
  static DeviceInfo cache[64];
  const int device = c10::cuda::current_device();
  TORCH_INTERNAL_ASSERT(device >= 0 && device < 64);
  DeviceInfo& info = cache[device];
  if (info.sm_count == 0) {
    C10_CUDA_CHECK(cudaDeviceGetAttribute(&info.major, cudaDevAttrComputeCapabilityMajor, device));
    C10_CUDA_CHECK(cudaDeviceGetAttribute(&info.sm_count, cudaDevAttrMultiProcessorCount, device));
  }
  return info;
}

bool aligned16(const at::Tensor& t) { return reinterpret_cast<uintptr_t>(t.const_data_ptr()) % 16 == 0; }

// Whether the tensor-core kernels take this dtype on this device: fp16 (sm_70+), bf16 (sm_80+).
bool tensor_cores_apply(const at::Tensor& src) {
  const auto dt = src.scalar_type();
  if (dt != at::kHalf && dt != at::kBFloat16) return false;
  const int major = current_device_info().major;
  return dt == at::kHalf ? major >= 7 : major >= 8;
}

int64_t round_up16(int64_t n) { return (n + 15) / 16 * 16; }

// `t` with its last dimension zero-padded to `last` and (3-D) its middle one to `middle`, as a
// 16-byte-aligned contiguous tensor: the tensor cores then see channel counts that are multiples
// of 16 (a stem's 4 input channels become 16 of which 12 are zero: more arithmetic, no pairs).
at::Tensor padded_operand(const at::Tensor& t, int64_t last, int64_t middle = -1) {
  const int64_t pad_last = last - t.size(-1);
  const int64_t pad_middle = middle < 0 ? 0 : middle - t.size(-2);
  if (pad_last == 0 && pad_middle == 0) return aligned16(t) ? t : t.clone();
  return at::constant_pad_nd(t, {0, pad_last, 0, pad_middle});
}

template <typename scalar_t, int BN, int BK>
void launch_conv(const at::Tensor& src, const at::Tensor& w, const at::Tensor& nbr, at::Tensor& out, ConvOp op) {
  const int64_t n = nbr.size(0), volume = nbr.size(1), a = src.size(1), b = w.size(2);
  const dim3 grid(static_cast<unsigned>((n + kConvRows - 1) / kConvRows), static_cast<unsigned>(b / BN));
  cuda::launch_tiled(neighbor_conv_kernel<scalar_t, BN, BK>, grid, ConvTiling<BN>::kThreads,
                     src.const_data_ptr<scalar_t>(), w.const_data_ptr<scalar_t>(), nbr.const_data_ptr<int32_t>(),
                     out.data_ptr<scalar_t>(), n, volume, a, b, op);
}

template <typename scalar_t, int BN>
void launch_conv_bk(const at::Tensor& src, const at::Tensor& w, const at::Tensor& nbr, at::Tensor& out, ConvOp op) {
  if (src.size(1) % 32 == 0) {
    launch_conv<scalar_t, BN, 32>(src, w, nbr, out, op);
  } else {
    launch_conv<scalar_t, BN, 16>(src, w, nbr, out, op);
  }
}

at::Tensor neighbor_conv_cuda(const at::Tensor& src, const at::Tensor& w, const at::Tensor& nbr, ConvOp op) {
  const c10::cuda::CUDAGuard device_guard(src.device());
  if (!tensor_cores_apply(src) || w.size(2) > 16 * 65535) {
    return neighbor_conv_by_chunks(src, w, nbr, op, cuda_row_kernels());
  }
  const int64_t a = round_up16(src.size(1)), b = round_up16(w.size(2));
  const auto src_p = padded_operand(src, a);
  const auto w_p = padded_operand(w, b, a);
  auto out = at::empty({nbr.size(0), b}, src.options());
  AT_DISPATCH_SWITCH(src.scalar_type(), "submanifold_conv_cuda",
                     AT_DISPATCH_CASE(at::kHalf, [&] {
                       switch (tile_side(b)) {
                         case 64: launch_conv_bk<scalar_t, 64>(src_p, w_p, nbr, out, op); break;
                         case 32: launch_conv_bk<scalar_t, 32>(src_p, w_p, nbr, out, op); break;
                         default: launch_conv_bk<scalar_t, 16>(src_p, w_p, nbr, out, op); break;
                       }
                     }) AT_DISPATCH_CASE(at::kBFloat16, [&] {
                       switch (tile_side(b)) {
                         case 64: launch_conv_bk<scalar_t, 64>(src_p, w_p, nbr, out, op); break;
                         case 32: launch_conv_bk<scalar_t, 32>(src_p, w_p, nbr, out, op); break;
                         default: launch_conv_bk<scalar_t, 16>(src_p, w_p, nbr, out, op); break;
                       }
                     }));
  return b == w.size(2) ? out : out.narrow(1, 0, w.size(2)).contiguous();
}

template <typename scalar_t, int TM, int TN>
at::Tensor launch_weight_grad(const at::Tensor& src, const at::Tensor& grad, const at::Tensor& nbr, ConvOp op) {
  const int64_t n = nbr.size(0), volume = nbr.size(1), a = src.size(1), b = grad.size(1);
  const int64_t tiles = (a / TM) * (b / TN);
  // About four blocks per SM over (row range, k, tile); each range at least 8 row steps long.
  const int64_t target_blocks = 4 * static_cast<int64_t>(current_device_info().sm_count);
  const int64_t max_splits = std::max<int64_t>(1, (n + 8 * kGradRows - 1) / (8 * kGradRows));
  const int64_t wanted = std::clamp<int64_t>((target_blocks + volume * tiles - 1) / (volume * tiles), 1, max_splits);
  const int64_t rows_per_split = ((n + wanted - 1) / wanted + kGradRows - 1) / kGradRows * kGradRows;
  const int64_t splits = (n + rows_per_split - 1) / rows_per_split;
  auto partial = at::empty({splits, volume, a, b}, src.options().dtype(at::kFloat));
  const dim3 grid(static_cast<unsigned>(splits), static_cast<unsigned>(volume), static_cast<unsigned>(tiles));
  cuda::launch_tiled(neighbor_weight_grad_kernel<scalar_t, TM, TN>, grid, GradTiling<TM, TN>::kThreads,
                     src.const_data_ptr<scalar_t>(), grad.const_data_ptr<scalar_t>(), nbr.const_data_ptr<int32_t>(),
                     partial.data_ptr<float>(), n, volume, a, b, rows_per_split, op);
  // A fixed-shape sum over the ranges: the same order every run.
  return (splits == 1 ? partial.squeeze(0) : partial.sum(0)).to(src.scalar_type());
}

template <typename scalar_t, int TM>
at::Tensor launch_weight_grad_tn(const at::Tensor& src, const at::Tensor& grad, const at::Tensor& nbr, ConvOp op) {
  switch (tile_side(grad.size(1))) {
    case 64: return launch_weight_grad<scalar_t, TM, 64>(src, grad, nbr, op);
    case 32: return launch_weight_grad<scalar_t, TM, 32>(src, grad, nbr, op);
    default: return launch_weight_grad<scalar_t, TM, 16>(src, grad, nbr, op);
  }
}

template <typename scalar_t>
at::Tensor launch_weight_grad_tiles(const at::Tensor& src, const at::Tensor& grad, const at::Tensor& nbr, ConvOp op) {
  switch (tile_side(src.size(1))) {
    case 64: return launch_weight_grad_tn<scalar_t, 64>(src, grad, nbr, op);
    case 32: return launch_weight_grad_tn<scalar_t, 32>(src, grad, nbr, op);
    default: return launch_weight_grad_tn<scalar_t, 16>(src, grad, nbr, op);
  }
}

at::Tensor neighbor_weight_grad_cuda(const at::Tensor& src, const at::Tensor& grad, const at::Tensor& nbr, ConvOp op) {
  const c10::cuda::CUDAGuard device_guard(src.device());
  const int64_t a = round_up16(src.size(1)), b = round_up16(grad.size(1));
  if (!tensor_cores_apply(src) || nbr.size(1) > 65535 || (a / 16) * (b / 16) > 65535) {
    return neighbor_weight_grad_by_chunks(src, grad, nbr, op, cuda_row_kernels());
  }
  const auto src_p = padded_operand(src, a);
  const auto grad_p = padded_operand(grad, b);
  auto grad_w = src.scalar_type() == at::kHalf ? launch_weight_grad_tiles<at::Half>(src_p, grad_p, nbr, op)
                                               : launch_weight_grad_tiles<at::BFloat16>(src_p, grad_p, nbr, op);
  if (a == src.size(1) && b == grad.size(1)) return grad_w;
  return grad_w.narrow(1, 0, src.size(1)).narrow(2, 0, grad.size(1)).contiguous();
}

const NeighborKernels kCudaNeighborKernels{&neighbor_conv_cuda, &neighbor_weight_grad_cuda};

at::Tensor submanifold_conv_cuda(const at::Tensor& feats, const at::Tensor& weight, const at::Tensor& nbr) {
  const c10::cuda::CUDAGuard device_guard(feats.device());
  return submanifold_conv_forward(feats, weight, nbr, kCudaNeighborKernels);
}

std::tuple<at::Tensor, at::Tensor> submanifold_conv_backward_cuda(const at::Tensor& grad_out, const at::Tensor& feats,
                                                                  const at::Tensor& weight, const at::Tensor& nbr,
                                                                  std::array<bool, 2> output_mask) {
  const c10::cuda::CUDAGuard device_guard(feats.device());
  return submanifold_conv_backward(grad_out, feats, weight, nbr, output_mask, kCudaNeighborKernels);
}

}  // namespace

TORCH_LIBRARY_IMPL(m3net, CUDA, m) {
  m.impl("submanifold_conv", &submanifold_conv_cuda);
  m.impl("_submanifold_conv_backward", &submanifold_conv_backward_cuda);
}

}  // namespace m3net
