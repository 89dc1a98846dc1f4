// CUDA kernels of the voxel-hashing family: a GPU hash table (atomicCAS, linear probing) for
// voxelize and hash_build/hash_query, and deterministic segment reductions (no float atomics).
#include <ATen/ATen.h>
#include <ATen/Dispatch.h>
#include <ATen/OpMathType.h>
#include <c10/cuda/CUDAException.h>
#include <c10/cuda/CUDAGuard.h>
#include <c10/cuda/CUDAStream.h>
#include <torch/library.h>

#include <cub/cub.cuh>

#include "m3net/checks.h"
#include "m3net/hash.h"
#include "segments.h"
#include "voxel.h"

namespace m3net {
namespace {

constexpr int kThreads = 256;
constexpr int kErrBatch = 1, kErrNonFinite = 2, kErrOverflow = 4, kErrDuplicate = 8;

inline int64_t blocks_for(int64_t n) { return std::max<int64_t>(1, (n + kThreads - 1) / kThreads); }

// Insert `key` into the table; returns true when this thread created the slot. `*slot_out` is the slot.
__device__ __forceinline__ bool table_insert(int64_t* keys, int64_t capacity, int64_t key, int64_t* slot_out) {
  const uint64_t mask = static_cast<uint64_t>(capacity - 1);
  uint64_t slot = hash_key(key) & mask;
  while (true) {
    const unsigned long long prev = atomicCAS(reinterpret_cast<unsigned long long*>(keys + slot),
                                              static_cast<unsigned long long>(kEmptyKey),
                                              static_cast<unsigned long long>(key));
    if (prev == static_cast<unsigned long long>(kEmptyKey) || static_cast<int64_t>(prev) == key) {
      *slot_out = static_cast<int64_t>(slot);
      return prev == static_cast<unsigned long long>(kEmptyKey);
    }
    slot = (slot + 1) & mask;
  }
}

__device__ __forceinline__ int64_t find_present_slot(const int64_t* keys, int64_t capacity, int64_t key) {
  const uint64_t mask = static_cast<uint64_t>(capacity - 1);
  uint64_t slot = hash_key(key) & mask;
  while (keys[slot] != key) slot = (slot + 1) & mask;  // only called for keys known to be present
  return static_cast<int64_t>(slot);
}

// Point -> packed voxel key, inserted into the table; new keys are appended to `unique_keys`.
template <typename scalar_t>
__global__ void voxel_keys_insert_kernel(const scalar_t* __restrict__ points, int64_t stride0, int64_t stride1,
                                         const int64_t* __restrict__ batch, const double* __restrict__ voxel_size,
                                         bool shared_size, int64_t num_samples, int64_t n,
                                         int64_t* __restrict__ point_keys, int64_t* __restrict__ table_keys,
                                         int64_t capacity, int64_t* __restrict__ unique_keys,
                                         int* __restrict__ status /* [0]=error bits, [1]=unique count */) {
  const int64_t i = blockIdx.x * static_cast<int64_t>(blockDim.x) + threadIdx.x;
  if (i >= n) return;
  const int64_t b = batch[i];
  if (b < 0 || b >= num_samples) {
    atomicOr(status, kErrBatch);
    point_keys[i] = kEmptyKey;
    return;
  }
  const double* vs = voxel_size + 3 * (shared_size ? 0 : b);
  int64_t cell[3];
  for (int d = 0; d < 3; ++d) {
    const double p = static_cast<double>(points[i * stride0 + d * stride1]);
    if (!isfinite(p)) {
      atomicOr(status, kErrNonFinite);
      point_keys[i] = kEmptyKey;
      return;
    }
    const double v = floor(p / vs[d]);
    if (!(v >= kCoordMin && v <= kCoordMax)) {
      atomicOr(status, kErrOverflow);
      point_keys[i] = kEmptyKey;
      return;
    }
    cell[d] = static_cast<int64_t>(v);
  }
  const int64_t key = pack_key(b, cell[0], cell[1], cell[2]);
  point_keys[i] = key;
  int64_t slot;
  if (table_insert(table_keys, capacity, key, &slot)) {
    unique_keys[atomicAdd(status + 1, 1)] = key;
  }
}

// Sorted unique key i -> voxel row i: record it in the table and decode its coordinates.
__global__ void voxel_assign_kernel(const int64_t* __restrict__ sorted_keys, int64_t m, int64_t* __restrict__ table_keys,
                                    int64_t* __restrict__ table_values, int64_t capacity, int32_t* __restrict__ coords) {
  const int64_t i = blockIdx.x * static_cast<int64_t>(blockDim.x) + threadIdx.x;
  if (i >= m) return;
  const int64_t key = sorted_keys[i];
  table_values[find_present_slot(table_keys, capacity, key)] = i;
  unpack_key(key, coords + 4 * i);
}

__global__ void voxel_map_points_kernel(const int64_t* __restrict__ point_keys, int64_t n, const int64_t* __restrict__ table_keys,
                                        const int64_t* __restrict__ table_values, int64_t capacity,
                                        int64_t* __restrict__ point2voxel, int64_t* __restrict__ counts) {
  const int64_t i = blockIdx.x * static_cast<int64_t>(blockDim.x) + threadIdx.x;
  if (i >= n) return;
  const int64_t v = table_values[find_present_slot(table_keys, capacity, point_keys[i])];
  point2voxel[i] = v;
  atomicAdd(reinterpret_cast<unsigned long long*>(counts + v), 1ULL);  // integer: order-independent
}

std::tuple<at::Tensor, at::Tensor, at::Tensor> voxelize_cuda(const at::Tensor& points, const at::Tensor& batch,
                                                             const at::Tensor& voxel_size) {
  check_voxelize_inputs(points, batch, voxel_size);
  check_voxel_size_values(voxel_size);
  c10::cuda::CUDAGuard guard(points.device());
  const int64_t n = points.size(0);
  const auto long_opts = points.options().dtype(at::kLong);
  if (n == 0) {
    return {at::empty({0, 4}, points.options().dtype(at::kInt)), at::empty({0}, long_opts), at::empty({0}, long_opts)};
  }
  auto stream = c10::cuda::getCurrentCUDAStream();
  const bool shared_size = voxel_size.size(0) == 1;
  const int64_t num_samples = shared_size ? kBatchMaxSamples : voxel_size.size(0);
  const auto vs = voxel_size.to(at::kDouble).contiguous();
  const int64_t capacity = table_capacity(n);
  auto table_keys = at::full({capacity}, kEmptyKey, long_opts);
  auto point_keys = at::empty({n}, long_opts);
  auto unique_keys = at::empty({n}, long_opts);
  auto status = at::zeros({2}, points.options().dtype(at::kInt));
  AT_DISPATCH_FLOATING_TYPES(points.scalar_type(), "voxelize_cuda", [&] {
    voxel_keys_insert_kernel<scalar_t><<<blocks_for(n), kThreads, 0, stream>>>(
        points.data_ptr<scalar_t>(), points.stride(0), points.stride(1), batch.contiguous().data_ptr<int64_t>(),
        vs.data_ptr<double>(), shared_size, num_samples, n, point_keys.data_ptr<int64_t>(),
        table_keys.data_ptr<int64_t>(), capacity, unique_keys.data_ptr<int64_t>(), status.data_ptr<int>());
    C10_CUDA_KERNEL_LAUNCH_CHECK();
  });
  const auto status_host = status.cpu();  // the one host sync: the output size is data-dependent
  const int errors = status_host.data_ptr<int>()[0];
  if (errors != 0) {
    voxelize_cpu(points.cpu(), batch.cpu(), voxel_size.cpu());  // raises with the first offending point
    TORCH_CHECK(false, "m3net.voxelize: invalid input flagged on the GPU (error bits ", errors, ")");
  }
  const int64_t m = status_host.data_ptr<int>()[1];

  // Sort the M unique keys (not the N point keys): packed keys order voxels by (b, x, y, z).
  auto sorted_keys = at::empty({m}, long_opts);
  size_t temp_bytes = 0;
  C10_CUDA_CHECK(cub::DeviceRadixSort::SortKeys(nullptr, temp_bytes, unique_keys.data_ptr<int64_t>(),
                                                sorted_keys.data_ptr<int64_t>(), static_cast<int>(m), 0, 63, stream));
  auto temp = at::empty({static_cast<int64_t>(temp_bytes)}, points.options().dtype(at::kByte));
  C10_CUDA_CHECK(cub::DeviceRadixSort::SortKeys(temp.data_ptr(), temp_bytes, unique_keys.data_ptr<int64_t>(),
                                                sorted_keys.data_ptr<int64_t>(), static_cast<int>(m), 0, 63, stream));

  auto table_values = at::empty({capacity}, long_opts);
  auto coords = at::empty({m, 4}, points.options().dtype(at::kInt));
  voxel_assign_kernel<<<blocks_for(m), kThreads, 0, stream>>>(sorted_keys.data_ptr<int64_t>(), m,
                                                              table_keys.data_ptr<int64_t>(), table_values.data_ptr<int64_t>(),
                                                              capacity, coords.data_ptr<int32_t>());
  C10_CUDA_KERNEL_LAUNCH_CHECK();
  auto point2voxel = at::empty({n}, long_opts);
  auto counts = at::zeros({m}, long_opts);
  voxel_map_points_kernel<<<blocks_for(n), kThreads, 0, stream>>>(point_keys.data_ptr<int64_t>(), n,
                                                                  table_keys.data_ptr<int64_t>(), table_values.data_ptr<int64_t>(),
                                                                  capacity, point2voxel.data_ptr<int64_t>(), counts.data_ptr<int64_t>());
  C10_CUDA_KERNEL_LAUNCH_CHECK();
  return {coords, point2voxel, counts};
}

struct DeviceCas {
  __device__ int64_t operator()(int64_t* addr, int64_t expected, int64_t desired) const {
    return static_cast<int64_t>(atomicCAS(reinterpret_cast<unsigned long long*>(addr),
                                          static_cast<unsigned long long>(expected),
                                          static_cast<unsigned long long>(desired)));
  }
};

__device__ __forceinline__ bool row_key(const int32_t* coords, int64_t r, int64_t* key) {
  const int32_t* row = coords + 4 * r;
  if (row[0] < 0 || row[0] > kBatchMax || !coord_in_range(row[1]) || !coord_in_range(row[2]) || !coord_in_range(row[3])) {
    return false;
  }
  *key = pack_key(row[0], row[1], row[2], row[3]);
  return true;
}

// Phase 1: keys only, ordered insertion (deterministic layout). Phase 2: values. Phase 3: verify
// that every row owns its slot (catches duplicates that raced past phase 1's check).
__global__ void hash_insert_kernel(const int32_t* __restrict__ coords, int64_t m, int64_t* __restrict__ keys,
                                   int64_t capacity, int* __restrict__ status) {
  const int64_t r = blockIdx.x * static_cast<int64_t>(blockDim.x) + threadIdx.x;
  if (r >= m) return;
  int64_t key;
  if (!row_key(coords, r, &key)) {
    atomicOr(status, kErrOverflow);
    return;
  }
  if (!table_insert_ordered(keys, capacity, key, DeviceCas{})) atomicOr(status, kErrDuplicate);
}

__global__ void hash_values_kernel(const int32_t* __restrict__ coords, int64_t m, const int64_t* __restrict__ keys,
                                   int64_t* __restrict__ values, int64_t capacity, bool verify, int* __restrict__ status) {
  const int64_t r = blockIdx.x * static_cast<int64_t>(blockDim.x) + threadIdx.x;
  if (r >= m) return;
  int64_t key;
  if (!row_key(coords, r, &key)) return;
  const int64_t slot = table_find_slot(keys, capacity, key);
  if (!verify) {
    values[slot] = r;
  } else if (values[slot] != r) {
    atomicOr(status, kErrDuplicate);
  }
}

std::tuple<at::Tensor, at::Tensor> hash_build_cuda(const at::Tensor& coords_in) {
  check_coords(coords_in, "m3net.hash_build", "coords");
  c10::cuda::CUDAGuard guard(coords_in.device());
  const auto coords = coords_in.contiguous();
  const int64_t m = coords.size(0);
  const int64_t capacity = table_capacity(m);
  const auto long_opts = coords.options().dtype(at::kLong);
  auto keys = at::full({capacity}, kEmptyKey, long_opts);
  auto values = at::full({capacity}, -1, long_opts);
  if (m == 0) return {keys, values};
  auto status = at::zeros({1}, coords.options().dtype(at::kInt));
  auto stream = c10::cuda::getCurrentCUDAStream();
  const int32_t* c = coords.data_ptr<int32_t>();
  hash_insert_kernel<<<blocks_for(m), kThreads, 0, stream>>>(c, m, keys.data_ptr<int64_t>(), capacity, status.data_ptr<int>());
  C10_CUDA_KERNEL_LAUNCH_CHECK();
  for (const bool verify : {false, true}) {
    hash_values_kernel<<<blocks_for(m), kThreads, 0, stream>>>(c, m, keys.data_ptr<int64_t>(), values.data_ptr<int64_t>(),
                                                               capacity, verify, status.data_ptr<int>());
    C10_CUDA_KERNEL_LAUNCH_CHECK();
  }
  if (status.item<int>() != 0) {
    hash_build_cpu(coords.cpu());  // raises naming the offending row
    TORCH_CHECK(false, "m3net.hash_build: invalid coordinates flagged on the GPU");
  }
  return {keys, values};
}

__global__ void hash_query_kernel(const int64_t* __restrict__ keys, const int64_t* __restrict__ values, int64_t capacity,
                                  const int32_t* __restrict__ coords, int64_t q, int64_t* __restrict__ out) {
  const int64_t r = blockIdx.x * static_cast<int64_t>(blockDim.x) + threadIdx.x;
  if (r >= q) return;
  const int32_t* row = coords + 4 * r;
  const bool valid = row[0] >= 0 && row[0] <= kBatchMax && coord_in_range(row[1]) && coord_in_range(row[2]) &&
                     coord_in_range(row[3]);
  out[r] = valid ? table_lookup(keys, values, capacity, pack_key(row[0], row[1], row[2], row[3])) : -1;
}

at::Tensor hash_query_cuda(const at::Tensor& keys, const at::Tensor& values, const at::Tensor& coords_in) {
  check_hash_query_inputs(keys, values, coords_in);
  const int64_t capacity = keys.size(0);
  c10::cuda::CUDAGuard guard(coords_in.device());
  const auto coords = coords_in.contiguous();
  const int64_t q = coords.size(0);
  auto out = at::empty({q}, coords.options().dtype(at::kLong));
  if (q == 0) return out;
  hash_query_kernel<<<blocks_for(q), kThreads, 0, c10::cuda::getCurrentCUDAStream()>>>(
      keys.contiguous().data_ptr<int64_t>(), values.contiguous().data_ptr<int64_t>(), capacity,
      coords.data_ptr<int32_t>(), q, out.data_ptr<int64_t>());
  C10_CUDA_KERNEL_LAUNCH_CHECK();
  return out;
}

// One thread per (segment, channel); consecutive threads read consecutive channels of a row.
template <typename scalar_t>
__global__ void segment_reduce_kernel(const scalar_t* __restrict__ src, const int64_t* __restrict__ order,
                                      const int64_t* __restrict__ offsets, int64_t segments, int64_t channels,
                                      int reduce, scalar_t* __restrict__ out, int64_t* __restrict__ argmax) {
  using acc_t = at::opmath_type<scalar_t>;
  const int64_t i = blockIdx.x * static_cast<int64_t>(blockDim.x) + threadIdx.x;
  if (i >= segments * channels) return;
  const int64_t seg = i / channels, ch = i % channels;
  const int64_t b = offsets[seg], e = offsets[seg + 1];
  if (b == e) return;  // outputs pre-zeroed, argmax pre-filled with -1
  if (reduce == static_cast<int>(Reduce::Max)) {
    int64_t best_row = order[b];
    acc_t best = static_cast<acc_t>(src[best_row * channels + ch]);
    for (int64_t k = b + 1; k < e; ++k) {
      const int64_t row = order[k];
      const acc_t v = static_cast<acc_t>(src[row * channels + ch]);
      if (v > best) {
        best = v;
        best_row = row;
      }
    }
    out[i] = static_cast<scalar_t>(best);
    argmax[i] = best_row;
  } else {
    acc_t acc = 0;
    for (int64_t k = b; k < e; ++k) acc += static_cast<acc_t>(src[order[k] * channels + ch]);
    if (reduce == static_cast<int>(Reduce::Mean)) acc /= static_cast<acc_t>(e - b);
    out[i] = static_cast<scalar_t>(acc);
  }
}

std::tuple<at::Tensor, at::Tensor> segment_reduce_cuda(const at::Tensor& src_in, const at::Tensor& index,
                                                       int64_t num_segments, c10::string_view reduce_name) {
  const Reduce reduce = parse_reduce(std::string(reduce_name));
  check_segment_reduce_inputs(src_in, index, num_segments);
  c10::cuda::CUDAGuard guard(src_in.device());
  const auto src = src_in.contiguous();
  const int64_t channels = src.size(1);
  auto out = at::zeros({num_segments, channels}, src.options());
  auto argmax = reduce == Reduce::Max ? at::full({num_segments, channels}, -1, index.options())
                                      : at::empty({0}, index.options());
  if (num_segments == 0 || src.size(0) == 0 || channels == 0) return {out, argmax};
  const auto layout = build_segment_layout(index, num_segments);
  const int64_t total = num_segments * channels;
  AT_DISPATCH_FLOATING_TYPES_AND2(at::kHalf, at::kBFloat16, src.scalar_type(), "segment_reduce_cuda", [&] {
    segment_reduce_kernel<scalar_t><<<blocks_for(total), kThreads, 0, c10::cuda::getCurrentCUDAStream()>>>(
        src.data_ptr<scalar_t>(), layout.order.data_ptr<int64_t>(), layout.offsets.data_ptr<int64_t>(), num_segments,
        channels, static_cast<int>(reduce), out.data_ptr<scalar_t>(),
        reduce == Reduce::Max ? argmax.data_ptr<int64_t>() : nullptr);
    C10_CUDA_KERNEL_LAUNCH_CHECK();
  });
  return {out, argmax};
}

template <typename scalar_t>
__global__ void gather_rows_kernel(const scalar_t* __restrict__ src, const int64_t* __restrict__ index, int64_t n,
                                   int64_t channels, scalar_t* __restrict__ out) {
  const int64_t i = blockIdx.x * static_cast<int64_t>(blockDim.x) + threadIdx.x;
  if (i >= n * channels) return;
  out[i] = src[index[i / channels] * channels + i % channels];
}

at::Tensor gather_rows_cuda(const at::Tensor& src_in, const at::Tensor& index_in) {
  check_gather_rows_inputs(src_in, index_in);
  c10::cuda::CUDAGuard guard(src_in.device());
  const auto src = src_in.contiguous();
  const auto index = index_in.contiguous();
  const int64_t n = index.size(0), channels = src.size(1);
  auto out = at::empty({n, channels}, src.options());
  if (n == 0 || channels == 0) return out;
  AT_DISPATCH_ALL_TYPES_AND3(at::kHalf, at::kBFloat16, at::kBool, src.scalar_type(), "gather_rows_cuda", [&] {
    gather_rows_kernel<scalar_t><<<blocks_for(n * channels), kThreads, 0, c10::cuda::getCurrentCUDAStream()>>>(
        src.data_ptr<scalar_t>(), index.data_ptr<int64_t>(), n, channels, out.data_ptr<scalar_t>());
    C10_CUDA_KERNEL_LAUNCH_CHECK();
  });
  return out;
}

template <typename scalar_t>
__global__ void segment_max_backward_kernel(const scalar_t* __restrict__ grad_out, const int64_t* __restrict__ argmax,
                                            int64_t total, int64_t channels, scalar_t* __restrict__ grad_src) {
  const int64_t i = blockIdx.x * static_cast<int64_t>(blockDim.x) + threadIdx.x;
  if (i >= total) return;
  const int64_t a = argmax[i];
  if (a >= 0) grad_src[a * channels + i % channels] = grad_out[i];
}

at::Tensor segment_max_backward_cuda(const at::Tensor& grad_out_in, const at::Tensor& argmax_in, int64_t num_rows) {
  TORCH_CHECK_VALUE(grad_out_in.sizes() == argmax_in.sizes(), "m3net._segment_max_backward: shape mismatch");
  c10::cuda::CUDAGuard guard(grad_out_in.device());
  const auto grad_out = grad_out_in.contiguous();
  const auto argmax = argmax_in.contiguous();
  const int64_t channels = grad_out.size(1), total = grad_out.numel();
  auto grad_src = at::zeros({num_rows, channels}, grad_out.options());
  if (total == 0) return grad_src;
  AT_DISPATCH_FLOATING_TYPES_AND2(at::kHalf, at::kBFloat16, grad_out.scalar_type(), "segment_max_backward_cuda", [&] {
    segment_max_backward_kernel<scalar_t><<<blocks_for(total), kThreads, 0, c10::cuda::getCurrentCUDAStream()>>>(
        grad_out.data_ptr<scalar_t>(), argmax.data_ptr<int64_t>(), total, channels, grad_src.data_ptr<scalar_t>());
    C10_CUDA_KERNEL_LAUNCH_CHECK();
  });
  return grad_src;
}

}  // namespace

TORCH_LIBRARY_IMPL(m3net, CUDA, m) {
  m.impl("voxelize", &voxelize_cuda);
  m.impl("hash_build", &hash_build_cuda);
  m.impl("hash_query", &hash_query_cuda);
  m.impl("segment_reduce", &segment_reduce_cuda);
  m.impl("gather_rows", &gather_rows_cuda);
  m.impl("_segment_max_backward", &segment_max_backward_cuda);
}

}  // namespace m3net
