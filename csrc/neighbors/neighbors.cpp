// Neighbour queries: the knn_query pipeline (device-agnostic ATen around two leaf
// kernels, see neighbors.h), the CPU leaf kernels (at::parallel_for) and the CPU registration.
#include <ATen/ATen.h>
#include <ATen/Dispatch.h>
#include <ATen/Parallel.h>
#include <torch/library.h>

#include <cstring>

#include "neighbors.h"

namespace m3net {

std::tuple<at::Tensor, at::Tensor> knn_query_pipeline(const at::Tensor& points, const at::Tensor& batch, int64_t k,
                                                      const KnnKernels& kernels) {
  check_knn_query_inputs(points, batch, k);
  const int64_t n = points.size(0);
  auto index = at::empty({n, k}, batch.options());
  auto distance = at::empty({n, k}, points.options());
  if (n == 0) return {index, distance};
  const auto xyz = points.narrow(1, 0, 3);
  const int64_t samples = batch.max().item<int64_t>() + 1;
  // Each sample's bounding cube: origin = its minimum corner, finest cell = longest side / 2^16.
  const auto xyz64 = xyz.to(at::kDouble);
  const auto rows = batch.view({n, 1}).expand({n, 3});
  auto origin = at::full({samples, 3}, INFINITY, xyz64.options()).scatter_reduce_(0, rows, xyz64, "amin");
  auto corner = at::full({samples, 3}, -INFINITY, xyz64.options()).scatter_reduce_(0, rows, xyz64, "amax");
  auto extent = (corner - origin).amax(1);
  // Empty samples (inf - inf) and single-position samples (0) get any positive cell.
  auto cell = at::where(extent.isfinite().logical_and(extent.gt(0)),
                        extent / static_cast<double>(int64_t(1) << kKnnGridBits), at::ones_like(extent));
  origin = at::where(origin.isfinite(), origin, at::zeros_like(origin)).contiguous();
  cell = cell.contiguous();

  const auto keys = kernels.encode(xyz, batch, origin, cell);
  auto [sorted_keys, order] = at::sort(keys, /*stable=*/true, /*dim=*/0, /*descending=*/false);
  // Sorted position where each sample starts (keys are b << 48 | morton), then N.
  const auto sample_keys = at::arange(samples, batch.options()).mul_(int64_t(1) << 48);
  const auto offsets = at::cat({at::searchsorted(sorted_keys, sample_keys), at::full({1}, n, batch.options())});
  const auto sorted_points = xyz.index_select(0, order).contiguous();
  kernels.search(sorted_points, sorted_keys, order, offsets, origin, cell, k, index, distance);
  return {index, distance};
}

// ---- CPU leaf kernels ------------------------------------------------------------------------
namespace {

at::Tensor knn_encode_cpu(const at::Tensor& xyz, const at::Tensor& batch_in, const at::Tensor& origin_in,
                          const at::Tensor& cell_in) {
  const int64_t n = xyz.size(0);
  auto keys = at::empty({n}, batch_in.options());
  const auto batch = batch_in.contiguous();
  const double* origin = origin_in.data_ptr<double>();
  const double* cell = cell_in.data_ptr<double>();
  const int64_t* bp = batch.data_ptr<int64_t>();
  int64_t* kp = keys.data_ptr<int64_t>();
  const int64_t s0 = xyz.stride(0), s1 = xyz.stride(1);
  AT_DISPATCH_FLOATING_TYPES(xyz.scalar_type(), "knn_encode_cpu", [&] {
    const scalar_t* p = xyz.const_data_ptr<scalar_t>();
    at::parallel_for(0, n, 4096, [&](int64_t begin, int64_t end) {
      for (int64_t i = begin; i < end; ++i) {
        const int64_t b = bp[i];
        int64_t c[3];
        for (int a = 0; a < 3; ++a) {
          c[a] = knn_quantize(static_cast<double>(p[i * s0 + a * s1]), origin[3 * b + a], cell[b]);
        }
        kp[i] = (b << 48) | morton3(c[0], c[1], c[2]);
      }
    });
  });
  return keys;
}

template <typename scalar_t, int kCapacity>
void knn_search_cpu_impl(const KnnBatchView<scalar_t>& view, int64_t n, int64_t k, int64_t* index,
                         scalar_t* distance) {
  at::parallel_for(0, n, 256, [&](int64_t begin, int64_t end) {
    KnnHeap<kCapacity> heap;
    for (int64_t i = begin; i < end; ++i) {
      knn_search(view, i, static_cast<int>(k), heap);
      const int64_t row = view.order[i];
      for (int64_t s = 0; s < k; ++s) {
        const bool found = heap.index[s] != INT64_MAX;
        index[row * k + s] = found ? heap.index[s] : -1;
        distance[row * k + s] = static_cast<scalar_t>(found ? std::sqrt(heap.dist[s]) : INFINITY);
      }
    }
  });
}

void knn_search_cpu(const at::Tensor& sorted_points, const at::Tensor& sorted_keys, const at::Tensor& order,
                    const at::Tensor& offsets, const at::Tensor& origin, const at::Tensor& cell, int64_t k,
                    at::Tensor& index, at::Tensor& distance) {
  const int64_t n = sorted_points.size(0);
  AT_DISPATCH_FLOATING_TYPES(sorted_points.scalar_type(), "knn_search_cpu", [&] {
    const KnnBatchView<scalar_t> view{sorted_points.const_data_ptr<scalar_t>(), sorted_keys.const_data_ptr<int64_t>(),
                                      order.const_data_ptr<int64_t>(), offsets.const_data_ptr<int64_t>(),
                                      origin.const_data_ptr<double>(), cell.const_data_ptr<double>()};
    int64_t* ip = index.data_ptr<int64_t>();
    scalar_t* dp = distance.data_ptr<scalar_t>();
    switch (knn_heap_capacity(k)) {
      case 8: knn_search_cpu_impl<scalar_t, 8>(view, n, k, ip, dp); break;
      case 16: knn_search_cpu_impl<scalar_t, 16>(view, n, k, ip, dp); break;
      case 32: knn_search_cpu_impl<scalar_t, 32>(view, n, k, ip, dp); break;
      default: knn_search_cpu_impl<scalar_t, 64>(view, n, k, ip, dp); break;
    }
  });
}

const KnnKernels kCpuKnnKernels{&knn_encode_cpu, &knn_search_cpu};

std::tuple<at::Tensor, at::Tensor> knn_query_cpu(const at::Tensor& points, const at::Tensor& batch, int64_t k) {
  return knn_query_pipeline(points, batch, k, kCpuKnnKernels);
}

at::Tensor gather_neighbors_cpu(const at::Tensor& src_in, const at::Tensor& index_in) {
  check_gather_neighbors_inputs(src_in, index_in);
  const auto src = src_in.contiguous();
  const auto index = index_in.contiguous();
  const int64_t rows = index.numel(), channels = src.size(1);
  auto out = at::empty({index.size(0), index.size(1), channels}, src.options());
  if (rows == 0 || channels == 0) return out;
  const int64_t row_bytes = channels * src.element_size();
  const int64_t* ip = index.const_data_ptr<int64_t>();
  const char* s = static_cast<const char*>(src.const_data_ptr());
  char* o = static_cast<char*>(out.data_ptr());
  at::parallel_for(0, rows, 2048, [&](int64_t begin, int64_t end) {
    for (int64_t r = begin; r < end; ++r) {
      if (ip[r] >= 0) {
        std::memcpy(o + r * row_bytes, s + ip[r] * row_bytes, row_bytes);
      } else {
        std::memset(o + r * row_bytes, 0, row_bytes);
      }
    }
  });
  return out;
}

}  // namespace

TORCH_LIBRARY_IMPL(m3net, CPU, m) {
  m.impl("knn_query", &knn_query_cpu);
  m.impl("gather_neighbors", &gather_neighbors_cpu);
}

}  // namespace m3net
