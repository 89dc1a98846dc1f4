// Sparse convolution as gather -> grouped GEMM -> reduce (see sparse_conv.h for the layout).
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

at::Tensor gather(const RowKernels& kernels, const at::Tensor& src, const at::Tensor& idx, ConvOp op) {
  RECORD_FUNCTION("m3net::gather", std::vector<c10::IValue>());
  return kernels.gather(src, idx, op);
}

// Sum the product rows into their target rows (+ the identity term `base`, may be undefined):
// the output-stationary CSR reduction, or (deterministic == false, where the backend has one) a
// float-atomic scatter.
at::Tensor combine(const RowKernels& kernels, const at::Tensor& products, const at::Tensor& target_idx,
                   const at::Tensor& ptr, const at::Tensor& pos, const at::Tensor& base, int64_t rows,
                   int64_t channels, bool deterministic, ConvOp op) {
  RECORD_FUNCTION("m3net::scatter", std::vector<c10::IValue>());
  if (deterministic || kernels.atomic_scatter_add == nullptr) {
    return kernels.reduce(products, ptr, pos, base, rows, op);
  }
  const auto acc_dtype = accumulate_dtype(products.scalar_type());
  auto acc = base.defined() ? base.to(acc_dtype) : at::zeros({rows, channels}, products.options().dtype(acc_dtype));
  kernels.atomic_scatter_add(products, target_idx, acc, op);
  return acc.scalar_type() == products.scalar_type() ? acc : acc.to(products.scalar_type());
}

// input @ weight_k (or its transpose): the identity offset's contribution.
at::Tensor identity_term(const at::Tensor& input, const at::Tensor& weight, int64_t identity_offset,
                         bool transpose_weight) {
  if (identity_offset < 0) return at::Tensor();
  RECORD_FUNCTION("m3net::gemm", std::vector<c10::IValue>());
  const auto w = weight.select(0, identity_offset);
  return at::mm(input, transpose_weight ? w.t() : w);
}

}  // namespace

at::Tensor sparse_conv_forward(const at::Tensor& feats_in, const at::Tensor& weight_in, const PairLists& pairs,
                               at::IntArrayRef group_slots, at::IntArrayRef group_rows, int64_t num_out,
                               int64_t identity_offset, bool deterministic, const RowKernels& kernels) {
  constexpr ConvOp conv_op = ConvOp::kForward;
  const char* op = conv_op_name(conv_op);
  const SlotLayout layout = check_slot_layout(group_slots, group_rows, op);
  check_sparse_conv_inputs(feats_in, weight_in, pairs, layout, num_out, identity_offset, op);
  const auto feats = feats_in.contiguous();
  const auto weight = weight_in.contiguous();
  const int64_t out_channels = weight.size(2);
  const auto base = identity_term(feats, weight, identity_offset, /*transpose_weight=*/false);
  if (layout.num_rows == 0 || out_channels == 0) {
    return base.defined() ? base : at::zeros({num_out, out_channels}, feats.options());
  }
  const auto rows = gather(kernels, feats, pairs.in_idx, conv_op);
  const auto slot_weight = weight.index_select(0, pairs.slot_kernel);
  const auto products = grouped_bmm(rows, slot_weight, layout, GemmKind::kRowsTimesWeight);
  return combine(kernels, products, pairs.out_idx, pairs.out_ptr, pairs.out_pos, base, num_out, out_channels,
                 deterministic, conv_op);
}

