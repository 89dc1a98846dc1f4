"""Decoupled (per-dataset) BatchNorm for sparse features, routed per voxel so mixed batches work.

M3Net keeps separate BatchNorm statistics and affine parameters for each dataset. The public
release needs every batch to come from one dataset; here each voxel is normalised with the
statistics of *its* dataset (``x.voxel_domain``), computed over the voxels of that dataset in the
batch, so one batch may mix SemanticKITTI, nuScenes and Waymo scans. In eval mode each dataset
uses its own running statistics.

With ``num_domains=1`` (or ``decoupled=False``) the module is an ordinary shared BatchNorm: the
naive-joint baseline uses exactly the same code path.

Distributed training: with ``sync=True`` the per-domain sums are all-reduced over the process group
(a differentiable all-reduce, like ``nn.SyncBatchNorm``), so every rank normalises with the global
batch statistics and keeps identical running statistics. With ``sync=False`` each rank uses its
local statistics and the running buffers drift apart; rank 0's copy is what gets checkpointed.
"""
from __future__ import annotations

import threading
from contextlib import contextmanager, nullcontext
from functools import partial
from typing import Any, Callable, Iterator

import torch
import torch.distributed as dist
import torch.utils.checkpoint
from torch import Tensor, nn
from torch.nn import functional as F

__all__ = ["DecoupledBatchNorm", "decoupled_norm_layer", "frozen_running_statistics", "recompute_in_backward"]

_frozen = threading.local()


@contextmanager
def frozen_running_statistics() -> Iterator[None]:
    """Inside, training-mode norms normalise with the batch statistics as usual but leave their
    running statistics untouched: activation checkpointing re-runs a forward during backward,
    and that second pass must not apply the momentum update a second time. Thread-local (the
    recomputation runs on the autograd engine's thread, which enters this itself)."""
    depth = getattr(_frozen, "depth", 0)
    _frozen.depth = depth + 1
    try:
        yield
    finally:
        _frozen.depth = depth


def _recomputation_context() -> tuple[Any, Any]:
    """Nothing around the first forward, frozen running statistics around the recomputation (the
    norms' momentum update happened once already)."""
    return nullcontext(), frozen_running_statistics()


def recompute_in_backward(module: nn.Module, fn: Callable[..., Any], *args: Any, enabled: bool = True) -> Any:
    """``fn(*args)``, as activation checkpointing when ``enabled`` and ``module`` trains with grad:
    only the inputs are kept and backward runs ``fn`` again, with the norms' running statistics
    frozen. The RNG state is replayed, so dropout / drop-path draw the same masks."""
    if enabled and module.training and torch.is_grad_enabled():
        return torch.utils.checkpoint.checkpoint(fn, *args, use_reentrant=False, context_fn=_recomputation_context)
    return fn(*args)


def _statistics_frozen() -> bool:
    return getattr(_frozen, "depth", 0) > 0


def _statistics_dtype(dtype: torch.dtype) -> torch.dtype:
    return torch.float32 if dtype in (torch.float16, torch.bfloat16) else dtype


class _AllReduceSum(torch.autograd.Function):
    """Sum over the ranks, differentiable: every rank's loss depends on the summed statistics, so the
    gradient of one rank's input is the sum of all ranks' output gradients. (torch's own
    ``torch.distributed.nn.functional.all_reduce`` does the same but is deprecated with a warning.)"""

    @staticmethod
    def forward(ctx, tensor: Tensor) -> Tensor:
        summed = tensor.contiguous().clone()
        dist.all_reduce(summed)
        return summed

    @staticmethod
    def backward(ctx, grad: Tensor) -> Tensor:
        summed = grad.contiguous().clone()
        dist.all_reduce(summed)
        return summed


def _distributed_sum(stats: Tensor) -> Tensor:
    if dist.is_available() and dist.is_initialized() and dist.get_world_size() > 1:
        return _AllReduceSum.apply(stats)
    return stats


