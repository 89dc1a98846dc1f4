"""Benchmark m3net.ops.project_points (and sample_image_features) against plain PyTorch.

Default workload: 1M points x 6 nuScenes-like cameras (1600x900). On CUDA, times come from CUDA
events; the fraction of HBM bandwidth = bytes moved / time / peak, with the byte count printed:
  project_points (m3net): 2 reads of the points (count pass + write pass, 12 B/point each for
  float32 xyz) + 28 B per kept pair (int64 point, int64 camera, 2 x float32 uv, float32 depth).
  sample_image_features: per pair 16 B (camera, uv) + C x 4 B output + 4 taps x C x 4 B reads
  (an upper bound: neighbouring pairs share taps through the caches).
The plain-PyTorch baseline (reference_projection.project_points_plain_float32) materialises a
[K, 3, N] projection and a [K, N] mask; its traffic is far larger, so only the time is compared.

Usage: python benchmarks/bench_projection.py [--device cuda] [--points 1000000] [--out result.json]
"""
from __future__ import annotations

import argparse
import json
import platform
import time

import numpy as np
import torch

import m3net  # noqa: F401
from m3net.ops.projection import project_points, sample_image_features
from m3net.ops.reference_projection import project_points_plain_float32, sample_image_features_reference

# Peak HBM bandwidth (GB/s) by device-name substring; override with --peak-gbps.
PEAK_GBPS = {"H200": 4800.0, "H100 PCIe": 2000.0, "H100 NVL": 3900.0, "H100": 3350.0, "A100": 2039.0}


def nuscenes_like_cameras(device) -> tuple[torch.Tensor, torch.Tensor]:
    mats = []
    for yaw_deg in (0, -55, 55, 180, 110, -110):
        yaw = np.deg2rad(yaw_deg)
        c, s = np.cos(yaw), np.sin(yaw)
        rot = np.array([[s, -c, 0], [0, 0, -1], [c, s, 0]])  # optical axes of a camera facing `yaw`
        ext = np.eye(4)
        ext[:3, :3] = rot
        ext[:3, 3] = -rot @ np.array([1.5 * c, 1.5 * s, 1.5])
        intr = np.eye(4)
        intr[:3, :3] = [[1266.0, 0, 800.0], [0, 1266.0, 450.0], [0, 0, 1]]
        mats.append(intr @ ext)
    hw = torch.tensor([[900, 1600]] * 6, device=device)
    return torch.tensor(np.stack(mats), device=device), hw


def timed(fn, device, repeats: int) -> float:
    """Median seconds per call (CUDA events on GPU, perf_counter on CPU), after warm-up."""
    for _ in range(2):
        fn()
    samples = []
    for _ in range(repeats):
        if device.type == "cuda":
            start, stop = torch.cuda.Event(enable_timing=True), torch.cuda.Event(enable_timing=True)
            start.record()
            fn()
            stop.record()
            torch.cuda.synchronize()
            samples.append(start.elapsed_time(stop) / 1e3)
        else:
            t0 = time.perf_counter()
            fn()
            samples.append(time.perf_counter() - t0)
    return float(np.median(samples))


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--device", default="cuda" if torch.cuda.is_available() else "cpu")
    parser.add_argument("--points", type=int, default=1_000_000)
    parser.add_argument("--channels", type=int, default=64, help="feature channels for sample_image_features")
    parser.add_argument("--repeats", type=int, default=20)
    parser.add_argument("--peak-gbps", type=float, default=None)
    parser.add_argument("--out", default=None, help="write the results as JSON here")
    args = parser.parse_args()
    device = torch.device(args.device)

    gen = torch.Generator().manual_seed(0)
    points = ((torch.rand(args.points, 3, generator=gen) - 0.5) * torch.tensor([100.0, 100.0, 6.0])).to(device)
    mats, hw = nuscenes_like_cameras(device)
    pairs = project_points(points, mats, hw)
    num_pairs = int(pairs.point_index.numel())
    plain = project_points_plain_float32(points, mats, hw)
    assert torch.equal(plain[0], pairs.point_index) or abs(plain[0].numel() - num_pairs) <= 0.001 * num_pairs

    feats = torch.randn(6, args.channels, 56, 100, device=device)
    uv = pairs.uv.contiguous()
    cam = pairs.camera_index

    rows = []

    def add(name, seconds, bytes_moved=None):
        rows.append({"op": name, "ms": seconds * 1e3,
                     "bytes": bytes_moved, "GB/s": None if bytes_moved is None else bytes_moved / seconds / 1e9})

    proj_bytes = 2 * args.points * 12 + num_pairs * 28
    add("project_points (m3net)", timed(lambda: project_points(points, mats, hw), device, args.repeats), proj_bytes)
    add("project_points (plain torch)", timed(lambda: project_points_plain_float32(points, mats, hw), device, args.repeats))
    sample_bytes = num_pairs * (16 + args.channels * 4 + 4 * args.channels * 4)
    add("sample_image_features (m3net)", timed(lambda: sample_image_features(feats, cam, uv, hw), device, args.repeats), sample_bytes)
    add("sample_image_features (grid_sample)",
        timed(lambda: sample_image_features_reference(feats, cam, uv, hw), device, args.repeats))

    name = torch.cuda.get_device_name(device) if device.type == "cuda" else platform.processor() or "cpu"
    peak = args.peak_gbps
    if peak is None and device.type == "cuda":
        peak = next((v for k, v in PEAK_GBPS.items() if k in name), None)
    for row in rows:
        row["fraction_of_peak"] = None if (peak is None or row["GB/s"] is None) else row["GB/s"] / peak
    base = {r["op"]: r["ms"] for r in rows}
    result = {
        "device": name, "torch": torch.__version__, "points": args.points, "cameras": 6, "pairs": num_pairs,
        "channels": args.channels, "peak_gbps": peak,
        "speedup_projection": base["project_points (plain torch)"] / base["project_points (m3net)"],
        "speedup_sampling": base["sample_image_features (grid_sample)"] / base["sample_image_features (m3net)"],
        "byte_counts": {"project_points": "2*N*12 + P*28", "sample_image_features": "P*(16 + C*4 + 4*C*4)"},
        "rows": rows,
    }
    print(f"device: {name}   torch: {torch.__version__}   threads: {torch.get_num_threads()}")
    print(f"{args.points:,} points x 6 cameras -> {num_pairs:,} pairs; C = {args.channels}; peak = {peak} GB/s")
    if args.out:
        with open(args.out, "w") as f:
            json.dump(result, f, indent=2)
    print(f"{'op':40s} {'ms':>10s} {'GB/s':>10s} {'% peak':>8s}")
    for r in rows:
        gbps = "-" if r["GB/s"] is None else f"{r['GB/s']:.1f}"
        frac = "-" if r["fraction_of_peak"] is None else f"{100 * r['fraction_of_peak']:.1f}"
        print(f"{r['op']:40s} {r['ms']:10.3f} {gbps:>10s} {frac:>8s}")


if __name__ == "__main__":
    main()