std::tuple<at::Tensor, at::Tensor> sparse_conv_backward(
    const at::Tensor& grad_out_in, const at::Tensor& feats_in, const at::Tensor& weight_in, const PairLists& pairs,
    at::IntArrayRef group_slots, at::IntArrayRef group_rows, int64_t identity_offset, bool deterministic,
    std::array<bool, 2> output_mask, const RowKernels& kernels) {
  constexpr ConvOp conv_op = ConvOp::kBackward;
  const char* op = conv_op_name(conv_op);
  const SlotLayout layout = check_slot_layout(group_slots, group_rows, op);
  // grad_out's rank first: its row count is the num_out the other checks compare against.
  check_dim(grad_out_in, 2, op, "grad_out");
  check_sparse_conv_inputs(feats_in, weight_in, pairs, layout, grad_out_in.size(0), identity_offset, op);
  check_sparse_conv_grad_out(grad_out_in, weight_in, op);
  const auto feats = feats_in.contiguous();
  const auto weight = weight_in.contiguous();
  const auto grad_out = grad_out_in.to(feats.scalar_type()).contiguous();
  const int64_t num_in = feats.size(0), in_channels = feats.size(1);
  const bool has_pairs = layout.num_rows > 0 && in_channels > 0 && weight.size(2) > 0;
  const auto gathered_grad = has_pairs ? gather(kernels, grad_out, pairs.out_idx, conv_op) : at::Tensor();

  // Outputs not asked for come back as empty [0] tensors (a schema `Tensor` is never None).
  at::Tensor grad_feats = at::empty({0}, feats.options()), grad_weight = at::empty({0}, weight.options());
  if (output_mask[0]) {
    const auto base = identity_term(grad_out, weight, identity_offset, /*transpose_weight=*/true);
    if (has_pairs) {
      const auto slot_weight = weight.index_select(0, pairs.slot_kernel);
      const auto products = grouped_bmm(gathered_grad, slot_weight, layout, GemmKind::kRowsTimesWeightTransposed);
      grad_feats = combine(kernels, products, pairs.in_idx, pairs.in_ptr, pairs.in_pos, base, num_in, in_channels,
                           deterministic, conv_op);
    } else {
      grad_feats = base.defined() ? base : at::zeros({num_in, in_channels}, feats.options());
    }
  }
  if (output_mask[1]) {
    grad_weight = at::zeros_like(weight);
    if (has_pairs) {
      const auto rows = gather(kernels, feats, pairs.in_idx, conv_op);
      grad_weight.index_copy_(0, pairs.slot_kernel, grouped_weight_grad(rows, gathered_grad, layout));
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

// dst[r] = src[idx[r]], zeros where idx[r] == -1; every idx value is checked as it is read.
at::Tensor gather_cpu(const at::Tensor& src, const at::Tensor& idx_in, ConvOp op) {
  const auto idx = idx_in.contiguous();
  const int64_t q = idx.size(0), n = src.size(0);
  auto dst = at::empty({q, src.size(1)}, src.options());
  const int64_t row_bytes = src.size(1) * src.element_size();
  const int32_t* ip = idx.data_ptr<int32_t>();
  const char* s = static_cast<const char*>(src.const_data_ptr());
  char* d = static_cast<char*>(dst.data_ptr());
  at::parallel_for(0, q, 1024, [&](int64_t begin, int64_t end) {
    for (int64_t r = begin; r < end; ++r) {
      const int64_t i = ip[r];
      if (i >= 0 && i < n) {
        std::memcpy(d + r * row_bytes, s + i * row_bytes, row_bytes);
      } else if (i == -1) {
        std::memset(d + r * row_bytes, 0, row_bytes);
      } else {
        index_out_of_range(conv_op_name(op), gather_index_name(op), r, i, -1, n);
      }
    }
  });
  return dst;
}

// out[r] = base[r] + sum of src[pos[j]] over row r's pair rows; each row's CSR range and each pos
// value is checked as it is read (a separate pass over them would cost as much as the kernel).
at::Tensor reduce_cpu(const at::Tensor& src_in, const at::Tensor& ptr_in, const at::Tensor& pos_in,
                      const at::Tensor& base_in, int64_t rows, ConvOp op) {
  const auto src = src_in.contiguous();
  const auto ptr = ptr_in.contiguous();
  const auto pos = pos_in.contiguous();
  const auto base = base_in.defined() ? base_in.contiguous() : at::Tensor();
  const int64_t channels = src.size(1), num_src = src.size(0), num_pos = pos.size(0);
  const int64_t* pp = ptr.data_ptr<int64_t>();
  const int32_t* qp = pos.data_ptr<int32_t>();
  auto out = at::empty({rows, channels}, src.options());
  AT_DISPATCH_FLOATING_TYPES_AND2(at::kHalf, at::kBFloat16, src.scalar_type(), "sparse_conv_reduce_cpu", [&] {
    using acc_t = at::opmath_type<scalar_t>;
    const scalar_t* sp = src.const_data_ptr<scalar_t>();
    const scalar_t* bp = base.defined() ? base.const_data_ptr<scalar_t>() : nullptr;
    scalar_t* dst = out.data_ptr<scalar_t>();
    // Each output row is summed by one thread in a fixed order: deterministic, race-free.
    at::parallel_for(0, rows, 256, [&](int64_t begin, int64_t end) {
      std::vector<acc_t> acc(channels);
      for (int64_t r = begin; r < end; ++r) {
        const int64_t first = pp[r], last = pp[r + 1];
        if (!(0 <= first && first <= last && last <= num_pos)) {
          csr_row_out_of_range(conv_op_name(op), "in_ptr/out_ptr", r, first, last, num_pos);
        }
        if (bp != nullptr) {
          for (int64_t c = 0; c < channels; ++c) acc[c] = static_cast<acc_t>(bp[r * channels + c]);
        } else {
          std::fill(acc.begin(), acc.end(), acc_t(0));
        }
        for (int64_t j = first; j < last; ++j) {
          const int64_t q = qp[j];
          if (q < 0 || q >= num_src) index_out_of_range(conv_op_name(op), "in_pos/out_pos", j, q, 0, num_src);
          const scalar_t* row = sp + q * channels;
          for (int64_t c = 0; c < channels; ++c) acc[c] += static_cast<acc_t>(row[c]);
        }
        for (int64_t c = 0; c < channels; ++c) dst[r * channels + c] = static_cast<scalar_t>(acc[c]);
      }
    });
  });
  return out;
}

const RowKernels kCpuRowKernels{&gather_cpu, &reduce_cpu, /*atomic_scatter_add=*/nullptr};

at::Tensor sparse_conv_cpu(const at::Tensor& feats, const at::Tensor& weight, const at::Tensor& in_idx,
                           const at::Tensor& out_idx, const at::Tensor& in_ptr, const at::Tensor& in_pos,
                           const at::Tensor& out_ptr, const at::Tensor& out_pos, const at::Tensor& slot_kernel,
                           at::IntArrayRef group_slots, at::IntArrayRef group_rows, int64_t num_out,
                           int64_t identity_offset, bool deterministic) {
  const PairLists pairs{in_idx, out_idx, in_ptr, in_pos, out_ptr, out_pos, slot_kernel};
  return sparse_conv_forward(feats, weight, pairs, group_slots, group_rows, num_out, identity_offset, deterministic,
                             kCpuRowKernels);
}

std::tuple<at::Tensor, at::Tensor> sparse_conv_backward_cpu(
    const at::Tensor& grad_out, const at::Tensor& feats, const at::Tensor& weight, const at::Tensor& in_idx,
    const at::Tensor& out_idx, const at::Tensor& in_ptr, const at::Tensor& in_pos, const at::Tensor& out_ptr,
    const at::Tensor& out_pos, const at::Tensor& slot_kernel, at::IntArrayRef group_slots,
    at::IntArrayRef group_rows, int64_t identity_offset, bool deterministic, std::array<bool, 2> output_mask) {
  const PairLists pairs{in_idx, out_idx, in_ptr, in_pos, out_ptr, out_pos, slot_kernel};
  return sparse_conv_backward(grad_out, feats, weight, pairs, group_slots, group_rows, identity_offset,
                              deterministic, output_mask, kCpuRowKernels);
}

}  // namespace

const RowKernels& cpu_row_kernels() { return kCpuRowKernels; }

TORCH_LIBRARY_IMPL(m3net, CPU, m) {
  m.impl("sparse_conv", &sparse_conv_cpu);
  m.impl("_sparse_conv_backward", &sparse_conv_backward_cpu);
}

}  // namespace m3net
