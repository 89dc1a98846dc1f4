"""Transfer fine-tuning: initialise a model for new datasets from a trained m3net checkpoint.

``m3net-train --config finetune-<dataset> model.init=RUN_OR_CKPT`` builds the model for the run's
datasets (typically one transfer target, e.g. SemanticPOSS) and then :func:`initialise_from`
fills it from the checkpoint (``torch.load(weights_only=True)``, checksum verified):

- every backbone / head tensor whose name and shape match is copied; a tensor of the same name
  but another shape is an error naming it and both shapes (and the checkpoint's backbone config);
- decoupled BatchNorm: each dataset of the run gets its own domain row; a dataset the checkpoint
  was trained on keeps its row (affine and running statistics), a new one is initialised from
  ``transfer.bn_init``: ``mean`` (the mean of the checkpoint's domains) or a named source dataset.
  A shared-BN checkpoint (naive joint) gives its one row to every domain;
- classifier: rows are classes of the run's unified label space; with ``transfer.head_init:
  by_name`` a class whose unified name the checkpoint's label space has keeps that row, the new
  classes keep their fresh initialisation (``fresh``: every row fresh);
- tensors only the new model has (a new auxiliary head) stay fresh; tensors only the checkpoint
  has are skipped. Both are listed in the returned :class:`InitReport` and the train log.
"""
from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Mapping, Sequence

import torch
from torch import nn

from m3net.config import ConfigError
from m3net.models.decoupled_norm import DecoupledBatchNorm

from .checkpoint import CheckpointError, open_checkpoint

__all__ = ["InitError", "InitReport", "initialise_from"]

_BN_TENSORS = ("weight", "bias", "running_mean", "running_var", "num_batches_tracked")


class InitError(ConfigError):
    """A ``model.init`` that cannot initialise this model (names the checkpoint and the problem);
    a ConfigError, so the commands report it as one line."""


@dataclass
class InitReport:
    checkpoint: str
    source_datasets: list[str]
    copied: list[str] = field(default_factory=list)
    bn_domains: dict[str, str] = field(default_factory=dict)  # new domain -> where its row came from
    classes_copied: list[str] = field(default_factory=list)
    classes_new: list[str] = field(default_factory=list)
    fresh: list[str] = field(default_factory=list)  # tensors the checkpoint lacks
    skipped: list[str] = field(default_factory=list)  # checkpoint tensors the model lacks

    def summary(self) -> str:
        return (f"initialised from {self.checkpoint} (trained on {', '.join(self.source_datasets)}): "
                f"{len(self.copied)} tensors copied; BN domains " +
                ", ".join(f"{k} <- {v}" for k, v in self.bn_domains.items()) +
                f"; classifier: {len(self.classes_copied)} classes from the checkpoint, {len(self.classes_new)} new "
                f"({', '.join(self.classes_new) or 'none'}); {len(self.fresh)} fresh tensors, {len(self.skipped)} skipped")


def _classifier_keys(state: Mapping[str, torch.Tensor], num_classes: int) -> set[str]:
    """Classifier tensors: under ``head.`` with the class count as their first dimension."""
    return {k for k, v in state.items() if k.startswith("head.") and v.dim() >= 1 and v.shape[0] == num_classes}


