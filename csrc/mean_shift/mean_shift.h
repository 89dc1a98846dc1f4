// Mean-shift clustering with a flat kernel and bin seeding (scikit-learn's
// MeanShift(bandwidth, bin_seeding=True, min_bin_freq, cluster_all, max_iter)), batched over the
// samples of a batch: the shared pipeline and the neighbour search that the CPU and CUDA leaf
// kernels both use, so both backends give the same clusters (the argument checks, and with them
// the same messages on both backends, are check_mean_shift_inputs in m3net/checks.h).
//
// Semantics, per sample b with bandwidth h_b (all arithmetic in float64):
// - Bin seeds: bin = round_half_even(p / h) per dimension; bins are ordered by the first point
//   that falls in them; bins with >= min_bin_freq points become seeds at float32(bin) * float32(h)
//   (float32 arithmetic, as scikit-learn's get_bin_seeds does). When the number of such bins
//   equals the sample's point count, the points themselves are the seeds (scikit-learn's
//   "binning failed" fallback, e.g. a single point).
// - Climb: m <- mean of the points within h of m (distance <= h) until |m_new - m| <= 1e-3 h or
//   max_iter + 1 means were taken. A seed's intensity is the number of points in its last window;
//   a seed with no point within h is dropped.
// - De-duplication: centres sorted by (intensity desc, then coordinates desc lexicographically);
//   in that order a centre is kept unless it lies within h of an already kept centre.
// - Labels: index of the nearest kept centre (ties: the lower index); with cluster_all = false,
//   -1 for points farther than h from every kept centre. Labels index the batch-wide `centers`
//   output (sample after sample, each in the order above), so they are unique across the batch.
// Where scikit-learn raises (no seed has a point within h; no bin reaches min_bin_freq), the sample
// gets no centre and its labels are -1.
//
// Neighbour search: points are sorted into a grid of cells of side h (1 + 1e-6) keyed by
// (sample, floor(p / cell)); the cell keys are sorted lexicographically, so a query visits the
// 3^(D-1) runs of at most 3 consecutive cells around it (binary search per run). Cost grows with
// the points near each seed, not with N^2.
#pragma once

#include <ATen/ATen.h>
#include <c10/util/Exception.h>

#include <cmath>
#include <cstdint>
#include <tuple>

#include "m3net/checks.h"
#include "m3net/hash.h"  // M3NET_HD

