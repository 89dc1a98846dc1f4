"""Rebuild a trained model and its data pipeline from a checkpoint (for m3net-eval / m3net-predict)."""
from __future__ import annotations

import copy
import warnings
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Mapping, Sequence

import torch
from torch import nn

from m3net.config import Config, ConfigError, config_from_dict

from .checkpoint import CheckpointError, load_model_weights, open_checkpoint, state_dict_problem
from .data_setup import DataSetup, build_data_setup
from .device import resolve_device
from .evaluator import Evaluator
from .inference import Predictor

__all__ = ["FIXED_BY_CHECKPOINT", "LoadedRun", "load_run", "refuse_fixed_overrides", "with_new_keys"]

# Config keys whose trained values the checkpoint keeps (its meta, or its weights' shapes): an
# override of one of them (or of a key below it) could only be ignored, so it is refused.
FIXED_BY_CHECKPOINT = {
    "data.datasets": "the run's datasets",
    "data.voxel_size": "the voxel sizes it was trained with",
    "data.shared_voxel_size": "the voxel sizes it was trained with",
    "data.point_range": "the clip boxes it was trained with",
    "data.ground_alignment": "the ground offsets it was trained with",
    "data.features": "the input features it was trained with",
    "model.head.label_space": "its classifier's label space",
}


def with_new_keys(stored: Mapping[str, Any], where: Path | str = "checkpoint") -> dict:
    """A checkpoint's config with the ``base.yaml`` keys added since it was written, at their defaults.

    New keys default to the behaviour before they existed (a feature off, ``model.head.label_space:
    unified``), so an older checkpoint loads as it was trained; a warning names the keys filled in.
    """
    from m3net.config.loader import base_config_data
    from m3net.config.schema import PER_DATASET

    added: list[str] = []

    def fill(node: Mapping[str, Any], defaults: Mapping[str, Any], prefix: str) -> dict:
        out = dict(node)
        for key, default in defaults.items():
            dotted = f"{prefix}.{key}" if prefix else str(key)
            if key not in out:
                out[key] = copy.deepcopy(default)
                added.append(dotted)
            elif isinstance(default, Mapping) and isinstance(out[key], Mapping) and dotted not in PER_DATASET:
                out[key] = fill(out[key], default, dotted)
        return out

    filled = fill(stored, base_config_data(), "")
    if added:
        warnings.warn(f"{where}: its config predates {len(added)} key(s) of this m3net version, filled in with their "
                      f"defaults: {', '.join(added)}", stacklevel=3)
    return filled


@dataclass
class LoadedRun:
    """A model in eval mode with the config, data setup and predictor it was trained with."""

    model: nn.Module
    cfg: Config
    setup: DataSetup
    checkpoint_path: Path
    progress: dict[str, Any]  # the checkpoint's trainer progress (epoch, global_step, best_miou ...)
    device: torch.device
    predictor: Predictor
    provenance: dict[str, Any] = field(default_factory=dict)  # what it was trained on (Trainer.provenance)

    @property
    def trained_on_synthetic(self) -> bool:
        """Whether any training dataset was synthetic: the checkpoint's provenance; checkpoints from
        before provenance was stored: a dataset trained without a root was the synthetic one."""
        if "synthetic" in self.provenance:
            return bool(self.provenance["synthetic"])
        roots = self.cfg.data.roots
        return any(roots.get(name) is None for name in self.setup.names)

    def evaluator(self, split: str | None = None) -> Evaluator:
        """An evaluator over ``split`` (default ``data.val_split``) of every dataset of the run."""
        dataset = self.setup.joint_dataset(split or self.cfg.data.val_split, train=False, max_scans=self.cfg.data.eval_max_scans)
        return Evaluator.from_config(self.cfg, self.predictor, dataset)


def refuse_fixed_overrides(overrides: Sequence[str], where: Path | str = "checkpoint") -> None:
    """:class:`ConfigError` naming the first override of a :data:`FIXED_BY_CHECKPOINT` key."""
    for text in overrides:
        key = text.split("=", 1)[0].strip().lstrip("+")
        for fixed, what in FIXED_BY_CHECKPOINT.items():
            if key == fixed or key.startswith(fixed + "."):
                raise ConfigError(f"override {key} would be ignored: {where} keeps {what} ({fixed}.* come from the "
                                 "checkpoint so the model sees data as in training); drop the override, or train a run with it")


def load_run(run_or_ckpt: str | Path, overrides: Sequence[str] = (), device: str | None = None,
             generate: bool = False, need_data: bool = True) -> LoadedRun:
    """Load ``best.pt`` (else ``last.pt``) of a run folder, or a checkpoint file.

    ``overrides`` apply to the stored config (e.g. ``data.roots.nuscenes=/data/nuscenes``,
    ``eval.tta.enabled=true``); voxel sizes, clip boxes, ground offsets, input features and the label
    space always come from the checkpoint so the model sees data exactly as in training, and an
    override of one of them is refused (:data:`FIXED_BY_CHECKPOINT`). ``need_data=False`` (single-file
    prediction) does not require the training datasets to be on this machine.
    """
    from m3net.models import build_model

    checkpoint = open_checkpoint(run_or_ckpt)
    state = checkpoint.state
    if not all(isinstance(state.get(key), dict) for key in ("config", "meta", "model")):
        raise CheckpointError(checkpoint.path, "not an m3net training checkpoint (no config/meta/model)")
    refuse_fixed_overrides(overrides, checkpoint.path)
    cfg = config_from_dict(with_new_keys(state["config"], checkpoint.path), overrides)
    dev = resolve_device(device or cfg.experiment.device)
    setup = build_data_setup(cfg, meta=state["meta"], generate=generate, need_data=need_data)
    try:
        model = build_model(cfg.model, torch.tensor(state["meta"]["class_masks"], dtype=torch.bool), cfg=cfg,
                            dataset_names=setup.names, unified_names=setup.unified_names, checkpoint_state=state["model"])
    except (KeyError, TypeError, RuntimeError) as err:
        raise CheckpointError(checkpoint.path, f"cannot build its model ({state_dict_problem(err)})") from None
    load_model_weights(model, state, checkpoint.path)
    model.to(dev).eval()
    predictor = Predictor(model, setup, dev, cfg.eval.tta, amp=bool(cfg.train.amp))
    return LoadedRun(model, cfg, setup, checkpoint.path, dict(state.get("trainer", {})), dev, predictor,
                     dict(state.get("provenance") or {}))
