"""Rebuild a trained model and its data pipeline from a checkpoint (for m3net-eval / m3net-predict)."""
from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Any, Sequence

import torch
from torch import nn

from m3net.config import Config, config_from_dict

from .checkpoint import CheckpointError, open_checkpoint
from .data_setup import DataSetup, build_data_setup, resolve_device
from .evaluator import Evaluator
from .inference import Predictor

__all__ = ["LoadedRun", "load_run"]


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

    def evaluator(self, split: str | None = None) -> Evaluator:
        """An evaluator over ``split`` (default ``data.val_split``) of every dataset of the run."""
        dataset = self.setup.joint_dataset(split or self.cfg.data.val_split, train=False, max_scans=self.cfg.data.eval_max_scans)
        return Evaluator.from_config(self.cfg, self.predictor, dataset)


def load_run(run_or_ckpt: str | Path, overrides: Sequence[str] = (), device: str | None = None,
             generate: bool = False, need_data: bool = True) -> LoadedRun:
    """Load ``best.pt`` (else ``last.pt``) of a run folder, or a checkpoint file.

    ``overrides`` apply to the stored config (e.g. ``data.roots.nuscenes=/data/nuscenes``,
    ``eval.tta.enabled=true``); voxel sizes, ground offsets and the label space always come from
    the checkpoint so the model sees data exactly as in training. ``need_data=False`` (single-file
    prediction) does not require the training datasets to be on this machine.
    """
    from m3net.models import build_model

    checkpoint = open_checkpoint(run_or_ckpt)
    state = checkpoint.state
    if "config" not in state or "meta" not in state:
        raise CheckpointError(checkpoint.path, "not an m3net training checkpoint (no config/meta)")
    cfg = config_from_dict(state["config"], overrides)
    dev = resolve_device(device or cfg.experiment.device)
    setup = build_data_setup(cfg, meta=state["meta"], generate=generate, need_data=need_data)
    model = build_model(cfg.model, torch.tensor(state["meta"]["class_masks"], dtype=torch.bool), cfg=cfg,
                        dataset_names=setup.names, unified_names=setup.unified_names, checkpoint_state=state["model"])
    model.load_state_dict(state["model"])
    model.to(dev).eval()
    predictor = Predictor(model, setup, dev, cfg.eval.tta, amp=bool(cfg.train.amp))
    return LoadedRun(model, cfg, setup, checkpoint.path, dict(state.get("trainer", {})), dev, predictor)
