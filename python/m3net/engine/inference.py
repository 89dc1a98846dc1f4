"""Rebuild a trained model and its data pipeline from a checkpoint (for m3net-eval / m3net-predict)."""
from __future__ import annotations

import sys
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Iterator, Sequence

import torch
from torch import nn

from m3net.config import Config, ConfigError, config_from_dict

from .checkpoint import find_checkpoint, load_checkpoint
from .data_setup import DataSetup, DatasetRootError, build_data_setup, resolve_device

__all__ = ["LoadedRun", "cli_errors", "load_run"]


@dataclass
class LoadedRun:
    """A model in eval mode with the config and data setup it was trained with."""

    model: nn.Module
    cfg: Config
    setup: DataSetup
    checkpoint_path: Path
    checkpoint: dict[str, Any]
    device: torch.device


def load_run(run_or_ckpt: str | Path, overrides: Sequence[str] = (), device: str | None = None,
             generate: bool = False) -> LoadedRun:
    """Load ``best.pt`` (else ``last.pt``) of a run folder, or a checkpoint file.

    ``overrides`` apply to the stored config (e.g. ``data.roots.nuscenes=/data/nuscenes``,
    ``eval.tta.enabled=true``); voxel sizes, ground offsets and the label space always come from
    the checkpoint so the model sees data exactly as in training.
    """
    from m3net.models import build_model

    path = find_checkpoint(run_or_ckpt)
    state = load_checkpoint(path, map_location="cpu")
    if "config" not in state or "meta" not in state:
        raise ConfigError(f"{path} is not an m3net training checkpoint (no config/meta)")
    cfg = config_from_dict(state["config"], overrides)
    dev = resolve_device(device or cfg.experiment.device)
    setup = build_data_setup(cfg, meta=state["meta"], generate=generate)
    model = build_model(cfg.model, torch.tensor(state["meta"]["class_masks"], dtype=torch.bool))
    model.load_state_dict(state["model"])
    model.to(dev).eval()
    return LoadedRun(model, cfg, setup, path, state, dev)


@contextmanager
def cli_errors(prog: str) -> Iterator[None]:
    """Turn user errors (bad config keys, missing datasets/checkpoints, no CUDA) into one clear line."""
    try:
        yield
    except (ConfigError, DatasetRootError, FileNotFoundError) as exc:
        print(f"{prog}: error: {exc}", file=sys.stderr)
        raise SystemExit(2) from None
    except RuntimeError as exc:
        if "CUDA is not available" in str(exc) or "CUDA device" in str(exc):
            print(f"{prog}: error: {exc}", file=sys.stderr)
            raise SystemExit(2) from None
        raise
