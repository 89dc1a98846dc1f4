"""Lovasz-softmax loss (Berman, Triki, Blaschko, CVPR 2018): a convex surrogate of 1 - IoU.

Vectorised over classes: one column sort instead of a Python loop per class. ``classes="present"``
averages over the classes that occur in the (non-ignored) targets, the paper's default.
"""
from __future__ import annotations

import torch
from torch import Tensor

__all__ = ["lovasz_softmax", "lovasz_softmax_from_probs"]


def _lovasz_grad(fg_sorted: Tensor) -> Tensor:
    """Gradient of the Lovasz extension of the Jaccard loss, column-wise for ``[N, C]`` sorted masks."""
    total = fg_sorted.sum(dim=0, keepdim=True)
    intersection = total - fg_sorted.cumsum(dim=0)
    union = total + (1.0 - fg_sorted).cumsum(dim=0)
    jaccard = 1.0 - intersection / union
    return torch.cat([jaccard[:1], jaccard[1:] - jaccard[:-1]], dim=0)


def lovasz_softmax_from_probs(probs: Tensor, target: Tensor, ignore_index: int = -1, classes: str = "present") -> Tensor:
    """Lovasz-softmax of class probabilities ``[N, C]`` against labels ``[N]`` (``ignore_index`` skipped)."""
    keep = target != ignore_index
    probs, target = probs[keep], target[keep]
    if target.numel() == 0:
        return probs.sum() * 0.0
    fg = torch.nn.functional.one_hot(target, probs.shape[1]).to(probs.dtype)
    errors = (fg - probs).abs()
    errors_sorted, order = torch.sort(errors, dim=0, descending=True)
    fg_sorted = fg.gather(0, order)
    per_class = (errors_sorted * _lovasz_grad(fg_sorted)).sum(dim=0)
    if classes == "present":
        present = fg.sum(dim=0) > 0
        return per_class[present].mean()
    if classes == "all":
        return per_class.mean()
    raise ValueError(f"classes must be 'present' or 'all', got {classes!r}")


def lovasz_softmax(logits: Tensor, target: Tensor, ignore_index: int = -1, classes: str = "present") -> Tensor:
    """Lovasz-softmax of raw logits ``[N, C]`` (softmax taken in float32; -inf logits give probability 0)."""
    return lovasz_softmax_from_probs(logits.float().softmax(dim=1), target, ignore_index, classes)
