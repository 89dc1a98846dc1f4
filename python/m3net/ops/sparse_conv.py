"""The sparse-convolution op: gather -> GEMM -> scatter over the pairs of a kernel map.

The thin typed wrapper around ``torch.ops.m3net.sparse_conv`` with its fake kernel and autograd;
kernel maps (pair lists in padded slots) come from :mod:`m3net.ops.kernel_map`, and the nn-style
modules live in :mod:`m3net.sparse`.

Conventions (identical on CPU and CUDA):
- ``weight[k]`` is ``conv3d_weight[:, :, dx, dy, dz].T`` (weights are ``[K, Cin, Cout]``) for kernel
  offset ``k`` (see :mod:`m3net.ops.kernel_map` for the offset order);
- under autocast the op runs in the autocast dtype (fp16/bf16 GEMMs, fp32 accumulation of the
  scatter); otherwise features and weight are promoted to a common dtype;
- ``deterministic=True`` (the default) sums each output row's products in registers in a fixed
  order and writes it once (bitwise reproducible, no atomics); ``False`` lets CUDA scatter them
  with float atomics instead. The CPU backend is always deterministic.

Two algorithms compute a submanifold convolution (a map with a neighbour table):
- ``pair-gemm``: gather the pairs' rows, one batched GEMM per slot group, reduce into the output
  rows (``torch.ops.m3net.sparse_conv``); the only one for strided and transposed maps;
- ``implicit-gemm``: each output tile gathers its neighbours' rows while it is computed, straight
  from the neighbour table (``torch.ops.m3net.submanifold_conv``): no pair temporaries, one kernel
  per pass, always deterministic; tensor cores for fp16/bf16 (channel counts zero-padded to
  multiples of 16).
``auto`` (the default) is the pair GEMM: the implicit GEMM's tensor-core kernels are opt-in until
they have passed ``tests/test_submanifold_conv.py`` on a GPU (see README, "What is not done yet").
:func:`use_conv_algorithm` picks one for a block of code.
"""
from __future__ import annotations

from contextlib import contextmanager
from typing import Iterator

import torch
from torch import Tensor

from .kernel_map import KernelMap

__all__ = ["CONV_ALGORITHMS", "sparse_conv", "submanifold_conv", "use_conv_algorithm"]

CONV_ALGORITHMS = ("auto", "pair-gemm", "implicit-gemm")
# A plain module global, as torch.backends' flags are: torch.compile traces a global read (and
# guards on its value), not a ContextVar.
_algorithm = "auto"


@contextmanager
def use_conv_algorithm(name: str) -> Iterator[None]:
    """Compute submanifold convolutions inside the block with algorithm ``name`` (see the module
    docstring); strided and transposed convolutions always use the pair GEMM. Process-wide, like
    ``torch.backends`` flags."""
    global _algorithm
    if name not in CONV_ALGORITHMS:
        raise ValueError(f"unknown sparse-convolution algorithm {name!r}; choose from {list(CONV_ALGORITHMS)}")
    previous, _algorithm = _algorithm, name
    try:
        yield
    finally:
        _algorithm = previous


def _use_implicit_gemm(kernel_map: KernelMap) -> bool:
    # auto: the pair GEMM, the only algorithm whose CUDA kernels have been checked on a card so far.
    return kernel_map.neighbors is not None and _algorithm == "implicit-gemm"


def _compute_dtype(feats: Tensor, weight: Tensor) -> torch.dtype:
    device_type = feats.device.type
    if torch.is_autocast_enabled(device_type):
        return torch.get_autocast_dtype(device_type)
    return torch.promote_types(feats.dtype, weight.dtype)


def sparse_conv(feats: Tensor, weight: Tensor, kernel_map: KernelMap, deterministic: bool = True) -> Tensor:
    """Apply a sparse convolution: ``out[o] = sum_(i -> o, k) feats[i] @ weight[k]``.

    Args:
        feats: ``[kernel_map.num_in, Cin]`` input features.
        weight: ``[K, Cin, Cout]`` (K = kernel volume), see the module docstring for the order.
        kernel_map: the pairs, from :mod:`m3net.ops.kernel_map` (``.transposed()`` for the
            transposed convolution).
        deterministic: reduce without atomics (bitwise reproducible on CUDA); ``False`` uses
            CUDA float atomics.

    Returns:
        ``[kernel_map.num_out, Cout]``. Differentiable in ``feats`` and ``weight``.
    """
    dtype = _compute_dtype(feats, weight)
    m = kernel_map
    if _use_implicit_gemm(m):
        return submanifold_conv(feats.to(dtype), weight.to(dtype), m.neighbors)
    return torch.ops.m3net.sparse_conv.default(
        feats.to(dtype),
        weight.to(dtype),
        m.in_idx,
        m.out_idx,
        m.in_ptr,
        m.in_pos,
        m.out_ptr,
        m.out_pos,
        m.slot_kernel,
        list(m.group_slots),
        list(m.group_rows),
        m.num_out,
        m.identity_offset,
        deterministic,
    )