namespace m3net {
namespace mean_shift {

// Cells are slightly larger than the bandwidth, so rounding in p / cell can never push a point
// that lies within h of a query outside the query's 3^D neighbourhood.
constexpr double kCellMargin = 1e-6;
// Status of a centre during the ordered duplicate suppression.
constexpr int8_t kUndecided = 0, kKept = 1, kDropped = 2;

// Uncontracted float64 arithmetic: on the device, __dmul_rn / __dadd_rn keep nvcc from fusing a
// multiply-add into an FMA, so the CUDA kernels round exactly like the CPU kernels.
M3NET_HD double mul_rn(double a, double b) {
#if defined(__CUDA_ARCH__)
  return __dmul_rn(a, b);
#else
  return a * b;
#endif
}
M3NET_HD double add_rn(double a, double b) {
#if defined(__CUDA_ARCH__)
  return __dadd_rn(a, b);
#else
  return a + b;
#endif
}

M3NET_HD double squared_distance(const double* a, const double* b, int dims) {
  double acc = 0.0;
  for (int d = 0; d < dims; ++d) {
    const double diff = a[d] - b[d];
    acc = add_rn(acc, mul_rn(diff, diff));
  }
  return acc;
}

// A grid over M points of D dimensions (raw pointers into contiguous tensors, device or host).
struct GridView {
  const double* points;  // [M, D] rows sorted by cell (stable: original order inside a cell)
  const int64_t* index;  // [M] original row of each sorted row
  const int64_t* keys;   // [C, D + 1] (sample, cell_0 .. cell_{D-1}), lexicographically ascending
  const int64_t* start;  // [C + 1] first sorted row of each cell
  int64_t num_cells;
  int dims;
};

// -1 / 0 / +1 as key row a (length n) is less / equal / greater than b.
M3NET_HD int compare_keys(const int64_t* a, const int64_t* b, int n) {
  for (int k = 0; k < n; ++k) {
    if (a[k] < b[k]) return -1;
    if (a[k] > b[k]) return 1;
  }
  return 0;
}

// First cell whose key is >= key (num_cells if none).
M3NET_HD int64_t lower_bound_cell(const GridView& g, const int64_t* key) {
  const int width = g.dims + 1;
  int64_t lo = 0, hi = g.num_cells;
  while (lo < hi) {
    const int64_t mid = lo + (hi - lo) / 2;
    if (compare_keys(g.keys + mid * width, key, width) < 0) {
      lo = mid + 1;
    } else {
      hi = mid;
    }
  }
  return lo;
}

M3NET_HD void cell_of(const double* q, int dims, double cell, int64_t* base) {
  for (int d = 0; d < dims; ++d) base[d] = static_cast<int64_t>(floor(q[d] / cell));
}

// The 3^D cells around a base cell form 3^(D-1) runs of at most 3 cells (the last coordinate
// varies fastest in the sorted key order), and the points of a run are contiguous rows.
M3NET_HD int64_t run_count(int dims) {
  int64_t runs = 1;
  for (int d = 0; d + 1 < dims; ++d) runs *= 3;
  return runs;
}

// Sorted-row range [first, last) of run `run` (its base-3 digits pick the offsets -1, 0, +1 of the
// leading coordinates) around `base` in `sample`; empty when no cell of the run exists.
M3NET_HD void run_range(const GridView& g, int64_t sample, const int64_t* base, int64_t run, int64_t& first,
                        int64_t& last) {
  const int dims = g.dims;
  int64_t key[kMeanShiftMaxDims + 1];
  key[0] = sample;
  for (int d = 0; d + 1 < dims; ++d) {
    key[1 + d] = base[d] + (run % 3) - 1;
    run /= 3;
  }
  key[dims] = base[dims - 1] - 1;
  const int64_t last_hi = base[dims - 1] + 1;
  int64_t c = lower_bound_cell(g, key);
  const int64_t c_first = c;
  for (; c < g.num_cells; ++c) {
    const int64_t* ck = g.keys + c * (dims + 1);
    if (compare_keys(ck, key, dims) != 0 || ck[dims] > last_hi) break;
  }
  first = g.start[c_first];  // start has num_cells + 1 entries
  last = g.start[c];
}

// Calls visit(sorted_row, squared_distance) for every grid point of `sample` within
// sqrt(radius2) of q (distance <= radius), in a fixed order (same on every backend).
template <typename Visit>
M3NET_HD void for_each_within(const GridView& g, int64_t sample, const double* q, double cell, double radius2,
                              Visit&& visit) {
  int64_t base[kMeanShiftMaxDims];
  cell_of(q, g.dims, cell, base);
  const int64_t runs = run_count(g.dims);
  for (int64_t run = 0; run < runs; ++run) {
    int64_t first, last;
    run_range(g, sample, base, run, first, last);
    for (int64_t r = first; r < last; ++r) {
      const double d2 = squared_distance(g.points + r * g.dims, q, g.dims);
      if (d2 <= radius2) visit(r, d2);
    }
  }
}

// Runs whose row ranges a climbing seed keeps while it stays in one cell (D <= 4).
constexpr int64_t kMaxCachedRuns = 27;

// Climb one seed (in place in `m`): returns the intensity (points in the last window, 0 when
// the seed had no point within the bandwidth). Visits points in for_each_within's order.
M3NET_HD int64_t climb_seed(const GridView& g, int64_t sample, double* m, double cell, double radius2,
                            double stop_thresh, int64_t max_iter) {
  const int dims = g.dims;
  const int64_t runs = run_count(dims);
  const bool cached = runs <= kMaxCachedRuns;
  int64_t base[kMeanShiftMaxDims], cached_base[kMeanShiftMaxDims];
  int64_t first[kMaxCachedRuns], last[kMaxCachedRuns];
  bool have_ranges = false;
  int64_t count = 0;
  for (int64_t completed = 0;; ++completed) {
    double sum[kMeanShiftMaxDims];
    for (int d = 0; d < dims; ++d) sum[d] = 0.0;
    count = 0;
    auto add = [&](int64_t r) {  // a row within the window
      const double* p = g.points + r * dims;
      for (int d = 0; d < dims; ++d) sum[d] = add_rn(sum[d], p[d]);
      ++count;
    };
    if (cached) {
      cell_of(m, dims, cell, base);
      bool same = have_ranges;
      for (int d = 0; same && d < dims; ++d) same = base[d] == cached_base[d];
      if (!same) {
        for (int64_t run = 0; run < runs; ++run) run_range(g, sample, base, run, first[run], last[run]);
        for (int d = 0; d < dims; ++d) cached_base[d] = base[d];
        have_ranges = true;
      }
      for (int64_t run = 0; run < runs; ++run) {
        for (int64_t r = first[run]; r < last[run]; ++r) {
          if (squared_distance(g.points + r * dims, m, dims) <= radius2) add(r);
        }
      }
    } else {
      for_each_within(g, sample, m, cell, radius2, [&](int64_t r, double) { add(r); });
    }
    if (count == 0) return 0;
    double shift2 = 0.0;
    for (int d = 0; d < dims; ++d) {
      const double next = sum[d] / static_cast<double>(count);
      const double diff = next - m[d];
      shift2 = add_rn(shift2, mul_rn(diff, diff));
      m[d] = next;
    }
    if (sqrt(shift2) <= stop_thresh || completed == max_iter) return count;
  }
}

// One round of the ordered suppression for centre i (centres in de-duplication order): dropped
// if an earlier kept centre lies within the bandwidth, kept if every earlier one within it is
// dropped, else still undecided. The outcome equals the sequential greedy pass.
M3NET_HD int8_t suppress_step(const GridView& g, int64_t i, int64_t sample, const double* centre, double cell,
                              double radius2, const int8_t* status) {
  if (status[i] != kUndecided) return status[i];
  bool waiting = false, covered = false;
  for_each_within(g, sample, centre, cell, radius2, [&](int64_t r, double) {
    const int64_t j = g.index[r];
    if (j >= i) return;
    if (status[j] == kKept) covered = true;
    if (status[j] == kUndecided) waiting = true;
  });
  return covered ? kDropped : (waiting ? kUndecided : kKept);
}

// Nearest kept centre of point p (global centre index), or -1. `centres` [K, D] kept centres of
// the batch, sample `sample` owns rows [first, last).
M3NET_HD int64_t nearest_centre(const GridView& g, int64_t sample, const double* p, double cell, double radius2,
                                const double* centres, int64_t first, int64_t last, bool cluster_all) {
  int64_t best = -1;
  double best_d2 = 0.0;
  for_each_within(g, sample, p, cell, radius2, [&](int64_t r, double d2) {
    const int64_t k = g.index[r];
    if (best < 0 || d2 < best_d2 || (d2 == best_d2 && k < best)) {
      best = k;
      best_d2 = d2;
    }
  });
  if (best >= 0 || !cluster_all) return best;
  for (int64_t k = first; k < last; ++k) {  // orphan: nearest of all the sample's centres
    const double d2 = squared_distance(centres + k * g.dims, p, g.dims);
    if (best < 0 || d2 < best_d2) {
      best = k;
      best_d2 = d2;
    }
  }
  return best;
}

// ---- the pipeline and its per-backend leaf kernels ------------------------------------------

// A grid built by the pipeline (ATen ops, any device); see GridView.
struct Grid {
  at::Tensor points, index, keys, start;
  GridView view() const {
    return GridView{points.data_ptr<double>(), index.data_ptr<int64_t>(), keys.data_ptr<int64_t>(),
                    start.data_ptr<int64_t>(), keys.size(0), static_cast<int>(points.size(1))};
  }
};

struct MeanShiftKernels {
  // Climb seeds [S, D] (float64) of samples seed_sample [S] on the point grid: returns the modes
  // [S, D] float64 and intensities [S] int64 (0 = dropped). cell / radius2 / stop: [B] float64.
  std::tuple<at::Tensor, at::Tensor> (*climb)(const Grid& points, const at::Tensor& seeds,
                                              const at::Tensor& seed_sample, const at::Tensor& cell,
                                              const at::Tensor& radius2, const at::Tensor& stop, int64_t max_iter);
  // One suppression round over centres [K, D] in de-duplication order (grid index = centre
  // row): the next status [K] int8 from `status`.
  at::Tensor (*suppress_round)(const Grid& centres, const at::Tensor& centre_rows, const at::Tensor& centre_sample,
                               const at::Tensor& status, const at::Tensor& cell, const at::Tensor& radius2);
  // Label [N] int64 of each point: nearest kept centre (grid over the kept centres, index =
  // global centre row; centre_ptr [B + 1] the rows of each sample).
  at::Tensor (*assign)(const Grid& centres, const at::Tensor& centre_rows, const at::Tensor& centre_ptr,
                       const at::Tensor& points, const at::Tensor& batch, const at::Tensor& cell,
                       const at::Tensor& radius2, bool cluster_all);
};

// (labels [N] int64, centers [K, D] points' dtype, center_batch [K] int64).
std::tuple<at::Tensor, at::Tensor, at::Tensor> mean_shift_pipeline(const at::Tensor& points, const at::Tensor& batch,
                                                                  const at::Tensor& bandwidth, int64_t min_bin_freq,
                                                                  bool cluster_all, int64_t max_iter,
                                                                  const MeanShiftKernels& kernels);

}  // namespace mean_shift
}  // namespace m3net
