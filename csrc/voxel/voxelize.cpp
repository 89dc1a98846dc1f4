// CPU voxelize, multi-threaded with at::parallel_for.
#include <ATen/ATen.h>
#include <ATen/Parallel.h>
#include <torch/library.h>

#include <algorithm>
#include <cmath>
#include <cstring>
#include <limits>
#if defined(__SSE2__)
#include <emmintrin.h>
#endif
#include <memory>
#include <vector>

#include "m3net/checks.h"
#include "m3net/hash.h"
#include "voxel.h"

namespace m3net {
namespace {

// ---- voxelize ---------------------------------------------------------------------------------
//
// Pipeline (each step one pass over memory, at most one parallel region each):
//   1. per point: the batch range and the bounding box of the raw coordinates (per sample when
//      samples have their own sizes); the box divided by the size bounds every voxel index
//      exactly, so it decides the dense key layout (each field minus its minimum, packed into
//      just the bits its range needs: 34 bits for a scan at 0.05 m instead of 63) and whether
//      any index leaves the key range. Any bad input only sets a flag; a slow, exact re-scan
//      (report_voxelize_error) then names the first offending point.
//   2. per point: the dense key, floor(p / size) per axis taken from p * (1 / size) in fixed
//      point, with the exact division redone for the rare points next to a voxel boundary
//      (see kFracBits), and the point index in the low bits of the same uint64; the radix
//      histograms (serial) or a per-chunk histogram of the top bits (parallel) in the same read.
//   Serial (one chunk): LSD radix passes, over the bits above z only when that saves a pass
//   (then sort_columns puts each voxel column in order), and a count of distinct keys.
//   Parallel:
//   3. stable parallel partition by the top bits (MSD) into cache-sized buckets.
//   4. per bucket: LSD radix sort on the remaining bits (insertion sort for tiny buckets), and
//      a count of distinct keys.
//   5. per bucket: outputs; coords decode straight from the dense key; the sorted points
//      themselves are point_order (points grouped by voxel, ascending within each voxel).
// Contiguous rows of 3 or 4 values with one shared size run passes 1 and 2 in SSE2 blocks.
// No comparison sort anywhere, and sorting uint64s with the index packed in moves 8 bytes per
// point per pass instead of 16. When key bits + index bits exceed 64 (enormous extents), a
// {key, index} pair layout runs the same code.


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
  // Below ~130k rows (one LiDAR scan) the serial path (a few ms) wins: every parallel region is a
  // barrier, and on a busy machine a barrier can wait out a whole scheduler time slice.
  constexpr int64_t kMinRowsPerChunk = 131072;
  return std::max<int64_t>(1, std::min<int64_t>(at::get_num_threads(), n / kMinRowsPerChunk));
}

int bit_width(uint64_t v) {  // bits needed to store 0..v
  int bits = 0;
  while (bits < 64 && (v >> bits) != 0) ++bits;
  return bits;
}

// floor(q) for |q| < 2^62 without a libm call (std::floor is a call unless built for SSE4.1).
inline int64_t floor_to_int(double q) {
  const int64_t t = static_cast<int64_t>(q);  // truncates towards zero
  return t - (q < static_cast<double>(t));
}

// Slow path, only run once the fast pass saw bad input: the exact checks (and message order) of
// the reference semantics -- bad batch index first, then the first non-finite point, then the
// first point outside the index range (for each point, its first offending axis decides).
template <typename scalar_t>
[[noreturn]] void report_voxelize_error(const at::Tensor& points, const at::Tensor& batch, const double* vs_ptr,
                                        bool shared_size, int64_t num_samples) {
  constexpr const char* op = "m3net.voxelize";
  const int64_t n = points.size(0);
  const auto pts = points.accessor<scalar_t, 2>();
  const auto bat = batch.accessor<int64_t, 1>();
  int64_t first_bad_batch = n, first_nonfinite = n, first_overflow = n;
  for (int64_t i = 0; i < n; ++i) {
    const int64_t b = bat[i];
    if (b < 0 || b >= num_samples) {
      first_bad_batch = std::min(first_bad_batch, i);
      continue;
    }
    const double* row_size = vs_ptr + 3 * (shared_size ? 0 : b);
    for (int d = 0; d < 3; ++d) {
      const double p = static_cast<double>(pts[i][d]);
      const double q = p / row_size[d];
      if (!(q >= static_cast<double>(kCoordMin) && q < static_cast<double>(kCoordMax + 1))) {
        int64_t& first = std::isfinite(p) ? first_overflow : first_nonfinite;
        first = std::min(first, i);
        break;
      }
    }
  }
  if (const int64_t i = first_bad_batch; i < n) {
    TORCH_CHECK_VALUE(false, op, ": point ", i, " has batch index ", bat[i],
                      (shared_size ? " (valid: 0.." : " but voxel_size has one row per sample (valid: 0.."),
                      num_samples - 1, ")");
  }
  if (const int64_t i = first_nonfinite; i < n) {
    TORCH_CHECK_VALUE(false, op, ": point ", i, " has a non-finite coordinate (",
                      static_cast<double>(pts[i][0]), ", ", static_cast<double>(pts[i][1]), ", ",
                      static_cast<double>(pts[i][2]), "); drop NaN/inf points before voxelizing");
  }
  if (const int64_t i = first_overflow; i < n) {
    const int64_t b = shared_size ? 0 : bat[i];
    TORCH_CHECK_VALUE(false, op, ": point ", i, " at (", static_cast<double>(pts[i][0]), ", ",
                      static_cast<double>(pts[i][1]), ", ", static_cast<double>(pts[i][2]),
                      ") with voxel size (", vs_ptr[3 * b], ", ", vs_ptr[3 * b + 1], ", ",
                      vs_ptr[3 * b + 2], ") falls outside the voxel index range [", kCoordMin, ", ",
                      kCoordMax, "] per axis; crop the scan or use a larger voxel size");
  }
  TORCH_CHECK(false, op, ": internal error: the fast pass flagged input that the exact check accepts");
}

// Sort element layouts. Packed: one uint64 = dense key << index_bits | point index (the common
// case). Pair: {key, index} for keys too wide to share a word with the index.
struct PackedLayout {
  using Elem = uint64_t;
  int index_bits;
  Elem make(uint64_t key, uint64_t index) const { return key << index_bits | index; }
  uint64_t key(Elem e) const { return e >> index_bits; }
  uint64_t index(Elem e) const { return e & ((uint64_t(1) << index_bits) - 1); }
  uint64_t key_bits_from(Elem e, int shift) const { return e >> (index_bits + shift); }
};
struct PairLayout {
  struct Elem {
    uint64_t k, i;
  };
  Elem make(uint64_t key, uint64_t index) const { return {key, index}; }
  uint64_t key(Elem e) const { return e.k; }
  uint64_t index(Elem e) const { return e.i; }
  uint64_t key_bits_from(Elem e, int shift) const { return e.k >> shift; }
};

// Dense key layout: field f occupies `width[f]` bits at `shift[f]` (b, x, y, z from high to low),
// holding (value - min). Bit fields rather than mixed radix so decoding is shifts, not divisions.
struct DenseKey {
  int64_t min[4];
  int width[4], shift[4];
  int bits;
};

// Pass 1's result for one chunk of rows: the range of batch indices and whether any row is bad
// (batch index out of range or a NaN coordinate; out-of-range coordinates show in the boxes).
struct ChunkExtent {
  int64_t b_lo = INT64_MAX, b_hi = INT64_MIN;
  bool bad = false;
};

// Bounding box of raw point coordinates. Division by a positive size and rounding are both
// monotonic, so floor(lo / size) and floor(hi / size) bound every point's voxel index exactly:
// the box alone decides the dense key layout and whether any index leaves the key range.
struct Box {
  double lo[3] = {HUGE_VAL, HUGE_VAL, HUGE_VAL}, hi[3] = {-HUGE_VAL, -HUGE_VAL, -HUGE_VAL};
};

// `a < m ? a : m` (not std::min) so a NaN never replaces the running bound; NaNs are flagged apart.
inline void widen(Box& box, double p0, double p1, double p2) {
  box.lo[0] = p0 < box.lo[0] ? p0 : box.lo[0], box.hi[0] = p0 > box.hi[0] ? p0 : box.hi[0];
  box.lo[1] = p1 < box.lo[1] ? p1 : box.lo[1], box.hi[1] = p1 > box.hi[1] ? p1 : box.hi[1];
  box.lo[2] = p2 < box.lo[2] ? p2 : box.lo[2], box.hi[2] = p2 > box.hi[2] ? p2 : box.hi[2];
}

// Pass 1 over rows [begin, end): the batch range, one box (shared size) or one box per sample
// (`boxes[b]`), and the bad flag; stops at the first bad batch index. Reads the points, writes
// nothing per point.
template <typename scalar_t, bool kSharedSize>
void extent_pass(const scalar_t* pts, int64_t s0, int64_t s1, const int64_t* bat, int64_t bs, int64_t num_samples,
                 int64_t begin, int64_t end, Box* boxes, ChunkExtent& ext) {
  int64_t b_lo = INT64_MAX, b_hi = INT64_MIN;
  bool nan = false;
  Box shared = boxes[0];
  for (int64_t i = begin; i < end; ++i) {
    const int64_t b = bat[i * bs];
    if (static_cast<uint64_t>(b) >= static_cast<uint64_t>(num_samples)) {
      ext.bad = true;
      break;
    }
    b_lo = std::min(b_lo, b);
    b_hi = std::max(b_hi, b);
    const scalar_t* row = pts + i * s0;
    const double p0 = static_cast<double>(row[0]), p1 = static_cast<double>(row[s1]),
                 p2 = static_cast<double>(row[2 * s1]);
    nan |= (p0 != p0) | (p1 != p1) | (p2 != p2);
    widen(kSharedSize ? shared : boxes[b], p0, p1, p2);
  }
  if (kSharedSize) boxes[0] = shared;
  ext.b_lo = b_lo, ext.b_hi = b_hi;
  ext.bad |= nan;
}

// Min, max and a NaN detector over 12 lanes of scalar_t, in SSE2 registers where available.
template <typename scalar_t>
struct LaneBounds {
  static constexpr int kLanes = 12;
  scalar_t lo[kLanes], hi[kLanes], poison[kLanes];  // poison: NaN once any value was NaN or infinite
  LaneBounds() {
    for (int l = 0; l < kLanes; ++l) lo[l] = std::numeric_limits<scalar_t>::infinity(), hi[l] = -lo[l], poison[l] = 0;
  }
  // Adds `blocks` consecutive blocks of kLanes values each.
  void add_blocks(const scalar_t* flat, int64_t blocks);
};

#if defined(__SSE2__)
template <typename scalar_t, typename V, int kWidth, typename Load, typename Min, typename Max, typename Poison,
          typename Store>
inline void sse_bounds(LaneBounds<scalar_t>& lb, const scalar_t* flat, int64_t blocks, const Load& load,
                       const Min& vmin, const Max& vmax, const Poison& vpoison, const Store& store) {
  constexpr int kVecs = LaneBounds<scalar_t>::kLanes / kWidth;
  V lo[kVecs], hi[kVecs], poison[kVecs];
  for (int k = 0; k < kVecs; ++k) lo[k] = load(lb.lo + k * kWidth), hi[k] = load(lb.hi + k * kWidth), poison[k] = load(lb.poison + k * kWidth);
  for (int64_t blk = 0; blk < blocks; ++blk, flat += LaneBounds<scalar_t>::kLanes) {
    for (int k = 0; k < kVecs; ++k) {
      const V v = load(flat + k * kWidth);
      lo[k] = vmin(v, lo[k]);  // minps keeps the second operand when the first is NaN
      hi[k] = vmax(v, hi[k]);
      poison[k] = vpoison(v, poison[k]);
    }
  }
  for (int k = 0; k < kVecs; ++k) store(lb.lo + k * kWidth, lo[k]), store(lb.hi + k * kWidth, hi[k]), store(lb.poison + k * kWidth, poison[k]);
}
template <>
void LaneBounds<float>::add_blocks(const float* flat, int64_t blocks) {
  const __m128 zero = _mm_setzero_ps();
  sse_bounds<float, __m128, 4>(
      *this, flat, blocks, [](const float* p) { return _mm_loadu_ps(p); }, [](__m128 a, __m128 b) { return _mm_min_ps(a, b); },
      [](__m128 a, __m128 b) { return _mm_max_ps(a, b); },
      [zero](__m128 v, __m128 acc) { return _mm_add_ps(acc, _mm_mul_ps(v, zero)); },
      [](float* p, __m128 v) { _mm_storeu_ps(p, v); });
}
template <>
void LaneBounds<double>::add_blocks(const double* flat, int64_t blocks) {
  const __m128d zero = _mm_setzero_pd();
  sse_bounds<double, __m128d, 2>(
      *this, flat, blocks, [](const double* p) { return _mm_loadu_pd(p); },
      [](__m128d a, __m128d b) { return _mm_min_pd(a, b); }, [](__m128d a, __m128d b) { return _mm_max_pd(a, b); },
      [zero](__m128d v, __m128d acc) { return _mm_add_pd(acc, _mm_mul_pd(v, zero)); },
      [](double* p, __m128d v) { _mm_storeu_pd(p, v); });
}
#else
template <typename scalar_t>
void LaneBounds<scalar_t>::add_blocks(const scalar_t* flat, int64_t blocks) {
  for (int64_t blk = 0; blk < blocks; ++blk, flat += kLanes) {
    for (int l = 0; l < kLanes; ++l) {
      const scalar_t v = flat[l];
      lo[l] = v < lo[l] ? v : lo[l];
      hi[l] = v > hi[l] ? v : hi[l];
      poison[l] += v * scalar_t(0);
    }
  }
}
#endif

// Pass 1 for a shared size and rows of kPeriod contiguous values (x, y, z[, one more]): the batch
// range (its bounds are the whole batch check), then the points as one flat array in blocks of
// 12 values, where lane l always holds column l % kPeriod.
template <typename scalar_t, int kPeriod>
void extent_pass_rows(const scalar_t* pts, const int64_t* bat, int64_t bs, int64_t num_samples, int64_t begin,
                      int64_t end, Box& box, ChunkExtent& ext) {
  // Two accumulators each: independent compare chains.
  int64_t lo0 = INT64_MAX, lo1 = INT64_MAX, hi0 = INT64_MIN, hi1 = INT64_MIN;
  int64_t i = begin;
  for (; i + 1 < end; i += 2) {
    const int64_t b0 = bat[i * bs], b1 = bat[(i + 1) * bs];
    lo0 = b0 < lo0 ? b0 : lo0, hi0 = b0 > hi0 ? b0 : hi0;
    lo1 = b1 < lo1 ? b1 : lo1, hi1 = b1 > hi1 ? b1 : hi1;
  }
  if (i < end) lo0 = std::min(lo0, bat[i * bs]), hi0 = std::max(hi0, bat[i * bs]);
  const int64_t b_lo = std::min(lo0, lo1), b_hi = std::max(hi0, hi1);

  LaneBounds<scalar_t> lanes;
  constexpr int kLanes = LaneBounds<scalar_t>::kLanes;
  static_assert(kLanes % kPeriod == 0);
  constexpr int64_t kRowsPerBlock = kLanes / kPeriod;
  // With 4 values per row, the last row's fourth value may lie past the end of the storage (a
  // [N, 3] view with row stride 4): blocks stop before the last row, which the tail handles.
  const int64_t blocks = std::max<int64_t>(0, end - begin - (kPeriod > 3 ? 1 : 0)) / kRowsPerBlock;
  lanes.add_blocks(pts + begin * kPeriod, blocks);
  bool poisoned = false;
  for (int l = 0; l < kLanes; ++l) {
    const int axis = l % kPeriod;
    if (axis >= 3) continue;  // the column after x, y, z (e.g. intensity) is not looked at
    box.lo[axis] = std::min(box.lo[axis], static_cast<double>(lanes.lo[l]));
    box.hi[axis] = std::max(box.hi[axis], static_cast<double>(lanes.hi[l]));
    poisoned |= lanes.poison[l] != lanes.poison[l];
  }
  for (int64_t r = begin + blocks * kRowsPerBlock; r < end; ++r) {
    const scalar_t* row = pts + r * kPeriod;
    const double p0 = static_cast<double>(row[0]), p1 = static_cast<double>(row[1]), p2 = static_cast<double>(row[2]);
    poisoned |= !(std::isfinite(p0) && std::isfinite(p1) && std::isfinite(p2));
    widen(box, p0, p1, p2);
  }
  ext.b_lo = b_lo, ext.b_hi = b_hi;
  // Infinite values are in the box and fail the range test anyway; flagging them here as well
  // only sends them to the exact re-scan sooner.
  ext.bad = b_lo < 0 || b_hi >= num_samples || poisoned;
}

// Pass 2 turns each coordinate into its field of the dense key without a division:
//   q = p * (1 / size) is within 2^-36 of p / size (|q| < 2^16, two roundings of 2^-53 each),
//   and adding kFixedPointBias - min to q (a double in [2^32, 2^33), whose ulp is 2^-20) leaves
//   q - min rounded to a multiple of 2^-20 in the low mantissa bits: a fixed-point number whose
//   integer part is the field and whose fraction tells how close q is to a voxel boundary.
// A fraction of at least 2 and at most 2^20 - 2 units puts q more than 2^-20 away from every
// integer (whatever the rounding mode), so floor(p / size) has the same integer part; rows with
// a fraction nearer a boundary (about 3 in a million of random points) redo the exact division.
constexpr int kFracBits = 20;
constexpr double kFixedPointBias = 1.5 * static_cast<double>(int64_t(1) << (52 - kFracBits));
constexpr int64_t kFracMask = (int64_t(1) << kFracBits) - 1;

inline int64_t fixed_point(double q, double biased_min) {
  const double y = q + biased_min;
  int64_t bits, bias_bits;
  std::memcpy(&bits, &y, sizeof bits);
  std::memcpy(&bias_bits, &kFixedPointBias, sizeof bias_bits);
  return bits - bias_bits;
}

inline bool near_boundary(int64_t fixed) { return ((fixed + 1) & kFracMask) <= 2; }

// Pass 2 over rows [begin, end) (all validated by pass 1): each row's dense key, handed to
// emit(row, key). `recip` holds 1 / size (per sample unless shared), or zeros when some
// reciprocal is not a normal double (that breaks the 2^-36 bound): then every row lands on a
// boundary and divides. Returns the OR of each field's offsets so the caller can confirm that
// they fit their widths.
struct FieldSpan {
  uint64_t b = 0, x = 0, y = 0, z = 0;
};
template <typename scalar_t, bool kSharedSize, typename Emit>
FieldSpan key_pass(const scalar_t* pts, int64_t s0, int64_t s1, const int64_t* bat, int64_t bs, const double* sizes,
                   const double* recip, const DenseKey& dk, int64_t begin, int64_t end, const Emit& emit) {
  const double v0 = sizes[0], v1 = sizes[1], v2 = sizes[2];
  const double r0 = recip[0], r1 = recip[1], r2 = recip[2];
  const int64_t b_min = dk.min[0], x_min = dk.min[1], y_min = dk.min[2], z_min = dk.min[3];
  // Exact: integers below 2^33.
  const double mx = kFixedPointBias - static_cast<double>(x_min), my = kFixedPointBias - static_cast<double>(y_min),
               mz = kFixedPointBias - static_cast<double>(z_min);
  const int sb = dk.shift[0], sx = dk.shift[1], sy = dk.shift[2];
  FieldSpan span;
  for (int64_t i = begin; i < end; ++i) {
    const int64_t b = bat[i * bs];
    const double* size = kSharedSize ? nullptr : sizes + 3 * b;
    const double* rs = kSharedSize ? nullptr : recip + 3 * b;
    const scalar_t* row = pts + i * s0;
    const double p0 = static_cast<double>(row[0]), p1 = static_cast<double>(row[s1]),
                 p2 = static_cast<double>(row[2 * s1]);
    const int64_t f0 = fixed_point(p0 * (kSharedSize ? r0 : rs[0]), mx);
    const int64_t f1 = fixed_point(p1 * (kSharedSize ? r1 : rs[1]), my);
    const int64_t f2 = fixed_point(p2 * (kSharedSize ? r2 : rs[2]), mz);
    uint64_t fx = static_cast<uint64_t>(f0 >> kFracBits), fy = static_cast<uint64_t>(f1 >> kFracBits),
             fz = static_cast<uint64_t>(f2 >> kFracBits);
    if (near_boundary(f0) | near_boundary(f1) | near_boundary(f2)) {
      fx = static_cast<uint64_t>(floor_to_int(p0 / (kSharedSize ? v0 : size[0])) - x_min);
      fy = static_cast<uint64_t>(floor_to_int(p1 / (kSharedSize ? v1 : size[1])) - y_min);
      fz = static_cast<uint64_t>(floor_to_int(p2 / (kSharedSize ? v2 : size[2])) - z_min);
    }
    const uint64_t fb = static_cast<uint64_t>(b - b_min);
    span.b |= fb, span.x |= fx, span.y |= fy, span.z |= fz;
    emit(i, fb << sb | fx << sx | fy << sy | fz);
  }
  return span;
}

#if defined(__SSE2__)
// 12 consecutive values as 6 pairs of doubles.
inline void load_pairs(const float* p, __m128d out[6]) {
  for (int k = 0; k < 3; ++k) {
    const __m128 v = _mm_loadu_ps(p + 4 * k);
    out[2 * k] = _mm_cvtps_pd(v);
    out[2 * k + 1] = _mm_cvtps_pd(_mm_movehl_ps(v, v));
  }
}
inline void load_pairs(const double* p, __m128d out[6]) {
  for (int k = 0; k < 6; ++k) out[k] = _mm_loadu_pd(p + 2 * k);
}

// key_pass for a shared size and rows of kPeriod contiguous values, the arithmetic in SSE2 over
// blocks of 12 values (lane l holds column l % kPeriod): fixed point, boundary test and field
// per lane, so only the key assembly is per row. A block with any row near a boundary, and the
// last few rows, go through key_pass itself. kOneSample: every batch index is dk.min[0] (the
// batch field is 0 bits wide), so the batch is not read again.
template <typename scalar_t, int kPeriod, bool kOneSample, typename Emit>
FieldSpan key_pass_rows(const scalar_t* pts, const int64_t* bat, int64_t bs, const double* sizes, const double* recip,
                        const DenseKey& dk, int64_t begin, int64_t end, const Emit& emit) {
  constexpr int kLanes = 12, kRowsPerBlock = kLanes / kPeriod;
  alignas(16) double scale[kLanes], bias[kLanes];
  alignas(16) int64_t keep[kLanes];
  int used_lanes = 0;
  for (int l = 0; l < kLanes; ++l) {
    const int axis = l % kPeriod;
    const bool used = axis < 3;  // a fourth column (e.g. intensity) is computed on, then dropped
    scale[l] = used ? recip[axis] : 0.0;
    bias[l] = kFixedPointBias - (used ? static_cast<double>(dk.min[axis + 1]) : 0.0);
    keep[l] = used ? -1 : 0;
    used_lanes |= static_cast<int>(used) << l;
  }
  __m128d vscale[6], vbias[6];
  __m128i vkeep[6], vspan[6];
  for (int k = 0; k < 6; ++k) {
    vscale[k] = _mm_load_pd(scale + 2 * k), vbias[k] = _mm_load_pd(bias + 2 * k);
    vkeep[k] = _mm_load_si128(reinterpret_cast<const __m128i*>(keep + 2 * k));
    vspan[k] = _mm_setzero_si128();
  }
  int64_t bias_bits;
  std::memcpy(&bias_bits, &kFixedPointBias, sizeof bias_bits);
  const __m128i vbias_bits = _mm_set1_epi64x(bias_bits), one = _mm_set1_epi64x(1), three = _mm_set1_epi64x(3),
                frac_mask = _mm_set1_epi64x(kFracMask);
  const int64_t b_min = dk.min[0];
  const int sb = dk.shift[0], sx = dk.shift[1], sy = dk.shift[2];
  FieldSpan span;
  alignas(16) uint64_t field[kLanes];
  // With 4 values per row, the last row's fourth value may lie past the end of the storage (a
  // [N, 3] view with row stride 4): blocks stop before the last row, which the tail handles.
  const int64_t blocks = std::max<int64_t>(0, end - begin - (kPeriod > 3 ? 1 : 0)) / kRowsPerBlock;
  for (int64_t blk = 0; blk < blocks; ++blk) {
    const int64_t first = begin + blk * kRowsPerBlock;
    __m128d p[6];
    load_pairs(pts + first * kPeriod, p);
    int near = 0;
    __m128i f[6];
    for (int k = 0; k < 6; ++k) {
      const __m128d y = _mm_add_pd(_mm_mul_pd(p[k], vscale[k]), vbias[k]);
      const __m128i fixed = _mm_sub_epi64(_mm_castpd_si128(y), vbias_bits);
      // ((fixed + 1) & mask) - 3 is negative exactly when the fraction is within 2 units of 0 or 1.
      const __m128i test = _mm_sub_epi64(_mm_and_si128(_mm_add_epi64(fixed, one), frac_mask), three);
      near |= _mm_movemask_pd(_mm_castsi128_pd(test)) << (2 * k);
      f[k] = _mm_and_si128(_mm_srli_epi64(fixed, kFracBits), vkeep[k]);
    }
    if (near & used_lanes) {
      const FieldSpan s = key_pass<scalar_t, true>(pts, kPeriod, 1, bat, bs, sizes, recip, dk, first,
                                                   first + kRowsPerBlock, emit);
      span.b |= s.b, span.x |= s.x, span.y |= s.y, span.z |= s.z;
      continue;
    }
    for (int k = 0; k < 6; ++k) {
      vspan[k] = _mm_or_si128(vspan[k], f[k]);
      _mm_store_si128(reinterpret_cast<__m128i*>(field + 2 * k), f[k]);
    }
    for (int j = 0; j < kRowsPerBlock; ++j) {
      const int64_t i = first + j;
      const uint64_t fb = kOneSample ? 0 : static_cast<uint64_t>(bat[i * bs] - b_min);
      span.b |= fb;
      emit(i, fb << sb | field[j * kPeriod] << sx | field[j * kPeriod + 1] << sy | field[j * kPeriod + 2]);
    }
  }
  alignas(16) uint64_t lane_span[kLanes];
  for (int k = 0; k < 6; ++k) _mm_store_si128(reinterpret_cast<__m128i*>(lane_span + 2 * k), vspan[k]);
  for (int l = 0; l < kLanes; ++l) {
    const int axis = l % kPeriod;
    (axis == 0 ? span.x : axis == 1 ? span.y : axis == 2 ? span.z : span.b) |= lane_span[l];  // lane 3: zero
  }
  const FieldSpan s = key_pass<scalar_t, true>(pts, kPeriod, 1, bat, bs, sizes, recip, dk,
                                               begin + blocks * kRowsPerBlock, end, emit);
  span.b |= s.b, span.x |= s.x, span.y |= s.y, span.z |= s.z;
  return span;
}
#endif

constexpr int kMaxDigitBits = 12;        // LSD histograms of <= 4096 counters stay in L1
constexpr int64_t kInsertionSortMax = 32;

struct DigitPlan {
  int digits = 0, digit_bits = 0;
  int low_bits = 0;  // key bits below the digits (left to sort_columns)
};

// LSD digits for `bits` key bits over n elements: wide digits (few passes) for big inputs,
// narrower ones for small buckets so clearing and scanning histograms never dominates.
DigitPlan plan_digits(int bits, int64_t n) {
  DigitPlan plan;
  if (bits == 0) return plan;
  const int width = std::clamp(bit_width(static_cast<uint64_t>(n)) - 1, 6, kMaxDigitBits);
  plan.digits = (bits + width - 1) / width;
  plan.digit_bits = (bits + plan.digits - 1) / plan.digits;
  return plan;
}

// Adds e's digits to the per-digit histograms (unrolled for the usual 1-4 digits).
template <int kDigits, typename L>
inline void count_digits(const L& lay, typename L::Elem e, const DigitPlan plan, uint32_t* hist) {
  const uint64_t mask = (uint64_t(1) << plan.digit_bits) - 1;
  const uint64_t k = lay.key_bits_from(e, plan.low_bits);
  if constexpr (kDigits > 0) {
    for (int p = 0; p < kDigits; ++p) ++hist[(p << plan.digit_bits) + ((k >> (p * plan.digit_bits)) & mask)];
  } else {
    for (int p = 0; p < plan.digits; ++p) ++hist[(p << plan.digit_bits) + ((k >> (p * plan.digit_bits)) & mask)];
  }
}

// Calls fn(std::integral_constant<int, D>) with D = plan.digits for 1..4, else D = 0 (generic).
template <typename F>
void dispatch_digits(const DigitPlan& plan, const F& fn) {
  switch (plan.digits) {
    case 1: fn(std::integral_constant<int, 1>{}); break;
    case 2: fn(std::integral_constant<int, 2>{}); break;
    case 3: fn(std::integral_constant<int, 3>{}); break;
    case 4: fn(std::integral_constant<int, 4>{}); break;
    default: fn(std::integral_constant<int, 0>{}); break;
  }
}

// The LSD scatter passes over counted histograms; returns the buffer holding the result (cur or
// other). With skip_constant, a digit with a single value over all n elements costs no pass.
template <typename L>
typename L::Elem* radix_passes(const L& lay, typename L::Elem* cur, typename L::Elem* other, int64_t n,
                               const DigitPlan& plan, uint32_t* hist, bool skip_constant) {
  const int64_t buckets = int64_t(1) << plan.digit_bits;
  const uint64_t mask = static_cast<uint64_t>(buckets - 1);
  for (int p = 0; p < plan.digits; ++p) {
    uint32_t* h = hist + (p << plan.digit_bits);
    const int shift = plan.low_bits + p * plan.digit_bits;
    if (skip_constant && h[lay.key_bits_from(cur[0], shift) & mask] == n) continue;
    uint32_t running = 0;
    for (int64_t d = 0; d < buckets; ++d) {
      const uint32_t c = h[d];
      h[d] = running;
      running += c;
    }
    for (int64_t i = 0; i < n; ++i) {
      const typename L::Elem e = cur[i];
      other[h[lay.key_bits_from(e, shift) & mask]++] = e;
    }
    std::swap(cur, other);
  }
  return cur;
}

// Sort one MSD bucket data[0, n) in place by key bits [0, bits) (its higher key bits are all
// equal); `tmp` is scratch of n elements; `hist` grows as needed. Stable.
template <typename L>
void sort_bucket(const L& lay, typename L::Elem* data, typename L::Elem* tmp, int64_t n, int bits,
                 std::vector<uint32_t>& hist_buffer) {
  using Elem = typename L::Elem;
  if (bits == 0 || n <= 1) return;
  if (n <= kInsertionSortMax) {
    for (int64_t i = 1; i < n; ++i) {
      const Elem e = data[i];
      const uint64_t k = lay.key(e);
      int64_t j = i;
      for (; j > 0 && lay.key(data[j - 1]) > k; --j) data[j] = data[j - 1];
      data[j] = e;
    }
    return;
  }
  const DigitPlan plan = plan_digits(bits, n);
  const size_t hist_size = static_cast<size_t>(plan.digits) << plan.digit_bits;
  if (hist_buffer.size() < hist_size) hist_buffer.resize(hist_size);
  uint32_t* hist = hist_buffer.data();
  std::fill(hist, hist + hist_size, 0u);
  dispatch_digits(plan, [&](auto kDigits) {
    for (int64_t i = 0; i < n; ++i) count_digits<kDigits()>(lay, data[i], plan, hist);
  });
  // A bucket is a slab of space, so some digits are often constant: skip those passes; an odd
  // number of real passes ends with a (cache-resident) copy back.
  Elem* result = radix_passes(lay, data, tmp, n, plan, hist, /*skip_constant=*/true);
  if (result != data) std::copy(result, result + n, data);
}

// Finishes sorting data[0, n), which radix passes left sorted by key >> low_bits only (stably,
// so by point index within equal high bits): an insertion sort that never crosses a column
// (a run of equal high bits, the low bits being z), since every key of a lower column is
// smaller. A LiDAR column holds 1.5 points on average and 9 % of neighbours are out of order,
// so this costs a fraction of the radix pass it replaces. An element that would move further
// than kInsertionSortMax sends its whole column to sort_bucket instead, which bounds the work
// for tall columns. `tmp` is scratch of n elements.
template <typename L>
void sort_columns(const L& lay, typename L::Elem* data, typename L::Elem* tmp, int64_t n, int low_bits,
                  std::vector<uint32_t>& hist_buffer) {
  using Elem = typename L::Elem;
  uint64_t prev = lay.key(data[0]);  // the largest key so far
  for (int64_t i = 1; i < n; ++i) {
    const Elem e = data[i];
    const uint64_t k = lay.key(e);
    if (k >= prev) {
      prev = k;
      continue;
    }
    const int64_t stop = std::max<int64_t>(0, i - kInsertionSortMax);
    int64_t j = i;
    for (; j > stop && lay.key(data[j - 1]) > k; --j) data[j] = data[j - 1];  // stable: after equal keys
    data[j] = e;
    if (j == 0 || !(lay.key(data[j - 1]) > k)) continue;
    // Moved as far as allowed and still out of order: a tall column, sorted whole.
    const uint64_t column = k >> low_bits;
    int64_t begin = j, end = i + 1;
    while (begin > 0 && lay.key(data[begin - 1]) >> low_bits == column) --begin;
    while (end < n && lay.key(data[end]) >> low_bits == column) ++end;
    sort_bucket(lay, data + begin, tmp + begin, end - begin, low_bits, hist_buffer);
    i = end - 1;  // the next column starts above this one's keys
    prev = lay.key(data[i]);
  }
}

// Passes 2-5. fill(begin, end, emit) runs pass 2 over rows [begin, end), calling emit(row, dense
// key) per row. The sorted points end up in `sorted`, so point2voxel (written in pass 5 in point
// order) may alias `elems`, and (packed layout) point_order may alias `sorted`: each entry is read
// before it is overwritten.
template <typename L, typename Fill>
void sort_and_emit(const L& lay, const DenseKey& dk, int64_t n, int64_t num_chunks, const Fill& fill,
                   typename L::Elem* elems, typename L::Elem* sorted, int64_t* p2v_ptr, int64_t* order_ptr,
                   at::Tensor& coords, at::Tensor& counts, const at::TensorOptions& long_opts,
                   const at::TensorOptions& int_opts) {
  using Elem = typename L::Elem;
  std::vector<int64_t> bucket_begin, bucket_voxels;
  int64_t tasks = 1;
  std::vector<int64_t> task_begin;
  if (num_chunks == 1) {
    // Serial: one LSD radix sort of everything. Pass 2 writes the elements and counts every digit
    // in the same read, into whichever buffer makes the last pass land in `sorted` (no copies).
    // When radix passes over the bits above z alone are fewer, they sort by column and
    // sort_columns puts each column in order.
    DigitPlan plan = plan_digits(dk.bits, n);
    const int z_bits = dk.width[3];
    const DigitPlan column_plan = plan_digits(dk.bits - z_bits, n);
    const bool by_column = z_bits > 0 && column_plan.digits < plan.digits;
    if (by_column) {
      plan = column_plan;
      plan.low_bits = z_bits;
    }
    std::vector<uint32_t> hist(static_cast<size_t>(std::max(plan.digits, 1)) << plan.digit_bits, 0u);
    Elem* first = plan.digits % 2 == 0 ? sorted : elems;
    dispatch_digits(plan, [&](auto kDigits) {
      uint32_t* h = hist.data();
      fill(0, n, [&](int64_t i, uint64_t key) {
        const Elem e = lay.make(key, static_cast<uint64_t>(i));
        first[i] = e;
        count_digits<kDigits()>(lay, e, plan, h);
      });
    });
    radix_passes(lay, first, first == sorted ? elems : sorted, n, plan, hist.data(), /*skip_constant=*/false);
    if (by_column) sort_columns(lay, sorted, elems, n, z_bits, hist);
    int64_t heads = 1;
    for (int64_t i = 1; i < n; ++i) heads += lay.key(sorted[i]) != lay.key(sorted[i - 1]);
    bucket_begin = {0, n};
    bucket_voxels = {0, heads};
    task_begin = {0, 1};
  } else {
    // Parallel: a stable partition by the top bits (MSD) into enough buckets to balance the
    // threads, then each bucket sorted on its own (LSD on the rest).
    const int top_bits = std::min(dk.bits, bit_width(static_cast<uint64_t>(at::get_num_threads()) * 64));
    const int inner_bits = dk.bits - top_bits;
    const int64_t num_buckets = int64_t(1) << top_bits;
    // Pass 2: elements + per-chunk histogram of the top bits.
    std::vector<int64_t> offset(num_chunks * num_buckets, 0);
    for_each_chunk(n, num_chunks, [&](int64_t c, int64_t begin, int64_t end) {
      int64_t* h = offset.data() + c * num_buckets;
      fill(begin, end, [&](int64_t i, uint64_t key) {
        elems[i] = lay.make(key, static_cast<uint64_t>(i));
        ++h[key >> inner_bits];
      });
    });
    // Bucket start positions; chunk c's rows of bucket d follow chunk c-1's (a stable partition).
    bucket_begin.assign(num_buckets + 1, 0);
    int64_t running = 0;
    for (int64_t d = 0; d < num_buckets; ++d) {
      bucket_begin[d] = running;
      for (int64_t c = 0; c < num_chunks; ++c) {
        const int64_t count = offset[c * num_buckets + d];
        offset[c * num_buckets + d] = running;
        running += count;
      }
    }
    bucket_begin[num_buckets] = running;
    // Pass 3: partition into `sorted`.
    for_each_chunk(n, num_chunks, [&](int64_t c, int64_t begin, int64_t end) {
      int64_t* o = offset.data() + c * num_buckets;
      for (int64_t i = begin; i < end; ++i) {
        const Elem e = elems[i];
        sorted[o[lay.key(e) >> inner_bits]++] = e;
      }
    });
    // Buckets go to tasks in contiguous runs of about equal point counts (LiDAR density is very
    // uneven, so equal bucket counts would not balance).
    tasks = std::max<int64_t>(1, std::min<int64_t>(at::get_num_threads() * 4, n / 8192));
    task_begin.assign(tasks + 1, num_buckets);
    for (int64_t t = 0, d = 0; t < tasks; ++t) {
      while (d < num_buckets && bucket_begin[d] < n * t / tasks) ++d;
      task_begin[t] = d;
    }
    task_begin[0] = 0;
    // Pass 4: sort each bucket in place (`elems` as ping-pong space) and count its voxels.
    bucket_voxels.assign(num_buckets + 1, 0);
    at::parallel_for(0, tasks, 1, [&](int64_t tb, int64_t te) {
      std::vector<uint32_t> hist;
      for (int64_t d = task_begin[tb]; d < task_begin[te]; ++d) {
        const int64_t b = bucket_begin[d], e = bucket_begin[d + 1];
        if (b == e) continue;
        sort_bucket(lay, sorted + b, elems + b, e - b, inner_bits, hist);
        int64_t heads = 1;
        for (int64_t i = b + 1; i < e; ++i) heads += lay.key(sorted[i]) != lay.key(sorted[i - 1]);
        bucket_voxels[d + 1] = heads;
      }
    });
    for (int64_t d = 0; d < num_buckets; ++d) bucket_voxels[d + 1] += bucket_voxels[d];
  }
  const int64_t m = bucket_voxels.back();

  // Pass 5: outputs. Buckets never share a key, so voxel ids are bucket offsets + local ranks.
  coords = at::empty({m, 4}, int_opts);
  counts = at::empty({m}, long_opts);
  int32_t* coords_ptr = coords.data_ptr<int32_t>();
  int64_t* counts_ptr = counts.data_ptr<int64_t>();
  at::parallel_for(0, tasks, 1, [&](int64_t tb, int64_t te) {
    // Local copies: stores through int32_t* could alias a DenseKey member and force reloads.
    const int sb = dk.shift[0], sx = dk.shift[1], sy = dk.shift[2];
    const uint64_t mx = (uint64_t(1) << dk.width[1]) - 1, my = (uint64_t(1) << dk.width[2]) - 1,
                   mz = (uint64_t(1) << dk.width[3]) - 1;
    const int64_t b0 = dk.min[0], x0 = dk.min[1], y0 = dk.min[2], z0 = dk.min[3];
    const int64_t first = bucket_begin[task_begin[tb]], last = bucket_begin[task_begin[te]];
    if (first == last) return;
    // Branch-free: about one point in four repeats the previous voxel, in no predictable pattern,
    // so every point rewrites its voxel's row and count (the last write is the right one).
    int64_t vid = bucket_voxels[task_begin[tb]] - 1;
    int64_t run_start = first;
    uint64_t prev = ~lay.key(sorted[first]);
    for (int64_t i = first; i < last; ++i) {
      const Elem e = sorted[i];
      const uint64_t key = lay.key(e);
      const bool head = key != prev;
      vid += head;
      run_start ^= (run_start ^ i) & -static_cast<int64_t>(head);  // a select the compiler keeps branch-free
      prev = key;
      int32_t* c = coords_ptr + 4 * vid;
      c[0] = static_cast<int32_t>((key >> sb) + b0);  // b is the top field: no mask
      c[1] = static_cast<int32_t>(((key >> sx) & mx) + x0);
      c[2] = static_cast<int32_t>(((key >> sy) & my) + y0);
      c[3] = static_cast<int32_t>((key & mz) + z0);
      counts_ptr[vid] = i + 1 - run_start;
      const uint64_t point = lay.index(e);
      p2v_ptr[point] = vid;
      order_ptr[i] = static_cast<int64_t>(point);
    }
  });
}

using VoxelizeOutput = std::tuple<at::Tensor, at::Tensor, at::Tensor, at::Tensor>;

template <typename scalar_t>
VoxelizeOutput voxelize_cpu_impl(const at::Tensor& points, const at::Tensor& batch, const at::Tensor& voxel_size) {
  const int64_t n = points.size(0);
  // One voxel_size row applies to every sample; otherwise row b belongs to sample b.
  const bool shared_size = voxel_size.size(0) == 1;
  const int64_t num_samples = shared_size ? kBatchMaxSamples : voxel_size.size(0);
  const auto vs = voxel_size.to(at::kDouble).contiguous();
  const double* vs_ptr = vs.data_ptr<double>();
  const auto long_opts = points.options().dtype(at::kLong);
  const auto int_opts = points.options().dtype(at::kInt);

  // point2voxel's buffer holds the keys (and is the sort's ping-pong space) until pass 5 writes it,
  // and point_order's holds the sorted points (packed layout): no scratch buffer of size N.
  auto point2voxel = at::empty({n}, long_opts);
  auto point_order = at::empty({n}, long_opts);
  int64_t* p2v_ptr = point2voxel.data_ptr<int64_t>();
  int64_t* order_ptr = point_order.data_ptr<int64_t>();
  const int64_t num_chunks = pick_num_chunks(n);
  const scalar_t* pts = points.data_ptr<scalar_t>();
  const int64_t* bat = batch.data_ptr<int64_t>();
  const int64_t ps0 = points.stride(0), ps1 = points.stride(1), bs = batch.stride(0);

  // Pass 1: batch range, bounding boxes, bad rows.
  const int64_t num_boxes = shared_size ? 1 : num_samples;
  std::vector<ChunkExtent> extents(num_chunks);
  std::vector<Box> boxes(num_chunks * num_boxes);
  for_each_chunk(n, num_chunks, [&](int64_t c, int64_t begin, int64_t end) {
    Box* chunk_boxes = boxes.data() + c * num_boxes;
    if (shared_size && ps1 == 1 && ps0 == 3) {
      extent_pass_rows<scalar_t, 3>(pts, bat, bs, num_samples, begin, end, chunk_boxes[0], extents[c]);
    } else if (shared_size && ps1 == 1 && ps0 == 4) {
      extent_pass_rows<scalar_t, 4>(pts, bat, bs, num_samples, begin, end, chunk_boxes[0], extents[c]);
    } else if (shared_size) {
      extent_pass<scalar_t, true>(pts, ps0, ps1, bat, bs, num_samples, begin, end, chunk_boxes, extents[c]);
    } else {
      extent_pass<scalar_t, false>(pts, ps0, ps1, bat, bs, num_samples, begin, end, chunk_boxes, extents[c]);
    }
  });
  bool bad = false;
  int64_t b_lo = INT64_MAX, b_hi = INT64_MIN;
  for (const ChunkExtent& e : extents) {
    bad |= e.bad;
    b_lo = std::min(b_lo, e.b_lo), b_hi = std::max(b_hi, e.b_hi);
  }
  // Quotient range over all samples, each box divided by its own sample's size (exactly).
  double q_lo[3] = {HUGE_VAL, HUGE_VAL, HUGE_VAL}, q_hi[3] = {-HUGE_VAL, -HUGE_VAL, -HUGE_VAL};
  for (int64_t c = 0; c < num_chunks && !bad; ++c) {
    for (int64_t k = 0; k < num_boxes; ++k) {
      const Box& box = boxes[c * num_boxes + k];
      if (!(box.lo[0] <= box.hi[0])) continue;  // no rows of this sample in this chunk
      for (int d = 0; d < 3; ++d) {
        q_lo[d] = std::min(q_lo[d], box.lo[d] / vs_ptr[3 * k + d]);
        q_hi[d] = std::max(q_hi[d], box.hi[d] / vs_ptr[3 * k + d]);
      }
    }
  }
  constexpr double q_min = static_cast<double>(kCoordMin), q_max = static_cast<double>(kCoordMax + 1);
  for (int d = 0; d < 3; ++d) bad |= !(q_lo[d] >= q_min && q_hi[d] < q_max);  // also catches +-inf
  if (bad) report_voxelize_error<scalar_t>(points, batch, vs_ptr, shared_size, num_samples);

  DenseKey dk;
  dk.min[0] = b_lo;
  int64_t hi[4] = {b_hi, 0, 0, 0};
  for (int d = 0; d < 3; ++d) {
    dk.min[d + 1] = floor_to_int(q_lo[d]);
    hi[d + 1] = floor_to_int(q_hi[d]);
  }
  dk.bits = 0;
  for (int f = 3; f >= 0; --f) {
    dk.width[f] = bit_width(static_cast<uint64_t>(hi[f] - dk.min[f]));
    dk.shift[f] = dk.bits;
    dk.bits += dk.width[f];
  }

  // Reciprocal sizes for pass 2's multiply; a size whose reciprocal is not a normal double
  // (beyond ~1e308 or below ~1e-308) would break the 2^-36 bound, so then every row divides.
  std::vector<double> recip(3 * (shared_size ? 1 : voxel_size.size(0)));
  bool normal = true;
  for (size_t j = 0; j < recip.size(); ++j) {
    recip[j] = 1.0 / vs_ptr[j];
    normal &= std::isnormal(recip[j]);
  }
  if (!normal) std::fill(recip.begin(), recip.end(), 0.0);
  auto fill = [&](int64_t begin, int64_t end, const auto& emit) {
    FieldSpan span;
#if defined(__SSE2__)
    const bool one_sample = dk.width[0] == 0;
    if (shared_size && ps1 == 1 && ps0 == 3) {
      span = one_sample ? key_pass_rows<scalar_t, 3, true>(pts, bat, bs, vs_ptr, recip.data(), dk, begin, end, emit)
                        : key_pass_rows<scalar_t, 3, false>(pts, bat, bs, vs_ptr, recip.data(), dk, begin, end, emit);
    } else if (shared_size && ps1 == 1 && ps0 == 4) {
      span = one_sample ? key_pass_rows<scalar_t, 4, true>(pts, bat, bs, vs_ptr, recip.data(), dk, begin, end, emit)
                        : key_pass_rows<scalar_t, 4, false>(pts, bat, bs, vs_ptr, recip.data(), dk, begin, end, emit);
    } else
#endif
    if (shared_size) {
      span = key_pass<scalar_t, true>(pts, ps0, ps1, bat, bs, vs_ptr, recip.data(), dk, begin, end, emit);
    } else {
      span = key_pass<scalar_t, false>(pts, ps0, ps1, bat, bs, vs_ptr, recip.data(), dk, begin, end, emit);
    }
    // Cheap insurance for the boundary argument above: a field offset outside [0, 2^width)
    // would corrupt its neighbours in the packed key (parallel_for rethrows on the caller).
    TORCH_CHECK((span.b >> dk.width[0]) == 0 && (span.x >> dk.width[1]) == 0 && (span.y >> dk.width[2]) == 0 &&
                    (span.z >> dk.width[3]) == 0,
                "m3net.voxelize: internal error: a voxel index left the range its bounding box allows");
  };
  const int index_bits = bit_width(static_cast<uint64_t>(n - 1));
  at::Tensor coords, counts;
  if (dk.bits + index_bits <= 64) {
    sort_and_emit(PackedLayout{index_bits}, dk, n, num_chunks, fill, reinterpret_cast<uint64_t*>(p2v_ptr),
                  reinterpret_cast<uint64_t*>(order_ptr), p2v_ptr, order_ptr, coords, counts, long_opts, int_opts);
  } else {
    using Elem = PairLayout::Elem;
    std::unique_ptr<Elem[]> elems(new Elem[n]), sorted(new Elem[n]);
    sort_and_emit(PairLayout{}, dk, n, num_chunks, fill, elems.get(), sorted.get(), p2v_ptr, order_ptr, coords,
                  counts, long_opts, int_opts);
  }
  return {coords, point2voxel, counts, point_order};
}

}  // namespace

VoxelizeOutput voxelize_cpu(const at::Tensor& points, const at::Tensor& batch, const at::Tensor& voxel_size) {
  check_voxelize_inputs(points, batch, voxel_size);
  check_voxel_size_values(voxel_size);
  if (points.size(0) == 0) {
    const auto long_opts = points.options().dtype(at::kLong);
    return {at::empty({0, 4}, points.options().dtype(at::kInt)), at::empty({0}, long_opts), at::empty({0}, long_opts),
            at::empty({0}, long_opts)};
  }
  VoxelizeOutput out;
  AT_DISPATCH_FLOATING_TYPES(points.scalar_type(), "voxelize_cpu", [&] {
    out = voxelize_cpu_impl<scalar_t>(points, batch, voxel_size);
  });
  return out;
}

TORCH_LIBRARY_IMPL(m3net, CPU, m) { m.impl("voxelize", &voxelize_cpu); }

}  // namespace m3net
