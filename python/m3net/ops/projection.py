"""Point-to-pixel projection and bilinear sampling of image feature maps at the projected pixels.

Conventions (identical on CPU and CUDA):
- ``lidar2img`` is ``[K, 3, 4]`` or ``[K, 4, 4]`` (intrinsics · extrinsics; only the first three rows
  are used); ``[u·w, v·w, w]ᵀ = M · [x, y, z, 1]ᵀ`` and the depth is ``w``; the arithmetic is float64.
- A pair (point i, camera k) is kept when ``depth > min_depth`` and ``0 <= u < W_k``,
  ``0 <= v < H_k`` (no rounding). Pairs are ordered by (camera, point).
- Image pixel centres sit at integer ``(u, v)``. A feature map ``[h, w]`` spans the whole image, so
  pixel ``u`` samples the map at ``x = (u + 0.5) · w / W - 0.5`` (``align_corners=False``), clamped to
  the border; gradients flow to the feature maps (not to ``uv``).
"""
from __future__ import annotations

from typing import NamedTuple, Sequence, Union

import torch
from torch import Tensor

__all__ = ["PointPixelPairs", "as_image_hw", "project_points", "sample_image_features"]

ImageSizes = Union[Tensor, Sequence[Sequence[int]]]


class PointPixelPairs(NamedTuple):
    """Compact point-pixel pairs returned by :func:`project_points`."""

    point_index: Tensor  # [P] int64
    camera_index: Tensor  # [P] int64
    uv: Tensor  # [P, 2] float, (u, v) in pixels, not rounded
    depth: Tensor  # [P] float


def as_image_hw(image_hw: ImageSizes, device: torch.device) -> Tensor:
    """A ``[K, 2]`` (height, width) table as an int64 tensor on ``device``."""
    return torch.as_tensor(image_hw, dtype=torch.long, device=device).reshape(-1, 2)


def project_points(points: Tensor, lidar2img: Tensor, image_hw: ImageSizes, min_depth: float = 0.0) -> PointPixelPairs:
    """Project LiDAR points into K cameras and keep the pairs that land inside the images.

    Args:
        points: ``[N, >=3]`` float32/float64 (only x, y, z are used).
        lidar2img: ``[K, 4, 4]`` or ``[K, 3, 4]`` LiDAR -> pixel matrices (a single ``[4, 4]`` /
            ``[3, 4]`` matrix is treated as K = 1).
        image_hw: ``[K, 2]`` (height, width) per camera.
        min_depth: pairs need ``depth > min_depth``.

    Returns:
        :class:`PointPixelPairs` ``(point_index, camera_index, uv, depth)``, ordered by (camera, point).
    """
    if lidar2img.dim() == 2:
        lidar2img = lidar2img.unsqueeze(0)
    hw = as_image_hw(image_hw, points.device)
    return PointPixelPairs(*torch.ops.m3net.project_points.default(points, lidar2img, hw, float(min_depth)))


@torch.library.register_fake("m3net::project_points")
def _project_points_fake(points, lidar2img, image_hw, min_depth):
    num_pairs = torch.library.get_ctx().new_dynamic_size()
    return (
        points.new_empty((num_pairs,), dtype=torch.long),
        points.new_empty((num_pairs,), dtype=torch.long),
        points.new_empty((num_pairs, 2)),
        points.new_empty((num_pairs,)),
    )


def sample_image_features(features: Tensor, camera_index: Tensor, uv: Tensor, image_hw: ImageSizes) -> Tensor:
    """Bilinearly sample per-camera feature maps at projected pixels. Differentiable in ``features``.

    Args:
        features: ``[K, C, h, w]`` float feature maps, one per camera (any resolution).
        camera_index: ``[P]`` int64 camera of each pair (e.g. from :func:`project_points`).
        uv: ``[P, 2]`` pixel coordinates in the full-resolution image (same dtype as ``features``).
        image_hw: ``[K, 2]`` (height, width) of the full-resolution images.

    Returns:
        ``[P, C]`` sampled features.
    """
    hw = as_image_hw(image_hw, features.device)
    return torch.ops.m3net.sample_image_features.default(features, camera_index, uv, hw)


@torch.library.register_fake("m3net::sample_image_features")
def _sample_image_features_fake(features, camera_index, uv, image_hw):
    return features.new_empty((uv.shape[0], features.shape[1]))


@torch.library.register_fake("m3net::_sample_image_features_backward")
def _sample_image_features_backward_fake(grad_out, camera_index, uv, image_hw, feature_shape):
    return grad_out.new_empty(feature_shape)


def _sample_setup(ctx, inputs, output):
    features, camera_index, uv, image_hw = inputs
    ctx.feature_shape = list(features.shape)
    ctx.save_for_backward(camera_index, uv, image_hw)


def _sample_backward(ctx, grad_out):
    camera_index, uv, image_hw = ctx.saved_tensors
    grad_features = torch.ops.m3net._sample_image_features_backward.default(
        grad_out.contiguous(), camera_index, uv, image_hw, ctx.feature_shape
    )
    return grad_features, None, None, None


torch.library.register_autograd(
    "m3net::sample_image_features", _sample_backward, setup_context=_sample_setup
)