def initialise_from(model: nn.Module, dataset_names: Sequence[str], unified_names: Sequence[str], source: str | Path,
                    bn_init: str = "mean", head_init: str = "by_name") -> InitReport:
    """Fill ``model`` (built for ``dataset_names`` / ``unified_names``) from a training checkpoint
    or run folder (best.pt, else last.pt). See the module docstring for the rules."""
    try:
        checkpoint = open_checkpoint(source)
    except CheckpointError:
        raise
    except FileNotFoundError as err:
        raise InitError(f"model.init={source!s}: {err}") from err
    state = checkpoint.state
    path = checkpoint.path
    if "model" not in state or "meta" not in state:
        raise InitError(f"model.init={path}: not an m3net training checkpoint (no model/meta)")
    src_model: Mapping[str, torch.Tensor] = state["model"]
    meta = state["meta"]
    src_names = [str(n) for n in meta["names"]]
    src_unified = [str(n) for n in meta["unified_names"]]
    backbone_cfg = (state.get("config") or {}).get("model", {}).get("backbone", {})
    report = InitReport(str(path), src_names)

    if bn_init != "mean" and bn_init not in src_names:
        raise InitError(f"transfer.bn_init={bn_init!r}: the checkpoint {path} was trained on {src_names}; "
                        f"use mean or one of them")
    if head_init not in ("by_name", "fresh"):
        raise InitError(f"transfer.head_init must be by_name or fresh, got {head_init!r}")

    new_state = model.state_dict()
    bn_keys: dict[str, DecoupledBatchNorm] = {}
    for prefix, module in model.named_modules():
        if isinstance(module, DecoupledBatchNorm):
            for t in _BN_TENSORS:
                bn_keys[f"{prefix}.{t}"] = module
    class_keys = _classifier_keys(new_state, len(unified_names))
    src_class_keys = _classifier_keys(src_model, len(src_unified))

    def shape_error(key: str, got: torch.Tensor, want: torch.Tensor) -> InitError:
        return InitError(f"model.init={path}: tensor {key!r} has shape {tuple(got.shape)} in the checkpoint but "
                         f"{tuple(want.shape)} in this model: the architectures differ (checkpoint model.backbone: "
                         f"name={backbone_cfg.get('name')}, channels={backbone_cfg.get('channels')}, "
                         f"layers={backbone_cfg.get('layers')}, in_channels={backbone_cfg.get('in_channels')}); "
                         f"build this run with the same model.backbone settings")

    # Decoupled-BN row of each new domain.
    shared_source = None
    domain_rows: dict[int, Any] = {}
    for d, name in enumerate(dataset_names):
        if name in src_names:
            domain_rows[d] = src_names.index(name)
            report.bn_domains[name] = f"{name} (checkpoint row)"
        elif bn_init == "mean":
            domain_rows[d] = "mean"
            report.bn_domains[name] = "mean of " + "/".join(src_names)
        else:
            domain_rows[d] = src_names.index(bn_init)
            report.bn_domains[name] = f"{bn_init} (transfer.bn_init)"

    missing_core = [k for k in new_state if k not in src_model and not k.startswith(("head.", "aux_heads."))]
    if missing_core:
        raise InitError(f"model.init={path}: the checkpoint lacks {len(missing_core)} backbone tensor(s) of this "
                        f"model, e.g. {missing_core[:3]} (checkpoint model.backbone: name={backbone_cfg.get('name')}, "
                        f"channels={backbone_cfg.get('channels')}); build this run with the same model.backbone settings")
    out: dict[str, torch.Tensor] = {}
    for key, target in new_state.items():
        if key not in src_model:
            report.fresh.append(key)
            continue
        src = src_model[key]
        if key in bn_keys:
            module = bn_keys[key]
            if src.dim() == 0 or src.shape[1:] != target.shape[1:]:
                raise shape_error(key, src, target)
            rows = []
            for d in range(target.shape[0]):
                if src.shape[0] == 1:  # shared BatchNorm in the checkpoint
                    shared_source = True
                    rows.append(src[0])
                elif module.num_domains == 1 and target.shape[0] == 1 and len(dataset_names) > 1:
                    rows.append(src.float().mean(0).to(src.dtype) if src.is_floating_point() else src.max(0).values)
                else:
                    how = domain_rows[d]
                    if how == "mean":
                        rows.append(src.float().mean(0).to(src.dtype) if src.is_floating_point() else src.max(0).values)
                    else:
                        rows.append(src[how])
            out[key] = torch.stack(rows).to(target.dtype)
            report.copied.append(key)
            continue
        if key in class_keys and key in src_class_keys:
            if src.shape[1:] != target.shape[1:]:
                raise shape_error(key, src, target)
            value = target.clone()
            if head_init == "by_name":
                for j, cname in enumerate(unified_names):
                    if cname in src_unified:
                        value[j] = src[src_unified.index(cname)]
            out[key] = value
            report.copied.append(key)
            continue
        if src.shape != target.shape:
            raise shape_error(key, src, target)
        out[key] = src.to(target.dtype)
        report.copied.append(key)
    report.skipped = sorted(set(src_model) - set(new_state))
    if head_init == "by_name" and class_keys:
        report.classes_copied = [c for c in unified_names if c in src_unified]
        report.classes_new = [c for c in unified_names if c not in src_unified]
    else:
        report.classes_new = list(unified_names)
    if shared_source:
        report.bn_domains = {k: "the checkpoint's shared BatchNorm" for k in report.bn_domains}
    model.load_state_dict({**new_state, **out})
    return report
