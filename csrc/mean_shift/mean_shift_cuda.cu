// CUDA leaf kernels of the mean-shift pipeline (one thread per seed / centre / point, the same
// per-element code as the CPU kernels, see mean_shift.h) and the CUDA registration. The pipeline
// itself (binning, grids, sorting) is ATen code in mean_shift.cpp.
#include <ATen/ATen.h>
#include <c10/cuda/CUDAException.h>
#include <c10/cuda/CUDAGuard.h>
#include <c10/cuda/CUDAStream.h>
#include <torch/library.h>

#include <algorithm>
#include <cstdint>
#include <tuple>

#include "mean_shift.h"

namespace m3net {
namespace mean_shift {
namespace {

// Seeds are few (hundreds to thousands) and each walks long loops: small blocks spread them
// over more multiprocessors.
constexpr int kClimbThreads = 64;
constexpr int kThreads = 256;

inline int64_t blocks_for(int64_t n, int threads) { return std::max<int64_t>(1, (n + threads - 1) / threads); }

__global__ void climb_kernel(GridView g, double* __restrict__ modes, int64_t* __restrict__ intensity,
                             const int64_t* __restrict__ seed_sample, const double* __restrict__ cell,
                             const double* __restrict__ radius2, const double* __restrict__ stop, int64_t num_seeds,
                             int64_t max_iter) {
  const int64_t i = blockIdx.x * static_cast<int64_t>(blockDim.x) + threadIdx.x;
  if (i >= num_seeds) return;
  const int64_t s = seed_sample[i];
  double m[kMeanShiftMaxDims];
  for (int d = 0; d < g.dims; ++d) m[d] = modes[i * g.dims + d];
  intensity[i] = climb_seed(g, s, m, cell[s], radius2[s], stop[s], max_iter);
  for (int d = 0; d < g.dims; ++d) modes[i * g.dims + d] = m[d];
}

__global__ void suppress_kernel(GridView g, const double* __restrict__ centres, const int64_t* __restrict__ sample,
                                const int8_t* __restrict__ status, int8_t* __restrict__ next,
                                const double* __restrict__ cell, const double* __restrict__ radius2, int64_t num) {
  const int64_t i = blockIdx.x * static_cast<int64_t>(blockDim.x) + threadIdx.x;
  if (i >= num) return;
  const int64_t s = sample[i];
  next[i] = suppress_step(g, i, s, centres + i * g.dims, cell[s], radius2[s], status);
}

__global__ void assign_kernel(GridView g, const double* __restrict__ points, const int64_t* __restrict__ batch,
                              const double* __restrict__ centres, const int64_t* __restrict__ centre_ptr,
                              const double* __restrict__ cell, const double* __restrict__ radius2, bool cluster_all,
                              int64_t n, int64_t* __restrict__ labels) {
  const int64_t i = blockIdx.x * static_cast<int64_t>(blockDim.x) + threadIdx.x;
  if (i >= n) return;
  const int64_t s = batch[i];
  labels[i] = nearest_centre(g, s, points + i * g.dims, cell[s], radius2[s], centres, centre_ptr[s], centre_ptr[s + 1],
                             cluster_all);
}

std::tuple<at::Tensor, at::Tensor> climb_cuda(const Grid& grid, const at::Tensor& seeds, const at::Tensor& seed_sample,
                                              const at::Tensor& cell, const at::Tensor& radius2, const at::Tensor& stop,
                                              int64_t max_iter) {
  auto modes = seeds.clone();
  auto intensity = at::zeros({seeds.size(0)}, seed_sample.options());
  const int64_t num = seeds.size(0);
  if (num > 0) {
    auto stream = at::cuda::getCurrentCUDAStream();
    climb_kernel<<<blocks_for(num, kClimbThreads), kClimbThreads, 0, stream>>>(
        grid.view(), modes.data_ptr<double>(), intensity.data_ptr<int64_t>(), seed_sample.data_ptr<int64_t>(),
        cell.data_ptr<double>(), radius2.data_ptr<double>(), stop.data_ptr<double>(), num, max_iter);
    C10_CUDA_KERNEL_LAUNCH_CHECK();
  }
  return {modes, intensity};
}

at::Tensor suppress_round_cuda(const Grid& grid, const at::Tensor& centres, const at::Tensor& centre_sample,
                               const at::Tensor& status, const at::Tensor& cell, const at::Tensor& radius2) {
  auto next = at::empty_like(status);
  const int64_t num = centres.size(0);
  if (num > 0) {
    auto stream = at::cuda::getCurrentCUDAStream();
    suppress_kernel<<<blocks_for(num, kThreads), kThreads, 0, stream>>>(
        grid.view(), centres.data_ptr<double>(), centre_sample.data_ptr<int64_t>(), status.data_ptr<int8_t>(),
        next.data_ptr<int8_t>(), cell.data_ptr<double>(), radius2.data_ptr<double>(), num);
    C10_CUDA_KERNEL_LAUNCH_CHECK();
  }
  return next;
}

at::Tensor assign_cuda(const Grid& grid, const at::Tensor& centres, const at::Tensor& centre_ptr, const at::Tensor& points,
                       const at::Tensor& batch, const at::Tensor& cell, const at::Tensor& radius2, bool cluster_all) {
  const int64_t n = points.size(0);
  auto labels = at::empty({n}, batch.options());
  if (n > 0) {
    auto stream = at::cuda::getCurrentCUDAStream();
    assign_kernel<<<blocks_for(n, kThreads), kThreads, 0, stream>>>(
        grid.view(), points.data_ptr<double>(), batch.data_ptr<int64_t>(), centres.data_ptr<double>(),
        centre_ptr.data_ptr<int64_t>(), cell.data_ptr<double>(), radius2.data_ptr<double>(), cluster_all, n,
        labels.data_ptr<int64_t>());
    C10_CUDA_KERNEL_LAUNCH_CHECK();
  }
  return labels;
}

const MeanShiftKernels kCudaKernels{&climb_cuda, &suppress_round_cuda, &assign_cuda};

std::tuple<at::Tensor, at::Tensor, at::Tensor> mean_shift_cuda(const at::Tensor& points, const at::Tensor& batch,
                                                              const at::Tensor& bandwidth, int64_t min_bin_freq,
                                                              bool cluster_all, int64_t max_iter) {
  c10::cuda::CUDAGuard guard(points.device());
  return mean_shift_pipeline(points, batch, bandwidth, min_bin_freq, cluster_all, max_iter, kCudaKernels);
}

}  // namespace
}  // namespace mean_shift

TORCH_LIBRARY_IMPL(m3net, CUDA, m) { m.impl("mean_shift", &mean_shift::mean_shift_cuda); }

}  // namespace m3net
