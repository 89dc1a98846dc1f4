"""Lovasz-softmax loss (Berman, Triki, Blaschko, CVPR 2018): a convex surrogate of 1 - IoU.

Vectorised over classes: one column sort instead of a Python loop per class. ``classes="present"``
averages over the classes that occur in the (non-ignored) targets, the paper's default.
"""
from __future__ import annotations

import torch
from torch import Tensor

__all__ = ["lovasz_softmax", "lovasz_softmax_from_probs"]


def _lovasz_grad(fg_sorted: Tensor) -> Tensor:
    """Gradient of the Lovasz extension of the Jaccard loss, row-wise for ``[C, N]`` sorted masks."""
    total = fg_sorted.sum(dim=1, keepdim=True)
    intersection = total - fg_sorted.cumsum(dim=1)
    union = total + (1.0 - fg_sorted).cumsum(dim=1)
    jaccard = 1.0 - intersection / union
    return torch.cat([jaccard[:, :1], jaccard[:, 1:] - jaccard[:, :-1]], dim=1)


def lovasz_softmax_from_probs(probs: Tensor, target: Tensor, ignore_index: int = -1, classes: str = "present") -> Tensor:
    """Lovasz-softmax of class probabilities ``[N, C]`` against labels ``[N]`` (``ignore_index`` skipped)."""
    if classes not in ("present", "all"):
        raise ValueError(f"classes must be 'present' or 'all', got {classes!r}")
    keep = target != ignore_index
    probs, target = probs[keep], target[keep]
    if target.numel() == 0:
        return probs.sum() * 0.0
    num_classes = probs.shape[1]
    if classes == "present":
        # Only the classes that occur are averaged: sort just those (a mixed batch of three
        # datasets has ~30 unified classes, a single scan far fewer).
        chosen = torch.bincount(target, minlength=num_classes).nonzero().squeeze(1)
    else:
        chosen = torch.arange(num_classes, device=probs.device)
    # [C', N] rows: contiguous along the sorted dimension.
    fg = (target.unsqueeze(0) == chosen.unsqueeze(1)).to(probs.dtype)
    errors = (fg - probs.t().index_select(0, chosen)).abs()
    errors_sorted, order = torch.sort(errors, dim=1, descending=True)
    fg_sorted = fg.gather(1, order)
    return (errors_sorted * _lovasz_grad(fg_sorted)).sum(dim=1).mean()


def lovasz_softmax(logits: Tensor, target: Tensor, ignore_index: int = -1, classes: str = "present") -> Tensor:
    """Lovasz-softmax of raw logits ``[N, C]`` (softmax taken in float32; -inf logits give probability 0)."""
    return lovasz_softmax_from_probs(logits.float().softmax(dim=1), target, ignore_index, classes)
