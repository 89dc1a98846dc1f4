// Neighbour queries shared by the CPU and CUDA backends: exact k-nearest neighbours within each
// sample of a batch (knn_query) and the gather of neighbour rows (gather_neighbors).
//
// knn_query is a sorted-cell (linear octree) search. Every sample is quantised onto its own
// 2^16-per-axis grid spanning its bounding cube; each point gets the key (b << 48 | morton(qx, qy,
// qz)) and the points are sorted by key once. A cell of octree level l (cell edge c0 * 2^l, l = 0..16)
// is then a contiguous run of the sorted keys, found by binary search: no hash table, no per-level
// structure. Per query:
//   1. the lowest level l whose cell around the query holds >= k points (binary search over l);
//   2. scan that cell: the k-th distance R found there bounds the answer;
//   3. scan every other level-l cell that the ball of radius R can reach (at most 4 per axis, since R
//      is below the cell diagonal), skipping cells whose box lies farther than the current R.
// Exact: every point within the final k-th distance lies in a scanned cell (boxes are widened by one
// finest cell, c0, against rounding). A sample of at most k points is scanned whole. Neither a
// fixed radius nor a density assumption is involved, so near-sensor and far-field points of a LiDAR
// scan, isolated outliers and tiny samples all get exact answers.
//
// Cost: a query scans its cell and the few cells around it, so it grows with the local density, not
// with the sample size. The finest cell is the sample's longest side / 2^16 (1.5 mm for a 100 m scan):
// points closer than that share a cell and are told apart by a scan, so a cluster of m coincident
// points costs O(m^2), and one far outlier (a 10 km extent) coarsens the grid for its whole sample.
//
// Ties are broken by the original point index: neighbours are ordered by (squared distance, index).
// Squared distances are (dx^2 + dy^2) + dz^2 in double with dx = p_j - p_i rounded in the input
// dtype; for float32 input the squares are exact in double, so the result does not depend on FMA
// contraction and the CPU, the CUDA kernel and the plain-torch reference agree bit for bit.
#pragma once

#include <ATen/ATen.h>
#include <c10/util/Exception.h>

#include <cmath>
#include <cstdint>

#include "m3net/checks.h"
#include "m3net/hash.h"

namespace m3net {

constexpr int kKnnGridBits = 16;                 // quantisation bits per axis
constexpr int kKnnLevels = kKnnGridBits + 1;     // octree levels 0 (finest) .. 16 (the whole sample)
constexpr int64_t kKnnMortonMask = (int64_t(1) << (3 * kKnnGridBits)) - 1;

// ---- per-point keys (host + device) -----------------------------------------------------------

M3NET_HD int64_t morton3(int64_t x, int64_t y, int64_t z) {
  return static_cast<int64_t>((spread_bits_by_3(static_cast<uint64_t>(x)) << 2) |
                              (spread_bits_by_3(static_cast<uint64_t>(y)) << 1) |
                              spread_bits_by_3(static_cast<uint64_t>(z)));
}

// Finest-grid cell of coordinate p on one axis of a sample with origin lo and cell edge c0.
M3NET_HD int64_t knn_quantize(double p, double lo, double c0) {
  const double q = floor((p - lo) / c0);
  const double top = static_cast<double>((int64_t(1) << kKnnGridBits) - 1);
  return static_cast<int64_t>(q < 0.0 ? 0.0 : (q > top ? top : q));
}

// ---- the per-query search (host + device) ------------------------------------------------------

// Squared distance between float32/float64 points, as described in the file comment.
template <typename scalar_t>
M3NET_HD double knn_squared_distance(const scalar_t* a, const scalar_t* b) {
#if defined(__CUDA_ARCH__)
  const double dx = static_cast<double>(a[0] - b[0]), dy = static_cast<double>(a[1] - b[1]),
               dz = static_cast<double>(a[2] - b[2]);
  return __dadd_rn(__dadd_rn(__dmul_rn(dx, dx), __dmul_rn(dy, dy)), __dmul_rn(dz, dz));
#else
  const double dx = static_cast<double>(a[0] - b[0]), dy = static_cast<double>(a[1] - b[1]),
               dz = static_cast<double>(a[2] - b[2]);
  return (dx * dx + dy * dy) + dz * dz;
#endif
}

// The k best (squared distance, original index) pairs so far, ascending; unused slots hold
// (+inf, INT64_MAX). kCapacity >= k is a compile-time bound so the arrays stay on the stack.
template <int kCapacity>
struct KnnHeap {
  double dist[kCapacity];
  int64_t index[kCapacity];
  int k;

