"""Plain-torch oracles for the projection ops: slow, obviously correct, used by tests and benchmarks."""
from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import Tensor


def project_points_reference(points: Tensor, lidar2img: Tensor, image_hw: Tensor, min_depth: float = 0.0):
    """Dense [K, N] projection in float64, then a boolean mask; returns the same 4-tuple as the op."""
    xyz1 = torch.cat([points[:, :3].double(), points.new_ones(points.shape[0], 1, dtype=torch.float64)], dim=1)
    uvw = torch.einsum("krc,nc->knr", lidar2img[:, :3, :].double(), xyz1)  # [K, N, 3]
    depth = uvw[..., 2]
    u, v = uvw[..., 0] / depth, uvw[..., 1] / depth
    height = image_hw[:, 0:1].to(torch.float64)
    width = image_hw[:, 1:2].to(torch.float64)
    keep = (depth > min_depth) & (u >= 0) & (u < width) & (v >= 0) & (v < height)
    camera_index, point_index = keep.nonzero(as_tuple=True)  # row-major: ordered by (camera, point)
    uv = torch.stack([u[keep], v[keep]], dim=1).to(points.dtype)
    return point_index, camera_index, uv, depth[keep].to(points.dtype)


def project_points_plain_float32(points: Tensor, lidar2img: Tensor, image_hw: Tensor, min_depth: float = 0.0):
    """What a plain PyTorch pipeline would write (float32 matmul, mask, nonzero): the benchmark baseline."""
    xyz1 = torch.cat([points[:, :3], points.new_ones(points.shape[0], 1)], dim=1)
    uvw = torch.matmul(lidar2img[:, :3, :].to(points.dtype), xyz1.t())  # [K, 3, N]
    depth = uvw[:, 2]
    u, v = uvw[:, 0] / depth, uvw[:, 1] / depth
    height = image_hw[:, 0:1].to(points.dtype)
    width = image_hw[:, 1:2].to(points.dtype)
    keep = (depth > min_depth) & (u >= 0) & (u < width) & (v >= 0) & (v < height)
    camera_index, point_index = keep.nonzero(as_tuple=True)
    return point_index, camera_index, torch.stack([u[keep], v[keep]], dim=1), depth[keep]


def sample_image_features_reference(features: Tensor, camera_index: Tensor, uv: Tensor, image_hw: Tensor) -> Tensor:
    """``grid_sample`` (bilinear, border padding, align_corners=False) per camera."""
    out = features.new_zeros((uv.shape[0], features.shape[1]))
    for k in range(features.shape[0]):
        rows = (camera_index == k).nonzero(as_tuple=True)[0]
        if rows.numel() == 0:
            continue
        height, width = (float(x) for x in image_hw[k])
        pix = uv[rows]
        grid = torch.stack([2 * (pix[:, 0] + 0.5) / width - 1, 2 * (pix[:, 1] + 0.5) / height - 1], dim=1)
        sampled = F.grid_sample(
            features[k : k + 1], grid.view(1, 1, -1, 2), mode="bilinear", padding_mode="border", align_corners=False
        )  # [1, C, 1, P_k]
        out = out.index_put((rows,), sampled[0, :, 0, :].t())
    return out
