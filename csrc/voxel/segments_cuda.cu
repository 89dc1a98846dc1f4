// CUDA point <-> voxel transfer: deterministic segment reductions (one thread per (segment,
// channel), rows in a fixed order, no float atomics), their max backward, and row gathers. Index
// values are bound-checked inside the kernels (see m3net/checks.h).
#include <ATen/ATen.h>
#include <ATen/Dispatch.h>
#include <ATen/OpMathType.h>
#include <c10/cuda/CUDAGuard.h>
#include <torch/library.h>

#include <optional>

#include "m3net/checks.h"
#include "m3net/cuda_launch.cuh"
#include "segments.h"

namespace m3net {
namespace {

template <typename acc_t>
__device__ __forceinline__ bool is_nan(acc_t v) {
  return v != v;
}

// One thread per (segment, channel); consecutive threads read consecutive channels of a row.
// The grouping (built here or given) is checked as it is read: segment ranges inside the rows,
// and (by the channel-0 thread) every listed row really belongs to its segment.
template <typename scalar_t>
__global__ void segment_reduce_kernel(const scalar_t* __restrict__ src, const int64_t* __restrict__ index,
                                      const int64_t* __restrict__ order, const int64_t* __restrict__ offsets,
                                      int64_t rows, int64_t segments, int64_t channels, int reduce,
                                      scalar_t* __restrict__ out, int64_t* __restrict__ argmax) {
  using acc_t = at::opmath_type<scalar_t>;
  const int64_t i = blockIdx.x * static_cast<int64_t>(blockDim.x) + threadIdx.x;
  if (i == 0) {
    M3NET_DEVICE_CHECK(offsets[0] == 0 && offsets[segments] == rows,
                       "m3net.segment_reduce: `index` has values outside [0, num_segments) or the grouping misses rows");
  }
  if (i >= segments * channels) return;
  const int64_t seg = i / channels, ch = i % channels;
  const int64_t b = offsets[seg], e = offsets[seg + 1];
  M3NET_DEVICE_CHECK(0 <= b && b <= e && e <= rows, "m3net.segment_reduce: `offsets` range outside the rows");
  if (b == e) return;  // outputs pre-zeroed, argmax pre-filled with -1
  auto row_at = [&](int64_t k) {
    const int64_t row = order[k];
    M3NET_DEVICE_CHECK(row >= 0 && row < rows && (ch != 0 || index[row] == seg),
                       "m3net.segment_reduce: the grouping does not describe `index`");
    return row;
  };
  if (reduce == static_cast<int>(Reduce::Max)) {
    // The first maximum in row order; a NaN is the maximum and the first NaN its argmax (as CPU).
    int64_t best_row = row_at(b);
    acc_t best = static_cast<acc_t>(src[best_row * channels + ch]);
    for (int64_t k = b + 1; k < e; ++k) {
      const int64_t row = row_at(k);
      const acc_t v = static_cast<acc_t>(src[row * channels + ch]);
      if ((v > best || is_nan(v)) && !is_nan(best)) {
        best = v;
        best_row = row;
      }
    }
    out[i] = static_cast<scalar_t>(best);
    argmax[i] = best_row;
  } else {
    acc_t acc = 0;
    for (int64_t k = b; k < e; ++k) acc += static_cast<acc_t>(src[row_at(k) * channels + ch]);
    if (reduce == static_cast<int>(Reduce::Mean)) acc /= static_cast<acc_t>(e - b);
    out[i] = static_cast<scalar_t>(acc);
  }
}

std::tuple<at::Tensor, at::Tensor> segment_reduce_cuda(const at::Tensor& src_in, const at::Tensor& index_in,
                                                       int64_t num_segments, c10::string_view reduce_name,
                                                       const std::optional<at::Tensor>& order_in,
                                                       const std::optional<at::Tensor>& offsets_in) {
  const Reduce reduce = parse_reduce(std::string(reduce_name));
  const bool grouped = check_segment_reduce_inputs(src_in, index_in, num_segments, order_in, offsets_in);
  const auto index = index_in.contiguous();
  c10::cuda::CUDAGuard guard(src_in.device());
  const auto src = src_in.contiguous();
  const int64_t channels = src.size(1);
  auto out = at::zeros({num_segments, channels}, src.options());
  auto argmax = reduce == Reduce::Max ? at::full({num_segments, channels}, -1, index.options())
                                      : at::empty({0}, index.options());
  if (num_segments == 0 || src.size(0) == 0 || channels == 0) return {out, argmax};
  const auto layout = grouped ? SegmentLayout{order_in->contiguous(), offsets_in->contiguous()}
                              : build_segment_layout(index, num_segments);
  const int64_t total = num_segments * channels;
  AT_DISPATCH_FLOATING_TYPES_AND2(at::kHalf, at::kBFloat16, src.scalar_type(), "segment_reduce_cuda", [&] {
    cuda::launch(segment_reduce_kernel<scalar_t>, cuda::blocks_for(total), src.data_ptr<scalar_t>(),
                 index.data_ptr<int64_t>(), layout.order.data_ptr<int64_t>(), layout.offsets.data_ptr<int64_t>(), src.size(0), num_segments,
                 channels, static_cast<int>(reduce), out.data_ptr<scalar_t>(),
                 reduce == Reduce::Max ? argmax.data_ptr<int64_t>() : nullptr);
  });
  return {out, argmax};
}

template <typename scalar_t>
__global__ void gather_rows_kernel(const scalar_t* __restrict__ src, const int64_t* __restrict__ index, int64_t n,
                                   int64_t num_src, int64_t channels, scalar_t* __restrict__ out) {
  const int64_t i = blockIdx.x * static_cast<int64_t>(blockDim.x) + threadIdx.x;
  if (i >= n * channels) return;
  const int64_t row = index[i / channels];
  M3NET_DEVICE_CHECK(row >= 0 && row < num_src, "m3net.gather_rows: `index` value outside [0, src.size(0))");
  out[i] = src[row * channels + i % channels];
}

// order/offsets are only the grouping of `index` for the backward pass (a segment sum).
at::Tensor gather_rows_cuda(const at::Tensor& src_in, const at::Tensor& index_in, const std::optional<at::Tensor>&,
                            const std::optional<at::Tensor>&) {
  check_gather_rows_inputs(src_in, index_in);
  c10::cuda::CUDAGuard guard(src_in.device());
  const auto src = src_in.contiguous();
  const auto index = index_in.contiguous();
  const int64_t n = index.size(0), channels = src.size(1);
  auto out = at::empty({n, channels}, src.options());
  if (n == 0 || channels == 0) return out;
  AT_DISPATCH_ALL_TYPES_AND3(at::kHalf, at::kBFloat16, at::kBool, src.scalar_type(), "gather_rows_cuda", [&] {
    cuda::launch(gather_rows_kernel<scalar_t>, cuda::blocks_for(n * channels), src.data_ptr<scalar_t>(),
                 index.data_ptr<int64_t>(), n, src.size(0), channels, out.data_ptr<scalar_t>());
  });
  return out;
}

// grad_src[argmax[i], c] = grad_out[i]: segment_reduce's argmax names each (row, channel) at most
// once, so plain stores do not race; other tables race but stay inside grad_src.
template <typename scalar_t>
__global__ void segment_max_backward_kernel(const scalar_t* __restrict__ grad_out, const int64_t* __restrict__ argmax,
                                            int64_t total, int64_t channels, int64_t num_rows,
                                            scalar_t* __restrict__ grad_src) {
  const int64_t i = blockIdx.x * static_cast<int64_t>(blockDim.x) + threadIdx.x;
  if (i >= total) return;
  const int64_t a = argmax[i];
  M3NET_DEVICE_CHECK(a >= -1 && a < num_rows, "m3net._segment_max_backward: `argmax` value outside [-1, num_rows)");
  if (a >= 0) grad_src[a * channels + i % channels] = grad_out[i];
}

at::Tensor segment_max_backward_cuda(const at::Tensor& grad_out_in, const at::Tensor& argmax_in, int64_t num_rows) {
  check_segment_max_backward_inputs(grad_out_in, argmax_in, num_rows);
  c10::cuda::CUDAGuard guard(grad_out_in.device());
  const auto grad_out = grad_out_in.contiguous();
  const auto argmax = argmax_in.contiguous();
  const int64_t channels = grad_out.size(1), total = grad_out.numel();
  auto grad_src = at::zeros({num_rows, channels}, grad_out.options());
  if (total == 0) return grad_src;
  AT_DISPATCH_FLOATING_TYPES_AND2(at::kHalf, at::kBFloat16, grad_out.scalar_type(), "segment_max_backward_cuda", [&] {
    cuda::launch(segment_max_backward_kernel<scalar_t>, cuda::blocks_for(total), grad_out.data_ptr<scalar_t>(),
                 argmax.data_ptr<int64_t>(), total, channels, num_rows, grad_src.data_ptr<scalar_t>());
  });
  return grad_src;
}

}  // namespace

TORCH_LIBRARY_IMPL(m3net, CUDA, m) {
  m.impl("segment_reduce", &segment_reduce_cuda);
  m.impl("gather_rows", &gather_rows_cuda);
  m.impl("_segment_max_backward", &segment_max_backward_cuda);
}

}  // namespace m3net
