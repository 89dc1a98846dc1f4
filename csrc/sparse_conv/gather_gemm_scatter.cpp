// Sparse convolution as gather -> grouped GEMM -> scatter-add (see sparse_conv.h for the layout).
// The pipeline is written once here against ATen GEMMs and two row kernels; this file also holds
// the CPU row kernels (at::parallel_for) and the CPU registration.
#include <ATen/ATen.h>
#include <ATen/Dispatch.h>
#include <ATen/OpMathType.h>
#include <ATen/Parallel.h>
#include <ATen/record_function.h>
#include <torch/library.h>

#include <cstring>

#include "sparse_conv.h"

namespace m3net {

SlotLayout make_slot_layout(at::IntArrayRef group_slots, at::IntArrayRef group_rows, const char* op) {
  TORCH_CHECK_VALUE(group_slots.size() == group_rows.size(), op, ": `group_slots` has ", group_slots.size(),
                    " entries but `group_rows` has ", group_rows.size());
  SlotLayout layout;
  layout.group_slots.assign(group_slots.begin(), group_slots.end());
  layout.group_rows.assign(group_rows.begin(), group_rows.end());
  for (size_t g = 0; g < group_slots.size(); ++g) {
    TORCH_CHECK_VALUE(group_slots[g] >= 1 && group_rows[g] >= 0, op, ": group ", g, " has ", group_slots[g],
                      " slots of ", group_rows[g], " rows; need >= 1 slot and >= 0 rows");
    layout.num_slots += group_slots[g];
    layout.num_rows += group_slots[g] * group_rows[g];
  }
  return layout;
}

void check_sparse_conv_inputs(const at::Tensor& feats, const at::Tensor& weight, const at::Tensor& in_idx,
                              const at::Tensor& out_idx, const at::Tensor& slot_kernel,
                              const SlotLayout& layout, int64_t num_out, int64_t identity_offset,
                              const char* op) {
  const auto dt = feats.scalar_type();
  TORCH_CHECK_VALUE(dt == at::kFloat || dt == at::kDouble || dt == at::kHalf || dt == at::kBFloat16, op,
                    ": `feats` must be float32/float64/float16/bfloat16, got ", c10::toString(dt));
  check_dim(feats, 2, op, "feats");
  check_dim(weight, 3, op, "weight");
  TORCH_CHECK_VALUE(weight.scalar_type() == dt, op, ": `weight` is ", c10::toString(weight.scalar_type()),
                    " but `feats` is ", c10::toString(dt), "; cast them to one dtype");
  TORCH_CHECK_VALUE(weight.size(1) == feats.size(1), op, ": `weight` is [K, Cin, Cout] = ", weight.sizes(),
                    " but `feats` has ", feats.size(1), " channels");
  check_dtype(in_idx, at::kInt, op, "in_idx");
  check_dtype(out_idx, at::kInt, op, "out_idx");
  check_dim(in_idx, 1, op, "in_idx");
  check_dim(out_idx, 1, op, "out_idx");
  check_dtype(slot_kernel, at::kLong, op, "slot_kernel");
  check_dim(slot_kernel, 1, op, "slot_kernel");
  for (const auto* t : {&weight, &in_idx, &out_idx, &slot_kernel}) {
    check_same_device(feats, *t, op, "feats", "weight/in_idx/out_idx/slot_kernel");
  }
  TORCH_CHECK_VALUE(in_idx.size(0) == layout.num_rows && out_idx.size(0) == layout.num_rows, op,
                    ": the groups describe ", layout.num_rows, " pair rows but in_idx has ", in_idx.size(0),
                    " and out_idx ", out_idx.size(0));
  TORCH_CHECK_VALUE(slot_kernel.size(0) == layout.num_slots, op, ": the groups describe ", layout.num_slots,
                    " slots but slot_kernel has ", slot_kernel.size(0), " entries");
  TORCH_CHECK_VALUE(num_out >= 0, op, ": `num_out` must be >= 0, got ", num_out);
  TORCH_CHECK_VALUE(identity_offset >= -1 && identity_offset < weight.size(0), op,
                    ": `identity_offset` must be -1 or a weight index in [0, ", weight.size(0), "), got ",
                    identity_offset);
  TORCH_CHECK_VALUE(identity_offset < 0 || num_out == feats.size(0), op,
                    ": an identity offset maps rows to themselves, so num_out (", num_out,
                    ") must equal the number of input rows (", feats.size(0), ")");
  TORCH_CHECK_VALUE(feats.size(0) < (int64_t(1) << 31) && num_out < (int64_t(1) << 31), op,
                    ": at most 2^31 - 1 rows per tensor");
}

namespace {

enum class GemmKind {
  kRowsTimesWeight,           // out[slot] = rows[slot] @ w[slot]         [L, A] @ [A, B]
  kRowsTimesWeightTransposed, // out[slot] = rows[slot] @ w[slot]^T       [L, B] @ [B, A]
};

// out[rows of group g] = rows[group g] (as [S_g, L_g, C]) @ w[slots of g] for every group.
at::Tensor grouped_bmm(const at::Tensor& rows, const at::Tensor& w, const SlotLayout& layout, GemmKind kind) {
  RECORD_FUNCTION("m3net::gemm", std::vector<c10::IValue>());
  const int64_t out_channels = kind == GemmKind::kRowsTimesWeight ? w.size(2) : w.size(1);
  auto out = at::empty({layout.num_rows, out_channels}, rows.options());
  int64_t row = 0, slot = 0;
  for (size_t g = 0; g < layout.group_slots.size(); ++g) {
    const int64_t s = layout.group_slots[g], l = layout.group_rows[g];
    if (l > 0) {
      auto a = rows.narrow(0, row, s * l).view({s, l, rows.size(1)});
      auto b = w.narrow(0, slot, s);
      if (kind == GemmKind::kRowsTimesWeightTransposed) b = b.transpose(1, 2);
      auto dst = out.narrow(0, row, s * l).view({s, l, out_channels});
      at::bmm_out(dst, a, b);
    }
    row += s * l;
    slot += s;
  }
  return out;
}

// grad_w[slot] = a[slot]^T @ b[slot] for every slot: [S, A, B].
at::Tensor grouped_weight_grad(const at::Tensor& a, const at::Tensor& b, const SlotLayout& layout) {
  RECORD_FUNCTION("m3net::gemm", std::vector<c10::IValue>());
  auto out = at::empty({layout.num_slots, a.size(1), b.size(1)}, a.options());
  int64_t row = 0, slot = 0;
  for (size_t g = 0; g < layout.group_slots.size(); ++g) {
    const int64_t s = layout.group_slots[g], l = layout.group_rows[g];
    auto dst = out.narrow(0, slot, s);
    if (l > 0) {
      auto ag = a.narrow(0, row, s * l).view({s, l, a.size(1)}).transpose(1, 2);
      auto bg = b.narrow(0, row, s * l).view({s, l, b.size(1)});
      at::bmm_out(dst, ag, bg);
    } else {
      dst.zero_();
    }
    row += s * l;
    slot += s;
  }
  return out;
}

at::Tensor gather(const RowKernels& kernels, const at::Tensor& src, const at::Tensor& idx) {
  RECORD_FUNCTION("m3net::gather", std::vector<c10::IValue>());
  return kernels.gather(src, idx);
}

// acc[idx[q]] += src[q]: per slot without atomics (deterministic), or one atomic launch.
void scatter(const RowKernels& kernels, const at::Tensor& src, const at::Tensor& idx, at::Tensor& acc,
             const SlotLayout& layout, bool deterministic) {
  RECORD_FUNCTION("m3net::scatter", std::vector<c10::IValue>());
  if (!deterministic && kernels.has_atomic_scatter) {
    kernels.scatter_add(src, idx, acc, 0, layout.num_rows, /*atomic=*/true);
    return;
  }
  int64_t row = 0;
  for (size_t g = 0; g < layout.group_slots.size(); ++g) {
    for (int64_t s = 0; s < layout.group_slots[g]; ++s) {
      const int64_t l = layout.group_rows[g];
      if (l > 0) kernels.scatter_add(src, idx, acc, row, row + l, /*atomic=*/false);
      row += l;
    }
  }
}

// Rows of `input` times weight[k] (or its transpose) into a fresh accumulator of `rows` rows.
at::Tensor identity_term(const at::Tensor& input, const at::Tensor& weight_k, int64_t rows, int64_t channels,
                         bool transpose_weight, at::ScalarType acc_dtype) {
  if (weight_k.defined()) {
    RECORD_FUNCTION("m3net::gemm", std::vector<c10::IValue>());
    auto prod = at::mm(input, transpose_weight ? weight_k.t() : weight_k);
    return prod.scalar_type() == acc_dtype ? prod : prod.to(acc_dtype);
  }
  return at::zeros({rows, channels}, input.options().dtype(acc_dtype));
}

}  // namespace

at::Tensor sparse_conv_forward(const at::Tensor& feats_in, const at::Tensor& weight_in, const at::Tensor& in_idx,
                               const at::Tensor& out_idx, const at::Tensor& slot_kernel,
                               at::IntArrayRef group_slots, at::IntArrayRef group_rows, int64_t num_out,
                               int64_t identity_offset, bool deterministic, const RowKernels& kernels) {
  constexpr const char* op = "m3net.sparse_conv";
  const SlotLayout layout = make_slot_layout(group_slots, group_rows, op);
  check_sparse_conv_inputs(feats_in, weight_in, in_idx, out_idx, slot_kernel, layout, num_out, identity_offset, op);
  const auto feats = feats_in.contiguous();
  const auto weight = weight_in.contiguous();
  const auto acc_dtype = accumulate_dtype(feats.scalar_type());
  const int64_t out_channels = weight.size(2);
  auto acc = identity_term(feats, identity_offset >= 0 ? weight.select(0, identity_offset) : at::Tensor(),
                           num_out, out_channels, /*transpose_weight=*/false, acc_dtype);
  if (layout.num_rows > 0 && out_channels > 0) {
    const auto rows = gather(kernels, feats, in_idx);
    const auto slot_weight = weight.index_select(0, slot_kernel);
    const auto products = grouped_bmm(rows, slot_weight, layout, GemmKind::kRowsTimesWeight);
    scatter(kernels, products, out_idx, acc, layout, deterministic);
  }
  return acc.scalar_type() == feats.scalar_type() ? acc : acc.to(feats.scalar_type());
}

std::tuple<at::Tensor, at::Tensor> sparse_conv_backward(
    const at::Tensor& grad_out_in, const at::Tensor& feats_in, const at::Tensor& weight_in, const at::Tensor& in_idx,
    const at::Tensor& out_idx, const at::Tensor& slot_kernel, at::IntArrayRef group_slots,
    at::IntArrayRef group_rows, int64_t identity_offset, bool deterministic, std::array<bool, 2> output_mask,
    const RowKernels& kernels) {
  constexpr const char* op = "m3net._sparse_conv_backward";
  const SlotLayout layout = make_slot_layout(group_slots, group_rows, op);
  check_sparse_conv_inputs(feats_in, weight_in, in_idx, out_idx, slot_kernel, layout, grad_out_in.size(0),
                           identity_offset, op);
  TORCH_CHECK_VALUE(grad_out_in.dim() == 2 && grad_out_in.size(1) == weight_in.size(2), op,
                    ": `grad_out` must be [num_out, Cout=", weight_in.size(2), "], got ", grad_out_in.sizes());
  const auto feats = feats_in.contiguous();
  const auto weight = weight_in.contiguous();
  const auto grad_out = grad_out_in.to(feats.scalar_type()).contiguous();
  const auto acc_dtype = accumulate_dtype(feats.scalar_type());
  const int64_t num_in = feats.size(0), in_channels = feats.size(1);
  const bool has_pairs = layout.num_rows > 0 && in_channels > 0 && weight.size(2) > 0;
  const auto gathered_grad = has_pairs ? gather(kernels, grad_out, out_idx) : at::Tensor();

  // Outputs not asked for come back as empty [0] tensors (a schema `Tensor` is never None).
  at::Tensor grad_feats = at::empty({0}, feats.options()), grad_weight = at::empty({0}, weight.options());
  if (output_mask[0]) {
    auto acc = identity_term(grad_out, identity_offset >= 0 ? weight.select(0, identity_offset) : at::Tensor(),
                             num_in, in_channels, /*transpose_weight=*/true, acc_dtype);
    if (has_pairs) {
      const auto slot_weight = weight.index_select(0, slot_kernel);
      const auto products = grouped_bmm(gathered_grad, slot_weight, layout, GemmKind::kRowsTimesWeightTransposed);
      scatter(kernels, products, in_idx, acc, layout, deterministic);
    }
    grad_feats = acc.scalar_type() == feats.scalar_type() ? acc : acc.to(feats.scalar_type());
  }
  if (output_mask[1]) {
    grad_weight = at::zeros_like(weight);
    if (has_pairs) {
      const auto rows = gather(kernels, feats, in_idx);
      grad_weight.index_copy_(0, slot_kernel, grouped_weight_grad(rows, gathered_grad, layout));
    }
    if (identity_offset >= 0) {
      RECORD_FUNCTION("m3net::gemm", std::vector<c10::IValue>());
      grad_weight.select(0, identity_offset).add_(at::mm(feats.t(), grad_out));
    }
  }
  return {grad_feats, grad_weight};
}

// ---- CPU row kernels ------------------------------------------------------------------------
namespace {

void check_rows_in_range(const int32_t* idx, int64_t begin, int64_t end, int64_t bound, const char* what) {
  for (int64_t q = begin; q < end; ++q) {
    TORCH_CHECK_VALUE(idx[q] >= -1 && idx[q] < bound, "m3net.sparse_conv: ", what, "[", q, "] = ", idx[q],
                      " is outside [-1, ", bound, "); the kernel map does not belong to these features");
  }
}

at::Tensor gather_cpu(const at::Tensor& src, const at::Tensor& idx_in) {
  const auto idx = idx_in.contiguous();
  const int64_t q = idx.size(0), n = src.size(0);
  auto dst = at::empty({q, src.size(1)}, src.options());
  const int64_t row_bytes = src.size(1) * src.element_size();
  const int32_t* ip = idx.data_ptr<int32_t>();
  const char* s = static_cast<const char*>(src.const_data_ptr());
  char* d = static_cast<char*>(dst.data_ptr());
  at::parallel_for(0, q, 1024, [&](int64_t begin, int64_t end) {
    check_rows_in_range(ip, begin, end, n, "in_idx/out_idx");
    for (int64_t r = begin; r < end; ++r) {
      if (ip[r] >= 0) {
        std::memcpy(d + r * row_bytes, s + ip[r] * row_bytes, row_bytes);
      } else {
        std::memset(d + r * row_bytes, 0, row_bytes);
      }
    }
  });
  return dst;
}

void scatter_add_cpu(const at::Tensor& src, const at::Tensor& idx_in, at::Tensor& acc, int64_t begin, int64_t end,
                     bool /*atomic: never requested, has_atomic_scatter is false*/) {
  const auto idx = idx_in.contiguous();
  const int32_t* ip = idx.data_ptr<int32_t>();
  const int64_t channels = src.size(1), bound = acc.size(0);
  check_rows_in_range(ip, begin, end, bound, "in_idx/out_idx");
  AT_DISPATCH_FLOATING_TYPES_AND2(at::kHalf, at::kBFloat16, src.scalar_type(), "sparse_conv_scatter_cpu", [&] {
    using acc_t = at::opmath_type<scalar_t>;
    TORCH_INTERNAL_ASSERT(acc.scalar_type() == c10::CppTypeToScalarType<acc_t>::value);
    const scalar_t* sp = src.const_data_ptr<scalar_t>();
    acc_t* ap = acc.data_ptr<acc_t>();
    // Rows of one slot target distinct output rows, so the threads never write the same row.
    at::parallel_for(begin, end, 512, [&](int64_t b, int64_t e) {
      for (int64_t r = b; r < e; ++r) {
        if (ip[r] < 0) continue;
        const scalar_t* row = sp + r * channels;
        acc_t* out = ap + static_cast<int64_t>(ip[r]) * channels;
        for (int64_t c = 0; c < channels; ++c) out[c] += static_cast<acc_t>(row[c]);
      }
    });
  });
}

const RowKernels kCpuRowKernels{&gather_cpu, &scatter_add_cpu, /*has_atomic_scatter=*/false};

at::Tensor sparse_conv_cpu(const at::Tensor& feats, const at::Tensor& weight, const at::Tensor& in_idx,
                           const at::Tensor& out_idx, const at::Tensor& slot_kernel, at::IntArrayRef group_slots,
                           at::IntArrayRef group_rows, int64_t num_out, int64_t identity_offset, bool deterministic) {
  return sparse_conv_forward(feats, weight, in_idx, out_idx, slot_kernel, group_slots, group_rows, num_out,
                             identity_offset, deterministic, kCpuRowKernels);
}

std::tuple<at::Tensor, at::Tensor> sparse_conv_backward_cpu(
    const at::Tensor& grad_out, const at::Tensor& feats, const at::Tensor& weight, const at::Tensor& in_idx,
    const at::Tensor& out_idx, const at::Tensor& slot_kernel, at::IntArrayRef group_slots,
    at::IntArrayRef group_rows, int64_t identity_offset, bool deterministic, std::array<bool, 2> output_mask) {
  return sparse_conv_backward(grad_out, feats, weight, in_idx, out_idx, slot_kernel, group_slots, group_rows,
                              identity_offset, deterministic, output_mask, kCpuRowKernels);
}

}  // namespace

TORCH_LIBRARY_IMPL(m3net, CPU, m) {
  m.impl("sparse_conv", &sparse_conv_cpu);
  m.impl("_sparse_conv_backward", &sparse_conv_backward_cpu);
}

}  // namespace m3net
