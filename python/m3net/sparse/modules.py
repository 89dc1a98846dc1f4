"""Feature-wise layers on SparseTensor: BatchNorm, ReLU, channel concatenation."""
from __future__ import annotations

import torch
from torch import nn
from torch.nn import functional as F

from .tensor import SparseTensor

__all__ = ["SparseBatchNorm", "SparseReLU", "sparse_cat"]


class SparseBatchNorm(nn.BatchNorm1d):
    """``nn.BatchNorm1d`` over the voxel features (defaults eps=1e-3, momentum=0.01, as in the
    M3Net / Pointcept MinkUNet). State-dict compatible with ``nn.BatchNorm1d``."""

    def __init__(self, num_features: int, eps: float = 1e-3, momentum: float = 0.01, **kwargs) -> None:
        super().__init__(num_features, eps=eps, momentum=momentum, **kwargs)

    def forward(self, x: SparseTensor) -> SparseTensor:  # type: ignore[override]
        return x.replace_feats(super().forward(x.feats))


class SparseReLU(nn.Module):
    def __init__(self, inplace: bool = False) -> None:
        super().__init__()
        self.inplace = inplace

    def forward(self, x: SparseTensor) -> SparseTensor:
        return x.replace_feats(F.relu(x.feats, inplace=self.inplace))


def sparse_cat(*tensors: SparseTensor) -> SparseTensor:
    """Concatenate the channels of tensors over the same voxels (a UNet skip connection)."""
    first = tensors[0]
    for t in tensors[1:]:
        if t.stride != first.stride or len(t) != len(first):
            raise ValueError(
                f"sparse_cat: tensors must share voxels (stride {first.stride}, {len(first)} voxels), "
                f"got stride {t.stride}, {len(t)} voxels"
            )
        if t.coords is not first.coords and not torch.equal(t.coords, first.coords):
            raise ValueError("sparse_cat: tensors have the same voxel count but different coordinates")
    return first.replace_feats(torch.cat([t.feats for t in tensors], dim=1))
