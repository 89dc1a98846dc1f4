// CPU point <-> voxel transfer: deterministic segment reductions (sum / mean / max), their max
// backward, and row gathers, multi-threaded with at::parallel_for.
#include <ATen/ATen.h>
#include <ATen/OpMathType.h>
#include <ATen/Parallel.h>
#include <torch/library.h>

#include <cmath>
#include <cstring>
#include <optional>
#include <vector>

#include "m3net/checks.h"
#include "segments.h"

namespace m3net {
namespace {

// The stable grouping of rows by segment as a counting sort: O(N + S), no comparison sort.
// `index` values are already checked to lie in [0, S).
SegmentLayout counting_sort_layout(const at::Tensor& index_in, int64_t num_segments) {
  const auto index = index_in.contiguous();
  const int64_t n = index.size(0);
  SegmentLayout layout;
  layout.offsets = at::zeros({num_segments + 1}, index.options());
  layout.order = at::empty({n}, index.options());
  const int64_t* idx = index.data_ptr<int64_t>();
  int64_t* off = layout.offsets.data_ptr<int64_t>();
  int64_t* order = layout.order.data_ptr<int64_t>();
  for (int64_t i = 0; i < n; ++i) ++off[idx[i] + 1];
  for (int64_t s = 0; s < num_segments; ++s) off[s + 1] += off[s];
  std::vector<int64_t> next(off, off + num_segments);
  for (int64_t i = 0; i < n; ++i) order[next[idx[i]]++] = i;
  return layout;
}

template <typename acc_t>
inline bool is_nan(acc_t v) {
  return v != v;
}

std::tuple<at::Tensor, at::Tensor> segment_reduce_cpu(const at::Tensor& src_in, const at::Tensor& index,
                                                      int64_t num_segments, c10::string_view reduce_name,
                                                      const std::optional<at::Tensor>& order_in,
                                                      const std::optional<at::Tensor>& offsets_in) {
  const Reduce reduce = parse_reduce(std::string(reduce_name));
  const bool grouped = check_segment_reduce_inputs(src_in, index, num_segments, order_in, offsets_in);
  const auto src = src_in.contiguous();
  const int64_t channels = src.size(1);
  auto out = at::zeros({num_segments, channels}, src.options());
  auto argmax = reduce == Reduce::Max ? at::full({num_segments, channels}, -1, index.options())
                                      : at::empty({0}, index.options());
  if (num_segments == 0 || src.size(0) == 0 || channels == 0) return {out, argmax};
  const auto layout = grouped ? SegmentLayout{order_in->contiguous(), offsets_in->contiguous()}
                              : counting_sort_layout(index, num_segments);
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
          // The first maximum in row order; a NaN is the maximum (it propagates, as in
          // torch.scatter_reduce(amax)), and the first NaN of the segment is its argmax.
          int64_t* a = am + seg * channels;
          for (int64_t ch = 0; ch < channels; ++ch) {
            acc[ch] = static_cast<acc_t>(s[order[b] * channels + ch]);
            a[ch] = order[b];
          }
          for (int64_t k = b + 1; k < e; ++k) {
            const scalar_t* row = s + order[k] * channels;
            for (int64_t ch = 0; ch < channels; ++ch) {
              const acc_t v = static_cast<acc_t>(row[ch]);
              if ((v > acc[ch] || is_nan(v)) && !is_nan(acc[ch])) {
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

// order/offsets are only the grouping of `index` for the backward pass (a segment sum).
at::Tensor gather_rows_cpu(const at::Tensor& src_in, const at::Tensor& index, const std::optional<at::Tensor>&,
                           const std::optional<at::Tensor>&) {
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

// grad_src[argmax[s, c], c] += grad_out[s, c]. Threads own disjoint channels and walk the segments
// in order, so even argmax tables with repeated rows (not produced by segment_reduce) give a
// defined, deterministic sum.
at::Tensor segment_max_backward_cpu(const at::Tensor& grad_out_in, const at::Tensor& argmax_in, int64_t num_rows) {
  check_segment_max_backward_inputs(grad_out_in, argmax_in, num_rows);
  const auto grad_out = grad_out_in.contiguous();
  const auto argmax = argmax_in.contiguous();
  const int64_t segments = grad_out.size(0), channels = grad_out.size(1);
  auto grad_src = at::zeros({num_rows, channels}, grad_out.options());
  if (segments == 0 || channels == 0) return grad_src;
  const int64_t* a = argmax.data_ptr<int64_t>();
  AT_DISPATCH_FLOATING_TYPES_AND2(at::kHalf, at::kBFloat16, grad_out.scalar_type(), "segment_max_backward_cpu", [&] {
    const scalar_t* g = grad_out.data_ptr<scalar_t>();
    scalar_t* gs = grad_src.data_ptr<scalar_t>();
    at::parallel_for(0, channels, 1, [&](int64_t c_begin, int64_t c_end) {
      for (int64_t seg = 0; seg < segments; ++seg) {
        for (int64_t ch = c_begin; ch < c_end; ++ch) {
          const int64_t row = a[seg * channels + ch];
          if (row >= 0) gs[row * channels + ch] += g[seg * channels + ch];
        }
      }
    });
  });
  return grad_src;
}

}  // namespace

TORCH_LIBRARY_IMPL(m3net, CPU, m) {
  m.impl("segment_reduce", &segment_reduce_cpu);
  m.impl("gather_rows", &gather_rows_cpu);
  m.impl("_segment_max_backward", &segment_max_backward_cpu);
}

}  // namespace m3net