@torch.library.register_fake("m3net::sparse_conv")
def _sparse_conv_fake(feats, weight, in_idx, out_idx, in_ptr, in_pos, out_ptr, out_pos, slot_kernel, group_slots,
                      group_rows, num_out, identity_offset, deterministic):
    torch._check(weight.shape[1] == feats.shape[1], lambda: "m3net.sparse_conv: weight/feats channel mismatch")
    return feats.new_empty((num_out, weight.shape[2]))


@torch.library.register_fake("m3net::_sparse_conv_backward")
def _sparse_conv_backward_fake(grad_out, feats, weight, in_idx, out_idx, in_ptr, in_pos, out_ptr, out_pos,
                               slot_kernel, group_slots, group_rows, identity_offset, deterministic, output_mask):
    grad_feats = feats.new_empty(feats.shape) if output_mask[0] else feats.new_empty((0,))
    grad_weight = weight.new_empty(weight.shape) if output_mask[1] else weight.new_empty((0,))
    return grad_feats, grad_weight


def layer_kind(kernel_volume: int, identity_offset: int, num_in: int, num_out: int) -> str:
    """Profiler label of a convolution from its map's shape (names the backward pass's range)."""
    kernel_size = round(kernel_volume ** (1.0 / 3.0))
    if identity_offset >= 0:
        return f"SubMConv3d(k{kernel_size})"
    return f"SparseConv3d(k{kernel_size})" if num_out < num_in else f"SparseInverseConv3d(k{kernel_size})"


def _sparse_conv_setup(ctx, inputs, output):
    feats, weight, *pairs, group_slots, group_rows, num_out, identity_offset, det = inputs
    ctx.layout = (group_slots, group_rows, identity_offset, det)
    ctx.kind = layer_kind(weight.shape[0], identity_offset, feats.shape[0], num_out)
    ctx.save_for_backward(feats, weight, *pairs)


def _sparse_conv_backward(ctx, grad_out):
    feats, weight, *pairs = ctx.saved_tensors
    group_slots, group_rows, identity_offset, det = ctx.layout
    mask = [ctx.needs_input_grad[0], ctx.needs_input_grad[1]]
    with torch.profiler.record_function(f"m3net::layer/{ctx.kind}"):
        grad_feats, grad_weight = torch.ops.m3net._sparse_conv_backward.default(
            grad_out, feats, weight, *pairs, group_slots, group_rows, identity_offset, det, mask
        )
    return (
        grad_feats if mask[0] else None,
        grad_weight if mask[1] else None,
        *([None] * 12),
    )


torch.library.register_autograd("m3net::sparse_conv", _sparse_conv_backward, setup_context=_sparse_conv_setup)


def submanifold_conv(feats: Tensor, weight: Tensor, neighbors: Tensor) -> Tensor:
    """The submanifold convolution from its neighbour table (an implicit GEMM, deterministic).

    Args:
        feats: ``[N, Cin]``; weight: ``[K, Cin, Cout]`` of the same dtype.
        neighbors: int32 ``[N, K]``, :func:`m3net.ops.kernel_map.kernel_map_neighbors` of the
            input's own voxels (centre included, -1 = no neighbour). The backward relies on such a
            table being symmetric (``nbr[o, k] == i`` exactly when ``nbr[i, K-1-k] == o``); the CPU
            checks it, CUDA with ``M3NET_CHECK_INDICES=1``.

    Returns:
        ``[N, Cout]``: ``out[o] = sum_k feats[nbr[o, k]] @ weight[k]``. Differentiable in ``feats``
        and ``weight``.
    """
    return torch.ops.m3net.submanifold_conv.default(feats, weight, neighbors)


@torch.library.register_fake("m3net::submanifold_conv")
def _submanifold_conv_fake(feats, weight, nbr):
    torch._check(weight.shape[1] == feats.shape[1], lambda: "m3net.submanifold_conv: weight/feats channel mismatch")
    torch._check(nbr.shape[0] == feats.shape[0], lambda: "m3net.submanifold_conv: nbr/feats row mismatch")
    return feats.new_empty((feats.shape[0], weight.shape[2]))


@torch.library.register_fake("m3net::_submanifold_conv_backward")
def _submanifold_conv_backward_fake(grad_out, feats, weight, nbr, output_mask):
    grad_feats = feats.new_empty(feats.shape) if output_mask[0] else feats.new_empty((0,))
    grad_weight = weight.new_empty(weight.shape) if output_mask[1] else weight.new_empty((0,))
    return grad_feats, grad_weight


def _submanifold_conv_setup(ctx, inputs, output):
    feats, weight, nbr = inputs
    ctx.kind = layer_kind(weight.shape[0], 0, feats.shape[0], feats.shape[0])
    ctx.save_for_backward(feats, weight, nbr)


def _submanifold_conv_backward(ctx, grad_out):
    feats, weight, nbr = ctx.saved_tensors
    mask = [ctx.needs_input_grad[0], ctx.needs_input_grad[1]]
    with torch.profiler.record_function(f"m3net::layer/{ctx.kind}"):
        grad_feats, grad_weight = torch.ops.m3net._submanifold_conv_backward.default(grad_out, feats, weight, nbr, mask)
    return (grad_feats if mask[0] else None, grad_weight if mask[1] else None, None)


torch.library.register_autograd("m3net::submanifold_conv", _submanifold_conv_backward,
                                setup_context=_submanifold_conv_setup)
