"""Training engine: trainer, hooks, evaluator, checkpoints, distributed helpers, data setup."""
from .checkpoint import find_checkpoint, load_checkpoint, save_checkpoint
from .data_setup import DataSetup, DatasetRootError, build_data_setup, resolve_device
from .evaluator import Evaluator, predict_points, tta_views
from .inference import LoadedRun, load_run
from .hooks import CheckpointHook, EvalHook, Hook, LoggerHook, ProgressHook, TensorBoardHook
from .trainer import Trainer, seed_everything, unwrap

__all__ = [
    "CheckpointHook",
    "DataSetup",
    "DatasetRootError",
    "EvalHook",
    "Evaluator",
    "Hook",
    "LoadedRun",
    "LoggerHook",
    "ProgressHook",
    "TensorBoardHook",
    "Trainer",
    "build_data_setup",
    "find_checkpoint",
    "load_checkpoint",
    "load_run",
    "predict_points",
    "resolve_device",
    "save_checkpoint",
    "seed_everything",
    "tta_views",
    "unwrap",
]
