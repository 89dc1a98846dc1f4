// submanifold_conv: the convolution computed from the neighbour table itself (see sparse_conv.h).
// The pipeline (checks, the backward's transposed weights) is written once here against the
// NeighborKernels leaf table; this file also holds the backend-neutral chunked leaf kernels, which
// are the CPU's, and the CPU registration.
#include <ATen/ATen.h>
#include <ATen/record_function.h>
#include <torch/library.h>

#include <algorithm>

#include "sparse_conv.h"

namespace m3net {

namespace {

// Rows per chunk so that one chunk's gathered rows [chunk * K, channels] stay near 32 MiB.
int64_t rows_per_chunk(int64_t volume, int64_t channels, int64_t element_size) {
  constexpr int64_t kChunkBytes = int64_t(32) << 20;
  return std::max<int64_t>(1, kChunkBytes / std::max<int64_t>(1, volume * channels * element_size));
}

}  // namespace

at::Tensor neighbor_conv_by_chunks(const at::Tensor& src, const at::Tensor& w, const at::Tensor& nbr, ConvOp op,
                                   const RowKernels& rows) {
  const int64_t n = nbr.size(0), volume = nbr.size(1), a = src.size(1), b = w.size(2);
  auto out = at::empty({n, b}, src.options());
  const auto w_flat = w.reshape({volume * a, b});
  const int64_t step = rows_per_chunk(volume, a, src.element_size());
  for (int64_t r0 = 0; r0 < n; r0 += step) {
    const int64_t m = std::min(step, n - r0);
    const auto cols = rows.gather(src, nbr.narrow(0, r0, m).reshape({-1}), op);
    auto dst = out.narrow(0, r0, m);
    at::mm_out(dst, cols.view({m, volume * a}), w_flat);
  }
  return out;
}

at::Tensor neighbor_weight_grad_by_chunks(const at::Tensor& src, const at::Tensor& grad, const at::Tensor& nbr,
                                          ConvOp op, const RowKernels& rows) {
  const int64_t n = nbr.size(0), volume = nbr.size(1), a = src.size(1), b = grad.size(1);
  auto acc = at::zeros({volume, a, b}, src.options().dtype(accumulate_dtype(src.scalar_type())));
  const int64_t step = rows_per_chunk(volume, a, src.element_size());
  for (int64_t r0 = 0; r0 < n; r0 += step) {
    const int64_t m = std::min(step, n - r0);
    // [m * K, A] -> [K, A, m]: one batched GEMM with the chunk's gradient rows [m, B].
    const auto cols = rows.gather(src, nbr.narrow(0, r0, m).reshape({-1}), op).view({m, volume, a}).permute({1, 2, 0});
    acc.add_(at::matmul(cols, grad.narrow(0, r0, m)));
  }
  return acc.scalar_type() == src.scalar_type() ? acc : acc.to(src.scalar_type());
}

at::Tensor submanifold_conv_forward(const at::Tensor& feats_in, const at::Tensor& weight_in, const at::Tensor& nbr_in,
                                    const NeighborKernels& kernels) {
  constexpr ConvOp conv_op = ConvOp::kSubmanifold;
  check_submanifold_conv_inputs(feats_in, weight_in, nbr_in, conv_op_name(conv_op));
  const auto feats = feats_in.contiguous();
  const auto weight = weight_in.contiguous();
  const auto nbr = nbr_in.contiguous();
  if (feats.size(0) == 0 || feats.size(1) == 0 || weight.size(2) == 0 || weight.size(0) == 0) {
    return at::zeros({feats.size(0), weight.size(2)}, feats.options());
  }
  RECORD_FUNCTION("m3net::implicit_gemm", std::vector<c10::IValue>());
  return kernels.conv(feats, weight, nbr, conv_op);
}

std::tuple<at::Tensor, at::Tensor> submanifold_conv_backward(const at::Tensor& grad_out_in, const at::Tensor& feats_in,
                                                             const at::Tensor& weight_in, const at::Tensor& nbr_in,
                                                             std::array<bool, 2> output_mask,
                                                             const NeighborKernels& kernels) {
  constexpr ConvOp conv_op = ConvOp::kSubmanifoldBackward;
  const char* op = conv_op_name(conv_op);
  check_submanifold_conv_inputs(feats_in, weight_in, nbr_in, op);
  check_dim(grad_out_in, 2, op, "grad_out");
  TORCH_CHECK_VALUE(grad_out_in.size(0) == feats_in.size(0) && grad_out_in.size(1) == weight_in.size(2), op,
                    ": `grad_out` must be [N=", feats_in.size(0), ", Cout=", weight_in.size(2), "], got ",
                    grad_out_in.sizes());
  check_same_device(feats_in, grad_out_in, op, "feats", "grad_out");
  const auto feats = feats_in.contiguous();
  const auto weight = weight_in.contiguous();
  const auto nbr = nbr_in.contiguous();
  const auto grad_out = grad_out_in.to(feats.scalar_type()).contiguous();
  const bool empty = feats.size(0) == 0 || feats.size(1) == 0 || weight.size(2) == 0 || weight.size(0) == 0;

  // Outputs not asked for come back as empty [0] tensors (a schema `Tensor` is never None).
  at::Tensor grad_feats = at::empty({0}, feats.options()), grad_weight = at::empty({0}, weight.options());
  RECORD_FUNCTION("m3net::implicit_gemm", std::vector<c10::IValue>());
  if (output_mask[0]) {
    if (empty) {
      grad_feats = at::zeros_like(feats);
    } else {
      // weight'[k] = weight[K-1-k]^T, [K, Cout, Cin]: the same table read from the other side.
      const auto transposed = weight.flip({0}).transpose(1, 2).contiguous();
      grad_feats = kernels.conv(grad_out, transposed, nbr, conv_op);
    }
  }
  if (output_mask[1]) {
    grad_weight = empty ? at::zeros_like(weight) : kernels.weight_grad(feats, grad_out, nbr, conv_op);
  }
  return {grad_feats, grad_weight};
}

// ---- CPU ------------------------------------------------------------------------------------
namespace {

at::Tensor neighbor_conv_cpu(const at::Tensor& src, const at::Tensor& w, const at::Tensor& nbr, ConvOp op) {
  return neighbor_conv_by_chunks(src, w, nbr, op, cpu_row_kernels());
}

at::Tensor neighbor_weight_grad_cpu(const at::Tensor& src, const at::Tensor& grad, const at::Tensor& nbr, ConvOp op) {
  return neighbor_weight_grad_by_chunks(src, grad, nbr, op, cpu_row_kernels());
}

const NeighborKernels kCpuNeighborKernels{&neighbor_conv_cpu, &neighbor_weight_grad_cpu};

at::Tensor submanifold_conv_cpu(const at::Tensor& feats, const at::Tensor& weight, const at::Tensor& nbr) {
  return submanifold_conv_forward(feats, weight, nbr, kCpuNeighborKernels);
}

std::tuple<at::Tensor, at::Tensor> submanifold_conv_backward_cpu(const at::Tensor& grad_out, const at::Tensor& feats,
                                                                 const at::Tensor& weight, const at::Tensor& nbr,
                                                                 std::array<bool, 2> output_mask) {
  return submanifold_conv_backward(grad_out, feats, weight, nbr, output_mask, kCpuNeighborKernels);
}

}  // namespace

TORCH_LIBRARY_IMPL(m3net, CPU, m) {
  m.impl("submanifold_conv", &submanifold_conv_cpu);
  m.impl("_submanifold_conv_backward", &submanifold_conv_backward_cpu);
}

}  // namespace m3net
