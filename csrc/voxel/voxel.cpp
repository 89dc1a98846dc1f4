// CPU kernels of the voxel-hashing family, multi-threaded with at::parallel_for.
#include <ATen/ATen.h>
#include <ATen/OpMathType.h>
#include <ATen/Parallel.h>
#include <torch/library.h>

#include <atomic>
#include <cmath>
#include <cstring>
#include <algorithm>
#include <memory>
#include <vector>

#include "m3net/checks.h"
#include "m3net/hash.h"
#include "segments.h"
#include "voxel.h"

namespace m3net {
namespace {

// Lower an atomic "first offending index" to the smallest index seen by any thread.
void atomic_min(std::atomic<int64_t>& target, int64_t value) {
  int64_t prev = target.load(std::memory_order_relaxed);
  while (value < prev && !target.compare_exchange_weak(prev, value, std::memory_order_relaxed)) {
  }
}

// Run fn(chunk, begin, end) over `num_chunks` equal contiguous chunks of [0, n), in parallel.
// The chunking is fixed (unlike at::parallel_for's), so multi-pass algorithms can rely on it.
template <typename F>
void for_each_chunk(int64_t n, int64_t num_chunks, const F& fn) {
  const int64_t chunk = (n + num_chunks - 1) / num_chunks;
  at::parallel_for(0, num_chunks, 1, [&](int64_t cb, int64_t ce) {
    for (int64_t c = cb; c < ce; ++c) {
      const int64_t begin = std::min(n, c * chunk), end = std::min(n, begin + chunk);
      fn(c, begin, end);
    }
  });
}

int64_t pick_num_chunks(int64_t n) {
  constexpr int64_t kMinRowsPerChunk = 16384;
  return std::max<int64_t>(1, std::min<int64_t>(at::get_num_threads(), n / kMinRowsPerChunk));
}

template <typename scalar_t>
std::tuple<at::Tensor, at::Tensor, at::Tensor> voxelize_cpu_impl(const at::Tensor& points,
                                                                 const at::Tensor& batch,
                                                                 const at::Tensor& voxel_size) {
  const int64_t n = points.size(0);
  // One voxel_size row applies to every sample; otherwise row b belongs to sample b.
  const bool shared_size = voxel_size.size(0) == 1;
  const int64_t num_samples = shared_size ? kBatchMaxSamples : voxel_size.size(0);
  const auto vs = voxel_size.to(at::kDouble).contiguous();
  const double* vs_ptr = vs.data_ptr<double>();
  const auto pts = points.accessor<scalar_t, 2>();
  const auto bat = batch.accessor<int64_t, 1>();

  // Pass 1: integer voxel index of every point, with the first offending point per error kind.
  std::unique_ptr<int32_t[]> cell(new int32_t[3 * n]);
  std::unique_ptr<int64_t[]> sample(new int64_t[n]);
  std::atomic<int64_t> first_nonfinite{n}, first_overflow{n}, first_bad_batch{n};
  const int64_t num_chunks = pick_num_chunks(n);
  std::vector<int64_t> lo(num_chunks * 4, INT64_MAX), hi(num_chunks * 4, INT64_MIN);
  for_each_chunk(n, num_chunks, [&](int64_t c, int64_t begin, int64_t end) {
    int64_t* clo = lo.data() + 4 * c;
    int64_t* chi = hi.data() + 4 * c;
    for (int64_t i = begin; i < end; ++i) {
      const int64_t b = bat[i];
      if (b < 0 || b >= num_samples) {
        atomic_min(first_bad_batch, i);
        continue;
      }
      sample[i] = b;
      clo[0] = std::min(clo[0], b);
      chi[0] = std::max(chi[0], b);
      const double* row_size = vs_ptr + 3 * (shared_size ? 0 : b);
      for (int d = 0; d < 3; ++d) {
        const double p = static_cast<double>(pts[i][d]);
        // Division (not a reciprocal multiply) so the index equals floor(p / size) exactly. The one
        // range test also rejects NaN/inf; which of the two it was is sorted out off the hot path.
        const double q = p / row_size[d];
        if (!(q >= static_cast<double>(kCoordMin) && q < static_cast<double>(kCoordMax + 1))) {
          atomic_min(std::isfinite(p) ? first_overflow : first_nonfinite, i);
          break;
        }
        int64_t iv = static_cast<int64_t>(q);  // truncation, then fix up negatives: floor without libm
        iv -= static_cast<double>(iv) > q;
        cell[3 * i + d] = static_cast<int32_t>(iv);
        clo[d + 1] = std::min(clo[d + 1], iv);
        chi[d + 1] = std::max(chi[d + 1], iv);
      }
    }
  });
  constexpr const char* op = "m3net.voxelize";
  if (const int64_t i = first_bad_batch.load(); i < n) {
    TORCH_CHECK_VALUE(false, op, ": point ", i, " has batch index ", bat[i],
                      (shared_size ? " (valid: 0.." : " but voxel_size has one row per sample (valid: 0.."),
                      num_samples - 1, ")");
  }
  if (const int64_t i = first_nonfinite.load(); i < n) {
    TORCH_CHECK_VALUE(false, op, ": point ", i, " has a non-finite coordinate (",
                      static_cast<double>(pts[i][0]), ", ", static_cast<double>(pts[i][1]), ", ",
                      static_cast<double>(pts[i][2]), "); drop NaN/inf points before voxelizing");
  }
  if (const int64_t i = first_overflow.load(); i < n) {
    const int64_t b = shared_size ? 0 : bat[i];
    TORCH_CHECK_VALUE(false, op, ": point ", i, " at (", static_cast<double>(pts[i][0]), ", ",
                      static_cast<double>(pts[i][1]), ", ", static_cast<double>(pts[i][2]),
                      ") with voxel size (", vs_ptr[3 * b], ", ", vs_ptr[3 * b + 1], ", ",
                      vs_ptr[3 * b + 2], ") falls outside the voxel index range [", kCoordMin, ", ",
                      kCoordMax, "] per axis; crop the scan or use a larger voxel size");
  }

  // Pass 2: a dense mixed-radix key per point -- the same (b, x, y, z) order in as few bits as
  // the scan's extent needs -- and, per chunk, a histogram of the key's top digit.
  int64_t mn[4], range[4];
  for (int d = 0; d < 4; ++d) {
    int64_t l = INT64_MAX, h = INT64_MIN;
    for (int64_t c = 0; c < num_chunks; ++c) {
      l = std::min(l, lo[4 * c + d]);
      h = std::max(h, hi[4 * c + d]);
    }
    mn[d] = l;
    range[d] = h - l + 1;
  }
  const uint64_t total = static_cast<uint64_t>(range[0]) * range[1] * range[2] * range[3];
  int bits = 0;
  while (bits < 64 && (uint64_t(1) << bits) < total) ++bits;
  constexpr int kTopBits = 12;
  constexpr int64_t kBuckets = int64_t(1) << kTopBits;
  const int shift = std::max(0, bits - kTopBits);
  std::unique_ptr<uint64_t[]> keys(new uint64_t[n]);
  std::vector<int64_t> offset(num_chunks * kBuckets, 0);
  for_each_chunk(n, num_chunks, [&](int64_t c, int64_t begin, int64_t end) {
    int64_t* h = offset.data() + c * kBuckets;
    for (int64_t i = begin; i < end; ++i) {
      uint64_t k = static_cast<uint64_t>(sample[i] - mn[0]);
      for (int d = 0; d < 3; ++d) k = k * range[d + 1] + static_cast<uint64_t>(cell[3 * i + d] - mn[d + 1]);
      keys[i] = k;
      ++h[k >> shift];
    }
  });
  // Bucket start positions; chunk c's rows of bucket d follow chunk c-1's (a stable partition).
  std::vector<int64_t> bucket_begin(kBuckets + 1, 0);
  {
    int64_t running = 0;
    for (int64_t d = 0; d < kBuckets; ++d) {
      bucket_begin[d] = running;
      for (int64_t c = 0; c < num_chunks; ++c) {
        const int64_t count = offset[c * kBuckets + d];
        offset[c * kBuckets + d] = running;
        running += count;
      }
    }
    bucket_begin[kBuckets] = running;
  }

  // Pass 3: partition by top digit, then sort each (small, cache-resident) bucket on its own.
  struct KeyIndex {
    uint64_t key;
    uint32_t index;
  };
  std::unique_ptr<KeyIndex[]> sorted(new KeyIndex[n]);
  for_each_chunk(n, num_chunks, [&](int64_t c, int64_t begin, int64_t end) {
    int64_t* o = offset.data() + c * kBuckets;
    for (int64_t i = begin; i < end; ++i) sorted[o[keys[i] >> shift]++] = {keys[i], static_cast<uint32_t>(i)};
  });
  // Ties (points of one voxel) may land in any order: every output below is order-independent
  // within a voxel, so the result stays deterministic.
  std::vector<int64_t> bucket_voxels(kBuckets + 1, 0);
  at::parallel_for(0, kBuckets, 64, [&](int64_t db, int64_t de) {
    for (int64_t d = db; d < de; ++d) {
      KeyIndex* b = sorted.get() + bucket_begin[d];
      KeyIndex* e = sorted.get() + bucket_begin[d + 1];
      std::sort(b, e, [](const KeyIndex& x, const KeyIndex& y) { return x.key < y.key; });
      int64_t heads = 0;
      for (KeyIndex* it = b; it < e; ++it) heads += (it == b || it->key != (it - 1)->key);
      bucket_voxels[d + 1] = heads;
    }
  });
  for (int64_t d = 0; d < kBuckets; ++d) bucket_voxels[d + 1] += bucket_voxels[d];
  const int64_t m = bucket_voxels[kBuckets];

  // Pass 4: outputs. Voxel ids count distinct keys before a row (buckets never share a key).
  auto coords = at::empty({m, 4}, points.options().dtype(at::kInt));
  auto point2voxel = at::empty({n}, points.options().dtype(at::kLong));
  auto counts = at::empty({m}, points.options().dtype(at::kLong));
  int32_t* coords_ptr = coords.data_ptr<int32_t>();
  int64_t* p2v_ptr = point2voxel.data_ptr<int64_t>();
  int64_t* counts_ptr = counts.data_ptr<int64_t>();
  at::parallel_for(0, kBuckets, 64, [&](int64_t db, int64_t de) {
    for (int64_t d = db; d < de; ++d) {
      int64_t vid = bucket_voxels[d] - 1;
      const int64_t b = bucket_begin[d], e = bucket_begin[d + 1];
      for (int64_t i = b; i < e; ++i) {
        const uint32_t p = sorted[i].index;
        if (i == b || sorted[i].key != sorted[i - 1].key) {
          ++vid;
          coords_ptr[4 * vid] = static_cast<int32_t>(sample[p]);
          for (int d3 = 0; d3 < 3; ++d3) coords_ptr[4 * vid + 1 + d3] = cell[3 * p + d3];
          counts_ptr[vid] = 0;
        }
        ++counts_ptr[vid];
        p2v_ptr[p] = vid;
      }
    }
  });
  return {coords, point2voxel, counts};
}

}  // namespace

void check_voxel_size_values(const at::Tensor& voxel_size) {
  const auto vs = voxel_size.to(at::kCPU, at::kDouble).contiguous();
  const double* v = vs.data_ptr<double>();
  for (int64_t r = 0; r < vs.size(0); ++r) {
    for (int d = 0; d < 3; ++d) {
      TORCH_CHECK_VALUE(std::isfinite(v[3 * r + d]) && v[3 * r + d] > 0, "m3net.voxelize: voxel_size row ",
                        r, " is (", v[3 * r], ", ", v[3 * r + 1], ", ", v[3 * r + 2],
                        "); every entry must be a positive finite number");
    }
  }
}

std::tuple<at::Tensor, at::Tensor, at::Tensor> voxelize_cpu(const at::Tensor& points,
                                                            const at::Tensor& batch,
                                                            const at::Tensor& voxel_size) {
  check_voxelize_inputs(points, batch, voxel_size);
  check_voxel_size_values(voxel_size);
  TORCH_CHECK_VALUE(points.size(0) < (int64_t(1) << 32), "m3net.voxelize: at most 2^32 points");
  if (points.size(0) == 0) {
    return {at::empty({0, 4}, points.options().dtype(at::kInt)),
            at::empty({0}, points.options().dtype(at::kLong)),
            at::empty({0}, points.options().dtype(at::kLong))};
  }
  std::tuple<at::Tensor, at::Tensor, at::Tensor> out;
  AT_DISPATCH_FLOATING_TYPES(points.scalar_type(), "voxelize_cpu", [&] {
    out = voxelize_cpu_impl<scalar_t>(points, batch, voxel_size);
  });
  return out;
}

std::tuple<at::Tensor, at::Tensor> hash_build_cpu(const at::Tensor& coords_in) {
  constexpr const char* op = "m3net.hash_build";
  check_coords(coords_in, op, "coords");
  const auto coords = coords_in.contiguous();
  const int64_t m = coords.size(0);
  const int64_t capacity = table_capacity(m);
  auto keys = at::full({capacity}, kEmptyKey, coords.options().dtype(at::kLong));
  auto values = at::full({capacity}, -1, coords.options().dtype(at::kLong));
  int64_t* kp = keys.data_ptr<int64_t>();
  int64_t* vp = values.data_ptr<int64_t>();
  const int32_t* c = coords.data_ptr<int32_t>();
  std::atomic<int64_t> first_bad{m}, first_duplicate{m};
  auto cas = [](int64_t* addr, int64_t expected, int64_t desired) {
    __atomic_compare_exchange_n(addr, &expected, desired, false, __ATOMIC_RELAXED, __ATOMIC_RELAXED);
    return expected;  // the previous value, as CUDA's atomicCAS returns it
  };
  auto row_key = [&](int64_t r, int64_t* key) {
    const int32_t* row = c + 4 * r;
    if (row[0] < 0 || row[0] > kBatchMax || !coord_in_range(row[1]) || !coord_in_range(row[2]) || !coord_in_range(row[3])) {
      return false;
    }
    *key = pack_key(row[0], row[1], row[2], row[3]);
    return true;
  };
  // Ordered insertion makes the layout independent of thread timing (see hash.h); values go in a
  // second pass, and a third verifies each row owns its slot (duplicates that raced past pass 1).
  at::parallel_for(0, m, 4096, [&](int64_t begin, int64_t end) {
    for (int64_t r = begin; r < end; ++r) {
      int64_t key;
      if (!row_key(r, &key)) {
        atomic_min(first_bad, r);
      } else if (!table_insert_ordered(kp, capacity, key, cas)) {
        atomic_min(first_duplicate, r);
      }
    }
  });
  if (first_bad.load() == m) {
    for (const bool verify : {false, true}) {
      at::parallel_for(0, m, 4096, [&](int64_t begin, int64_t end) {
        for (int64_t r = begin; r < end; ++r) {
          int64_t key;
          row_key(r, &key);
          const int64_t slot = table_find_slot(kp, capacity, key);
          if (!verify) {
            vp[slot] = r;
          } else if (vp[slot] != r) {
            atomic_min(first_duplicate, r);
          }
        }
      });
    }
  }
  if (const int64_t r = first_bad.load(); r < m) {
    TORCH_CHECK_VALUE(false, op, ": row ", r, " (", c[4 * r], ", ", c[4 * r + 1], ", ", c[4 * r + 2],
                      ", ", c[4 * r + 3], ") is outside the key range (b in [0, ", kBatchMax,
                      "], x/y/z in [", kCoordMin, ", ", kCoordMax, "])");
  }
  if (const int64_t r = first_duplicate.load(); r < m) {
    TORCH_CHECK_VALUE(false, op, ": coordinate (", c[4 * r], ", ", c[4 * r + 1], ", ", c[4 * r + 2],
                      ", ", c[4 * r + 3], ") at row ", r, " appears more than once; rows must be unique");
  }
  return {keys, values};
}

at::Tensor hash_query_cpu(const at::Tensor& keys, const at::Tensor& values, const at::Tensor& coords_in) {
  constexpr const char* op = "m3net.hash_query";
  check_dtype(keys, at::kLong, op, "table_keys");
  check_dtype(values, at::kLong, op, "table_values");
  TORCH_CHECK_VALUE(keys.dim() == 1 && keys.sizes() == values.sizes(), op,
                    ": table_keys and table_values must be matching 1-D tensors");
  const int64_t capacity = keys.size(0);
  TORCH_CHECK_VALUE(capacity > 0 && (capacity & (capacity - 1)) == 0, op,
                    ": table capacity must be a power of two (build it with hash_build)");
  check_coords(coords_in, op, "coords");
  check_same_device(keys, coords_in, op, "table_keys", "coords");
  const auto coords = coords_in.contiguous();
  const auto kc = keys.contiguous(), vc = values.contiguous();
  const int64_t q = coords.size(0);
  auto out = at::empty({q}, coords.options().dtype(at::kLong));
  const int64_t* kp = kc.data_ptr<int64_t>();
  const int64_t* vp = vc.data_ptr<int64_t>();
  const int32_t* c = coords.data_ptr<int32_t>();
  int64_t* o = out.data_ptr<int64_t>();
  at::parallel_for(0, q, 4096, [&](int64_t begin, int64_t end) {
    for (int64_t r = begin; r < end; ++r) {
      const int32_t* row = c + 4 * r;
      const bool valid = row[0] >= 0 && row[0] <= kBatchMax && coord_in_range(row[1]) &&
                         coord_in_range(row[2]) && coord_in_range(row[3]);
      o[r] = valid ? table_lookup(kp, vp, capacity, pack_key(row[0], row[1], row[2], row[3])) : -1;
    }
  });
  return out;
}

std::tuple<at::Tensor, at::Tensor> segment_reduce_cpu(const at::Tensor& src_in, const at::Tensor& index,
                                                      int64_t num_segments, c10::string_view reduce_name) {
  const Reduce reduce = parse_reduce(std::string(reduce_name));
  check_segment_reduce_inputs(src_in, index, num_segments);
  const auto src = src_in.contiguous();
  const int64_t channels = src.size(1);
  auto out = at::zeros({num_segments, channels}, src.options());
  auto argmax = reduce == Reduce::Max ? at::full({num_segments, channels}, -1, index.options())
                                      : at::empty({0}, index.options());
  if (num_segments == 0 || src.size(0) == 0 || channels == 0) return {out, argmax};
  const auto layout = build_segment_layout(index, num_segments);
  const int64_t* order = layout.order.data_ptr<int64_t>();
  const int64_t* offsets = layout.offsets.data_ptr<int64_t>();
  AT_DISPATCH_FLOATING_TYPES_AND2(at::kHalf, at::kBFloat16, src.scalar_type(), "segment_reduce_cpu", [&] {
    using acc_t = at::opmath_type<scalar_t>;
    const scalar_t* s = src.data_ptr<scalar_t>();
    scalar_t* o = out.data_ptr<scalar_t>();
    int64_t* am = reduce == Reduce::Max ? argmax.data_ptr<int64_t>() : nullptr;
    at::parallel_for(0, num_segments, 256, [&](int64_t begin, int64_t end) {
      std::vector<acc_t> acc(channels);
      for (int64_t seg = begin; seg < end; ++seg) {
        const int64_t b = offsets[seg], e = offsets[seg + 1];
        if (b == e) continue;
        if (reduce == Reduce::Max) {
          int64_t* a = am + seg * channels;
          for (int64_t ch = 0; ch < channels; ++ch) {
            acc[ch] = static_cast<acc_t>(s[order[b] * channels + ch]);
            a[ch] = order[b];
          }
          for (int64_t k = b + 1; k < e; ++k) {
            const scalar_t* row = s + order[k] * channels;
            for (int64_t ch = 0; ch < channels; ++ch) {
              const acc_t v = static_cast<acc_t>(row[ch]);
              if (v > acc[ch]) {
                acc[ch] = v;
                a[ch] = order[k];
              }
            }
          }
        } else {
          std::fill(acc.begin(), acc.end(), acc_t(0));
          for (int64_t k = b; k < e; ++k) {
            const scalar_t* row = s + order[k] * channels;
            for (int64_t ch = 0; ch < channels; ++ch) acc[ch] += static_cast<acc_t>(row[ch]);
          }
          if (reduce == Reduce::Mean) {
            for (int64_t ch = 0; ch < channels; ++ch) acc[ch] /= static_cast<acc_t>(e - b);
          }
        }
        for (int64_t ch = 0; ch < channels; ++ch) o[seg * channels + ch] = static_cast<scalar_t>(acc[ch]);
      }
    });
  });
  return {out, argmax};
}

at::Tensor gather_rows_cpu(const at::Tensor& src_in, const at::Tensor& index) {
  check_gather_rows_inputs(src_in, index);
  const auto src = src_in.contiguous();
  const int64_t n = index.size(0), channels = src.size(1);
  auto out = at::empty({n, channels}, src.options());
  if (n == 0 || channels == 0) return out;
  const auto idx = index.contiguous();
  const int64_t* ip = idx.data_ptr<int64_t>();
  const int64_t row_bytes = channels * src.element_size();
  const char* s = static_cast<const char*>(src.const_data_ptr());
  char* o = static_cast<char*>(out.data_ptr());
  at::parallel_for(0, n, 2048, [&](int64_t begin, int64_t end) {
    for (int64_t i = begin; i < end; ++i) std::memcpy(o + i * row_bytes, s + ip[i] * row_bytes, row_bytes);
  });
  return out;
}

at::Tensor segment_max_backward_cpu(const at::Tensor& grad_out_in, const at::Tensor& argmax_in,
                                    int64_t num_rows) {
  const auto grad_out = grad_out_in.contiguous();
  const auto argmax = argmax_in.contiguous();
  TORCH_CHECK_VALUE(grad_out.sizes() == argmax.sizes(), "m3net._segment_max_backward: shape mismatch");
  const int64_t segments = grad_out.size(0), channels = grad_out.size(1);
  auto grad_src = at::zeros({num_rows, channels}, grad_out.options());
  const int64_t* a = argmax.data_ptr<int64_t>();
  AT_DISPATCH_FLOATING_TYPES_AND2(at::kHalf, at::kBFloat16, grad_out.scalar_type(), "segment_max_backward_cpu", [&] {
    const scalar_t* g = grad_out.data_ptr<scalar_t>();
    scalar_t* gs = grad_src.data_ptr<scalar_t>();
    // Every source row belongs to one segment, so no two (segment, channel) pairs write the same slot.
    at::parallel_for(0, segments * channels, 4096, [&](int64_t begin, int64_t end) {
      for (int64_t i = begin; i < end; ++i) {
        if (a[i] >= 0) gs[a[i] * channels + i % channels] = g[i];
      }
    });
  });
  return grad_src;
}

TORCH_LIBRARY_IMPL(m3net, CPU, m) {
  m.impl("voxelize", &voxelize_cpu);
  m.impl("hash_build", &hash_build_cpu);
  m.impl("hash_query", &hash_query_cpu);
  m.impl("segment_reduce", &segment_reduce_cpu);
  m.impl("gather_rows", &gather_rows_cpu);
  m.impl("_segment_max_backward", &segment_max_backward_cpu);
}

}  // namespace m3net
