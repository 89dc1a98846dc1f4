"""Voxelize benchmark: m3net (CPU, CUDA) against the voxelizers users run today.

Peers:
- numpy GridSample: Pointcept's ``GridSample`` hashing (floor, shift to min, ravel hash, argsort,
  np.unique with inverse and counts), run per scan as its data loader does;
- torch.unique(dim=0): unique rows of (b, x, y, z) on the device, the common GPU voxelizer;
- torch.unique(packed key): the same, on one packed int64 key per point (a faster variant).

Inputs: the real SemanticKITTI scan (123,389 points) and a batch of 8 rotated copies (~1M points),
voxel size 0.05 m. Usage: python benchmarks/bench_voxelize.py [--out results.json]
"""
from __future__ import annotations

import argparse

import numpy as np
import torch

import m3net
from common import environment, load_scan, print_table, rotated_copies, time_cpu, time_cuda, write_json

VOXEL = 0.05


def pointcept_grid_sample(coord: np.ndarray, grid_size: float = VOXEL):
    """What Pointcept's GridSample(hash_type='ravel', mode='train'-independent part) computes."""
    scaled = np.floor(coord / grid_size).astype(np.int64)
    scaled -= scaled.min(0)
    dims = scaled.max(0) + 1
    key = np.ravel_multi_index(scaled.T, dims)  # ravel_hash_vec
    idx_sort = np.argsort(key)
    key_sort = key[idx_sort]
    _, inverse, count = np.unique(key_sort, return_inverse=True, return_counts=True)
    return idx_sort, inverse, count


def torch_unique_rows(points: torch.Tensor, batch: torch.Tensor):
    cells = torch.floor(points[:, :3] / VOXEL).long()
    rows = torch.cat([batch[:, None], cells], dim=1)
    return torch.unique(rows, dim=0, return_inverse=True, return_counts=True)


def torch_unique_packed(points: torch.Tensor, batch: torch.Tensor):
    cells = torch.floor(points[:, :3] / VOXEL).long() + 32768
    key = ((batch * 65536 + cells[:, 0]) * 65536 + cells[:, 1]) * 65536 + cells[:, 2]
    return torch.unique(key, return_inverse=True, return_counts=True)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", help="write the results as JSON here")
    parser.add_argument("--repeat", type=int, default=20)
    args = parser.parse_args()

    scan = load_scan()
    cases = {"1 scan": rotated_copies(scan, 1), "batch of 8": rotated_copies(scan, 8)}
    rows = []
    for case, scans in cases.items():
        xyz = [s[:, :3].copy() for s in scans]
        points = torch.from_numpy(np.concatenate(xyz))
        batch = torch.cat([torch.full((len(s),), i, dtype=torch.long) for i, s in enumerate(xyz)])
        n = points.shape[0]
        result = {"case": case, "points": n}
        result["numpy_gridsample_cpu_ms"] = time_cpu(lambda: [pointcept_grid_sample(c) for c in xyz], repeat=args.repeat)
        result["m3net_cpu_ms"] = time_cpu(lambda: m3net.ops.voxelize(points, batch, VOXEL), repeat=args.repeat)
        result["cpu_speedup_vs_numpy"] = result["numpy_gridsample_cpu_ms"] / result["m3net_cpu_ms"]
        if torch.cuda.is_available() and m3net.WITH_CUDA:
            gp, gb = points.cuda(), batch.cuda()
            result["torch_unique_rows_cuda_ms"] = time_cuda(lambda: torch_unique_rows(gp, gb), repeat=args.repeat)
            result["torch_unique_packed_cuda_ms"] = time_cuda(lambda: torch_unique_packed(gp, gb), repeat=args.repeat)
            result["m3net_cuda_ms"] = time_cuda(lambda: m3net.ops.voxelize(gp, gb, VOXEL), repeat=args.repeat)
            result["cuda_speedup_vs_unique_rows"] = result["torch_unique_rows_cuda_ms"] / result["m3net_cuda_ms"]
            result["cuda_speedup_vs_unique_packed"] = result["torch_unique_packed_cuda_ms"] / result["m3net_cuda_ms"]
        result["voxels"] = int(m3net.ops.voxelize(points, batch, VOXEL)[0].shape[0])
        rows.append(result)

    env = environment()
    write_json(args.out, {"environment": env, "voxel_size": VOXEL, "results": rows})
    print(f"environment: {env}")
    columns = ["case", "points", "voxels", "numpy_gridsample_cpu_ms", "m3net_cpu_ms", "cpu_speedup_vs_numpy"]
    if "m3net_cuda_ms" in rows[0]:
        columns += ["torch_unique_rows_cuda_ms", "torch_unique_packed_cuda_ms", "m3net_cuda_ms",
                    "cuda_speedup_vs_unique_rows", "cuda_speedup_vs_unique_packed"]
    print_table("voxelize, voxel 0.05 m (median ms)", rows, columns)


if __name__ == "__main__":
    main()
