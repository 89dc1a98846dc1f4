"""Optimizer and learning-rate schedule from config (AdamW + OneCycle / cosine, as in M3Net)."""
from __future__ import annotations

import math
from typing import Any, Mapping

import torch
from torch import nn

__all__ = ["build_optimizer", "build_scheduler"]


def _param_groups(model: nn.Module, weight_decay: float) -> list[dict]:
    """No weight decay on normalisation parameters and biases, decay on the rest."""
    from m3net.models.decoupled_norm import DecoupledBatchNorm

    norm_types = (DecoupledBatchNorm, nn.modules.batchnorm._NormBase, nn.LayerNorm, nn.GroupNorm)
    norm_ids = {id(p) for m in model.modules() if isinstance(m, norm_types) for p in m.parameters(recurse=False)}
    decay, no_decay = [], []
    for param in model.parameters():
        if param.requires_grad:
            (no_decay if param.dim() <= 1 or id(param) in norm_ids else decay).append(param)
    groups = [{"params": decay, "weight_decay": weight_decay}]
    if no_decay:
        groups.append({"params": no_decay, "weight_decay": 0.0})
    return groups


def build_optimizer(model: nn.Module, cfg: Mapping[str, Any]) -> torch.optim.Optimizer:
    """``optimizer: {name: adamw | sgd, lr, weight_decay, betas}``."""
    name = cfg.get("name", "adamw").lower()
    lr, wd = float(cfg["lr"]), float(cfg.get("weight_decay", 0.0))
    groups = _param_groups(model, wd)
    if name == "adamw":
        return torch.optim.AdamW(groups, lr=lr, betas=tuple(cfg.get("betas", (0.9, 0.999))))
    if name == "sgd":
        return torch.optim.SGD(groups, lr=lr, momentum=float(cfg.get("momentum", 0.9)), nesterov=True)
    raise ValueError(f"optimizer.name must be adamw or sgd, got {name!r}")


def build_scheduler(optimizer: torch.optim.Optimizer, cfg: Mapping[str, Any], total_iters: int) -> torch.optim.lr_scheduler.LRScheduler:
    """Per-iteration schedule: ``onecycle`` (cosine anneal, release defaults), ``cosine`` or ``constant``."""
    name = cfg.get("name", "onecycle")
    total_iters = max(int(total_iters), 1)
    if name == "onecycle":
        return torch.optim.lr_scheduler.OneCycleLR(
            optimizer,
            max_lr=[g["lr"] for g in optimizer.param_groups],
            total_steps=total_iters,
            pct_start=float(cfg.get("pct_start", 0.04)),
            anneal_strategy="cos",
            div_factor=float(cfg.get("div_factor", 10.0)),
            final_div_factor=float(cfg.get("final_div_factor", 100.0)),
            cycle_momentum=False,
        )
    if name == "cosine":
        warmup = int(cfg.get("warmup_iters", 0))
        floor = float(cfg.get("min_lr_ratio", 0.0))

        def factor(step: int) -> float:
            if step < warmup:
                return (step + 1) / warmup
            progress = min((step - warmup) / max(total_iters - warmup, 1), 1.0)
            return floor + (1 - floor) * 0.5 * (1 + math.cos(math.pi * progress))

        return torch.optim.lr_scheduler.LambdaLR(optimizer, factor)
    if name == "constant":
        return torch.optim.lr_scheduler.LambdaLR(optimizer, lambda step: 1.0)
    raise ValueError(f"scheduler.name must be onecycle, cosine or constant, got {name!r}")