  M3NET_HD void reset(int k_) {
    k = k_;
    for (int s = 0; s < k; ++s) {
      dist[s] = INFINITY;
      index[s] = INT64_MAX;
    }
  }
  M3NET_HD double worst() const { return dist[k - 1]; }
  M3NET_HD bool better(double d, int64_t j, int s) const {
    return d < dist[s] || (d == dist[s] && j < index[s]);
  }
  M3NET_HD void offer(double d, int64_t j) {
    if (!better(d, j, k - 1)) return;
    int s = k - 1;
    while (s > 0 && better(d, j, s - 1)) {
      dist[s] = dist[s - 1];
      index[s] = index[s - 1];
      --s;
    }
    dist[s] = d;
    index[s] = j;
  }
};

// First position in [begin, end) of the sorted keys whose key is >= key.
M3NET_HD int64_t knn_lower_bound(const int64_t* keys, int64_t begin, int64_t end, int64_t key) {
  while (begin < end) {
    const int64_t mid = begin + (end - begin) / 2;
    if (keys[mid] < key) {
      begin = mid + 1;
    } else {
      end = mid;
    }
  }
  return begin;
}

// knn_lower_bound within [begin, end), galloping outwards from `hint` first: the cells a query
// looks up are usually close to it in key order, so this costs O(log distance), not O(log n).
M3NET_HD int64_t knn_lower_bound_near(const int64_t* keys, int64_t begin, int64_t end, int64_t hint, int64_t key) {
  if (hint < begin) hint = begin;
  if (hint >= end) hint = end - 1;
  if (begin >= end) return begin;
  if (keys[hint] < key) {  // the answer is right of hint
    int64_t lo = hint + 1, step = 1;
    while (lo + step <= end && keys[lo + step - 1] < key) {
      lo += step;
      step <<= 1;
    }
    return knn_lower_bound(keys, lo, lo + step <= end ? lo + step : end, key);
  }
  int64_t hi = hint, step = 1;  // keys[hint] >= key: the answer is at or left of hint
  while (hi - step >= begin && keys[hi - step] >= key) {
    hi -= step;
    step <<= 1;
  }
  return knn_lower_bound(keys, hi - step >= begin ? hi - step : begin, hi, key);
}

// What one query needs to know about the sorted batch.
template <typename scalar_t>
struct KnnBatchView {
  const scalar_t* points;    // [N, 3] in key order
  const int64_t* keys;       // [N] sorted (b << 48 | morton)
  const int64_t* order;      // [N] original index of each sorted position
  const int64_t* offsets;    // [B + 1] sorted positions of each sample
  const double* origin;      // [B, 3] per-sample minimum corner
  const double* cell;        // [B] finest cell edge c0 per sample
};

template <typename scalar_t, int kCapacity>
M3NET_HD void knn_scan(const KnnBatchView<scalar_t>& v, const scalar_t* q, int64_t begin, int64_t end,
                       KnnHeap<kCapacity>& heap) {
  for (int64_t j = begin; j < end; ++j) {
    const double d = knn_squared_distance(v.points + 3 * j, q);
    if (d <= heap.worst()) heap.offer(d, v.order[j]);
  }
}

// The k nearest neighbours of the point at sorted position i, into `heap`.
template <typename scalar_t, int kCapacity>
M3NET_HD void knn_search(const KnnBatchView<scalar_t>& v, int64_t i, int k, KnnHeap<kCapacity>& heap) {
  heap.reset(k);
  const scalar_t* q = v.points + 3 * i;
  const int64_t key = v.keys[i];
  const int64_t b = key >> 48;
  const int64_t begin = v.offsets[b], end = v.offsets[b + 1];
  if (end - begin <= k) {  // a sample of at most k points: every point is a neighbour
    knn_scan(v, q, begin, end, heap);
    return;
  }
  const int64_t code = key & kKnnMortonMask;
  const int64_t sample_base = b << 48;
  // Cell of level l around the query: codes [cell_lo, cell_lo + 2^(3l)).
  auto cell_range = [&](int level, int64_t* lo_pos, int64_t* hi_pos) {
    const int64_t shift = 3 * level;
    const int64_t first = sample_base | ((code >> shift) << shift);
    const int64_t last = first + (int64_t(1) << shift);
    *lo_pos = knn_lower_bound_near(v.keys, begin, i + 1, i, first);
    *hi_pos = knn_lower_bound_near(v.keys, i + 1, end, i + 1, last);
  };
  // 1. Lowest level whose cell holds >= k points (count grows with the level; level 16 = all).
  int lo_level = 0, hi_level = kKnnLevels - 1;
  while (lo_level < hi_level) {
    const int mid = (lo_level + hi_level) / 2;
    int64_t a, z;
    cell_range(mid, &a, &z);
    if (z - a >= k) {
      hi_level = mid;
    } else {
      lo_level = mid + 1;
    }
  }
  const int level = lo_level;
  int64_t own_lo, own_hi;
  cell_range(level, &own_lo, &own_hi);
  // 2. The query's own cell.
  knn_scan(v, q, own_lo, own_hi, heap);
  if (level == kKnnLevels - 1) return;  // the cell was the whole sample
  // 3. The other cells the ball of radius R reaches.
  const double c0 = v.cell[b];
  const double edge = c0 * static_cast<double>(int64_t(1) << level);
  const int64_t cells_per_axis = int64_t(1) << (kKnnGridBits - level);
  const double* origin = v.origin + 3 * b;
  const int64_t shift = 3 * level;
  const int64_t own_first = sample_base | ((code >> shift) << shift);
  const double radius = sqrt(heap.worst()) + c0;
  int64_t first_cell[3], last_cell[3];
  for (int a = 0; a < 3; ++a) {
    const double p = static_cast<double>(q[a]);
    const double lo = floor((p - radius - origin[a]) / edge), hi = floor((p + radius - origin[a]) / edge);
    first_cell[a] = lo < 0.0 ? 0 : static_cast<int64_t>(lo);
    last_cell[a] = hi >= static_cast<double>(cells_per_axis) ? cells_per_axis - 1 : static_cast<int64_t>(hi);
  }
  for (int64_t cx = first_cell[0]; cx <= last_cell[0]; ++cx) {
    for (int64_t cy = first_cell[1]; cy <= last_cell[1]; ++cy) {
      for (int64_t cz = first_cell[2]; cz <= last_cell[2]; ++cz) {
        const int64_t first = sample_base | (morton3(cx, cy, cz) << shift);
        if (first == own_first) continue;  // scanned in step 2
        // Conservative squared distance from the query to the cell's box (widened by c0).
        const int64_t c[3] = {cx, cy, cz};
        double gap2 = 0.0;
        for (int a = 0; a < 3; ++a) {
          const double p = static_cast<double>(q[a]);
          const double box_lo = origin[a] + static_cast<double>(c[a]) * edge;
          const double box_hi = box_lo + edge;
          double gap = p < box_lo ? box_lo - p : (p > box_hi ? p - box_hi : 0.0);
          gap = gap > c0 ? gap - c0 : 0.0;
          gap2 += gap * gap;
        }
        if (gap2 > heap.worst()) continue;
        const int64_t lo_pos = knn_lower_bound_near(v.keys, begin, end, i, first);
        if (lo_pos == end || v.keys[lo_pos] >= first + (int64_t(1) << shift)) continue;  // empty cell
        const int64_t hi_pos = knn_lower_bound_near(v.keys, lo_pos, end, lo_pos, first + (int64_t(1) << shift));
        knn_scan(v, q, lo_pos, hi_pos, heap);
      }
    }
  }
}

// ---- backend leaf kernels and the shared pipeline ----------------------------------------------

struct KnnKernels {
  // keys[i] = b << 48 | morton(quantised point i) (see knn_quantize). points [N, >=3] (any strides),
  // batch int64 [N], origin double [B, 3], cell double [B].
  at::Tensor (*encode)(const at::Tensor& points, const at::Tensor& batch, const at::Tensor& origin,
                       const at::Tensor& cell);
  // Runs knn_search for every sorted position and writes row order[i] of index [N, k] (original
  // indices, -1 padding) and distance [N, k] (Euclidean, +inf padding).
  void (*search)(const at::Tensor& sorted_points, const at::Tensor& sorted_keys, const at::Tensor& order,
                 const at::Tensor& offsets, const at::Tensor& origin, const at::Tensor& cell, int64_t k,
                 at::Tensor& index, at::Tensor& distance);
};

std::tuple<at::Tensor, at::Tensor> knn_query_pipeline(const at::Tensor& points, const at::Tensor& batch, int64_t k,
                                                      const KnnKernels& kernels);

// Capacity of the per-query heap for k (the smallest of 8, 16, 32, 64 that holds k).
inline int knn_heap_capacity(int64_t k) { return k <= 8 ? 8 : (k <= 16 ? 16 : (k <= 32 ? 32 : 64)); }

}  // namespace m3net
