// The one CUDA launch helper of the m3net kernels, and their device-side index check.
//
// launch(kernel, blocks, args...) runs kernel<<<blocks, kThreads>>> on the current stream and
// checks the launch (launch_tiled: any grid and block size); blocks_for(work) covers `work` items
// at kThreads per block (grid-stride kernels pass a cap). M3NET_DEVICE_CHECK(cond, msg) is the
// device half of checks.h's value checks: it traps the kernel with `msg` (Python then raises
// "CUDA error: device-side assert triggered"); set M3NET_CHECK_INDICES=1 for the host-side check
// that names the offending entry.
#pragma once

#include <c10/cuda/CUDAException.h>
#include <c10/cuda/CUDAStream.h>
#include <c10/macros/Macros.h>

#include <algorithm>
#include <cstdint>
#include <utility>

#define M3NET_DEVICE_CHECK(cond, msg) \
  CUDA_KERNEL_ASSERT_MSG(cond, msg " (run with M3NET_CHECK_INDICES=1 for a host-side check naming the entry)")

namespace m3net {
namespace cuda {

constexpr int kThreads = 256;

inline unsigned blocks_for(int64_t work, int64_t max_blocks = (int64_t(1) << 31) - 1) {
  return static_cast<unsigned>(std::clamp<int64_t>((work + kThreads - 1) / kThreads, 1, max_blocks));
}

template <typename... KernelArgs, typename... Args>
void launch(void (*kernel)(KernelArgs...), unsigned blocks, Args&&... args) {
  kernel<<<blocks, kThreads, 0, c10::cuda::getCurrentCUDAStream()>>>(std::forward<Args>(args)...);
  C10_CUDA_KERNEL_LAUNCH_CHECK();
}

// The same for kernels with their own grid shape and block size (tiled kernels).
template <typename... KernelArgs, typename... Args>
void launch_tiled(void (*kernel)(KernelArgs...), dim3 grid, unsigned threads, Args&&... args) {
  kernel<<<grid, threads, 0, c10::cuda::getCurrentCUDAStream()>>>(std::forward<Args>(args)...);
  C10_CUDA_KERNEL_LAUNCH_CHECK();
}

}  // namespace cuda
}  // namespace m3net
