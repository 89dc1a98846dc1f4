"""Models: backbones (MinkUNet in minkunet.py, PointMLP), the segmentor, alignment modules.

MinkUNet is imported lazily (``from m3net.models.minkunet import MinkUNet``) so the rest of the
package works even where the sparse-conv engine is unavailable.
"""
from .build import BACKBONES, build_backbone, build_model, build_norm_layer
from .decoupled_norm import DecoupledBatchNorm, decoupled_norm_layer
from .point_mlp import PointMLP
from .segmentor import SegmentationOutput, Segmentor, mask_logits, voxel_majority_labels
# Auxiliary heads register themselves in m3net.models.heads.AUX_HEADS on import (`pixels` first).
from . import pixel_features as _pixel_features  # noqa: F401,E402
from . import feature_alignment_head as _feature_alignment_head  # noqa: F401,E402
from . import pixel_text_head as _pixel_text_head  # noqa: F401,E402  (after pixels: L_v2t / L_i2p)
from . import instance as _instance  # noqa: F401  (registers AUX_HEADS["instance"])

__all__ = [
    "BACKBONES",
    "DecoupledBatchNorm",
    "PointMLP",
    "SegmentationOutput",
    "Segmentor",
    "build_backbone",
    "build_model",
    "build_norm_layer",
    "decoupled_norm_layer",
    "mask_logits",
    "voxel_majority_labels",
]