class DecoupledBatchNorm(nn.Module):
    """BatchNorm over ``[M, C]`` voxel features with one set of statistics/affine per domain.

    Args:
        num_features: channels C.
        num_domains: datasets D (domain ids in ``x.voxel_domain`` must lie in ``[0, D)``).
        eps, momentum: as in ``nn.BatchNorm1d`` (defaults follow the M3Net release: 1e-3, 0.01).
        decoupled: ``False`` ignores the domains and shares one set (plain BatchNorm).
        sync: all-reduce the statistics across ``torch.distributed`` ranks in training.

    ``forward`` accepts a SparseTensor (reads ``.feats`` / ``.voxel_domain``, returns
    ``x.replace_feats(...)``) so it can be MinkUNet's ``norm_layer``; :meth:`normalize` takes
    plain tensors.
    """

    def __init__(
        self,
        num_features: int,
        num_domains: int = 1,
        eps: float = 1e-3,
        momentum: float = 0.01,
        decoupled: bool = True,
        sync: bool = True,
    ):
        super().__init__()
        self.num_features = int(num_features)
        self.num_domains = int(num_domains) if decoupled else 1
        self.eps = float(eps)
        self.momentum = float(momentum)
        self.sync = bool(sync)
        shape = (self.num_domains, self.num_features)
        self.weight = nn.Parameter(torch.ones(shape))
        self.bias = nn.Parameter(torch.zeros(shape))
        self.register_buffer("running_mean", torch.zeros(shape))
        self.register_buffer("running_var", torch.ones(shape))
        self.register_buffer("num_batches_tracked", torch.zeros(self.num_domains, dtype=torch.long))

    def extra_repr(self) -> str:
        return f"{self.num_features}, domains={self.num_domains}, eps={self.eps}, momentum={self.momentum}, sync={self.sync}"

    def forward(self, x: Any) -> Any:
        if self.num_domains == 1:
            return x.replace_feats(self.normalize(x.feats))
        # The routing of x's level is computed once and shared by every norm layer there.
        routing = x.domain_routing(self.num_domains, _statistics_dtype(x.feats.dtype))
        return x.replace_feats(self.normalize(x.feats, routing.domain, routing))

    def normalize(self, feats: Tensor, domain: Tensor | None = None, routing: Any = None) -> Tensor:
        """Normalise ``feats [M, C]``; ``domain [M]`` int64 picks each row's statistics (None: 0).

        ``routing`` (a :class:`~m3net.sparse.DomainRouting` of these rows, optional) supplies the
        one-hot domain matrix, per-domain counts and, when each domain is one contiguous run of
        rows, those runs.
        """
        if feats.dim() != 2 or feats.shape[1] != self.num_features:
            raise ValueError(f"DecoupledBatchNorm({self.num_features}) got features of shape {tuple(feats.shape)}")
        if self.num_domains == 1 or domain is None:
            domain, routing = None, None
            slices = ((0, 0, int(feats.shape[0])),) if feats.shape[0] else None
        else:
            domain = domain.to(device=feats.device, dtype=torch.long)
            slices = getattr(routing, "slices", None)
        if slices is not None and self._slices_usable(feats, slices):
            return self._normalize_slices(feats, slices)
        if domain is None:
            domain = torch.zeros(feats.shape[0], dtype=torch.long, device=feats.device)
        return self._normalize_routed(feats, domain, routing)

    def _slices_usable(self, feats: Tensor, slices: tuple[tuple[int, int, int], ...]) -> bool:
        """Whether the per-slice native kernels compute exactly this module's statistics.

        Not under a multi-rank ``sync`` (the statistics must be all-reduced first), and not for a
        training slice of one row (its variance is zero; native batch norm refuses it).
        """
        if self.training and self.sync and dist.is_available() and dist.is_initialized() and dist.get_world_size() > 1:
            return False
        if self.training and any(stop - start < 2 for _, start, stop in slices):
            return False
        # Native CPU batch norm has no reduced-precision-input / fp32-parameter kernels everywhere.
        return not (feats.device.type == "cpu" and feats.dtype in (torch.float16, torch.bfloat16))

    def _normalize_slices(self, feats: Tensor, slices: tuple[tuple[int, int, int], ...]) -> Tensor:
        """One native (fused) batch norm per contiguous domain slice: the statistics, the running
        update and the backward are the framework's own kernels, with no per-row routing.

        The slices cover the rows in order, so the rows are split (not sliced) and the parameters
        unbound (not indexed): backward then joins the slices' gradients in one ``cat`` and one
        ``stack``, where a slice or an index per part would zero-fill a full-size gradient, copy
        into it and accumulate, per slice.
        """
        update = not (self.training and _statistics_frozen())
        weights, biases = self.weight.unbind(0), self.bias.unbind(0)
        pieces = (feats,) if len(slices) == 1 else feats.split([stop - start for _, start, stop in slices])
        parts = []
        for (d, _, _), piece in zip(slices, pieces):
            # Frozen (a checkpoint's recomputation): the update lands in throwaway copies, so the
            # call saves the same tensors for backward as the first forward did (checkpoint checks).
            mean, var = (self.running_mean[d], self.running_var[d]) if update else \
                (self.running_mean[d].clone(), self.running_var[d].clone())
            parts.append(F.batch_norm(piece, mean, var, weights[d], biases[d],
                                      training=self.training, momentum=self.momentum, eps=self.eps))
        if self.training and update:
            with torch.no_grad():
                for d, _, _ in slices:
                    self.num_batches_tracked[d] += 1
        return parts[0] if len(parts) == 1 else torch.cat(parts)

    def _normalize_routed(self, feats: Tensor, domain: Tensor, routing: Any = None) -> Tensor:
        """Rows of any domain order: per-domain sums and the per-row affine as small GEMMs with the
        one-hot domain matrix (an ``index_select`` of D rows would scatter-add its gradient onto
        D addresses: atomics serialised on a handful of rows)."""
        # Statistics in at least float32 (fp16 sums overflow / lose precision under AMP).
        x = feats.to(_statistics_dtype(feats.dtype))
        onehot = None
        if self.training:
            mean, var, onehot = self._batch_statistics(x, domain, routing)
        else:
            mean, var = self.running_mean, self.running_var
        scale = self.weight * torch.rsqrt(var + self.eps)
        shift = self.bias - mean * scale
        with torch.autocast(device_type=x.device.type, enabled=False):
            if onehot is None:
                onehot = self._onehot(x, domain, routing)[0]
            return torch.addcmul(onehot @ shift, x, onehot @ scale).to(feats.dtype)

    def _onehot(self, x: Tensor, domain: Tensor, routing: Any = None) -> tuple[Tensor, Tensor]:
        """``[M, D]`` one-hot domain matrix in ``x``'s dtype and ``[D, 1]`` counts."""
        if routing is not None and routing.onehot.dtype == x.dtype:
            return routing.onehot, routing.count
        onehot = F.one_hot(domain, self.num_domains).to(x.dtype)
        return onehot, onehot.sum(dim=0).unsqueeze(1)

    def _batch_statistics(self, x: Tensor, domain: Tensor, routing: Any = None) -> tuple[Tensor, Tensor, Tensor]:
        """Per-domain mean and biased variance (two passes for accuracy) and the one-hot matrix
        they were summed with; updates the running statistics.

        Per-domain sums are GEMMs with the ``[M, D]`` one-hot domain matrix rather than
        ``index_add``: with D = 2..3 rows, scatter-adds serialise on a handful of addresses (GPU
        atomics) while a skinny GEMM is fast and deterministic. Autocast is off so the sums of
        hundreds of thousands of voxels never round to fp16.
        """
        with torch.autocast(device_type=x.device.type, enabled=False):
            onehot, count = self._onehot(x, domain, routing)
            sums = onehot.t() @ x  # [D, C]
            if self.sync:
                stats = _distributed_sum(torch.cat([sums, count], dim=1))
                sums, count = stats[:, :-1], stats[:, -1:]
            mean = sums / count.clamp(min=1)
            centered = x - onehot @ mean
            sq = onehot.t() @ (centered * centered)
            if self.sync:
                sq = _distributed_sum(sq)
            var = sq / count.clamp(min=1)
        if not _statistics_frozen():
            self._update_running(mean.detach(), var.detach(), count.detach().squeeze(1))
        present = count > 0
        # Domains absent from the batch keep their running stats (their rows are not used anyway).
        mean = torch.where(present, mean, self.running_mean)
        var = torch.where(present, var, self.running_var)
        return mean, var, onehot

    @torch.no_grad()
    def _update_running(self, mean: Tensor, var: Tensor, count: Tensor) -> None:
        """Momentum update of the domains present in the batch (no host synchronisation)."""
        present = (count > 0).unsqueeze(1)
        unbiased = var * (count / (count - 1).clamp(min=1)).unsqueeze(1)
        m = self.momentum
        self.running_mean.copy_(torch.where(present, (1 - m) * self.running_mean + m * mean, self.running_mean))
        self.running_var.copy_(torch.where(present, (1 - m) * self.running_var + m * unbiased, self.running_var))
        self.num_batches_tracked += present.squeeze(1).long()


def decoupled_norm_layer(
    num_domains: int, decoupled: bool = True, eps: float = 1e-3, momentum: float = 0.01, sync: bool = True
) -> Callable[[int], DecoupledBatchNorm]:
    """A ``norm_layer(channels)`` factory for MinkUNet / PointMLP."""
    return partial(DecoupledBatchNorm, num_domains=num_domains, decoupled=decoupled, eps=eps, momentum=momentum, sync=sync)
