"""Backbone training step: PTv3 vs PTv2+ vs MinkUNet at the same batch (time per step and peak GPU memory).

Each backbone is built from a packaged preset's ``model`` section exactly as training builds it
(``m3net-data-ptv3``: Pointcept's outdoor PTv3; ``m3net-data-ptv2``: the paper's PTv2+;
``m3net-data``: the release's MinkUNet), inside the
Segmentor with a 19-class head. Input: the real SemanticKITTI scan (spvnas/assets/000000.bin)
under --batch-size random rotations about z, voxelised at --voxel m (features: xyz + intensity).
One timed step = voxelize + backbone + head + cross-entropy on random voxel labels + backward +
AdamW step (GradScaler under AMP); the synthetic labels make the loss meaningless, not the timing.

    python benchmarks/bench_backbones.py --out bench_backbones.json                 # CUDA, batch 1, 2, 4
    python benchmarks/bench_backbones.py --device cpu --batch-sizes 1 --voxel 0.4 --grid-scale 8
"""
from __future__ import annotations

import argparse
import gc
import statistics
import time

import numpy as np
import torch
from torch.nn import functional as F

from common import environment, load_scan, print_table, rotated_copies, write_json

BACKBONES = {"ptv3": "m3net-data-ptv3", "ptv2": "m3net-data-ptv2", "minkunet": "m3net-data"}
CHECKPOINTABLE = ("ptv2", "ptv3")  # backbones with a model.backbone.<name>.checkpoint option
NUM_CLASSES = 19


def make_batch(batch_size: int, voxel: float, device: torch.device, domains: list[int] | None = None):
    from m3net.data.collate import PointBatch

    scans = rotated_copies(load_scan(), batch_size, seed=1)
    counts = [len(s) for s in scans]
    coord = torch.from_numpy(np.concatenate([s[:, :3] for s in scans]))
    feat = torch.from_numpy(np.concatenate(scans))  # x, y, z, intensity
    batch = torch.repeat_interleave(torch.arange(batch_size), torch.tensor(counts))
    offsets = torch.tensor([0, *np.cumsum(counts).tolist()])
    return PointBatch(coord=coord, feat=feat, batch=batch, offsets=offsets,
                      domain=torch.tensor(domains or [0] * batch_size, dtype=torch.long),
                      voxel_size=torch.full((batch_size, 3), voxel, dtype=torch.float64)).to(device)


def build(name: str, device: torch.device, grid_scale: float = 1.0, checkpoint: bool = False):
    from m3net.config import load_config
    from m3net.models import build_model

    cfg = load_config(BACKBONES[name])
    if name == "ptv2":  # PTv3 and MinkUNet pool by voxel strides, which scale with --voxel already
        grid = cfg.model.backbone.ptv2.grid_sizes
        cfg.model.backbone.ptv2.grid_sizes = [g * grid_scale for g in grid]
    if name in CHECKPOINTABLE:
        cfg.model.backbone[name].checkpoint = checkpoint
    # Three datasets, every class allowed in each (the labels are random anyway).
    return build_model(cfg.model, torch.ones(3, NUM_CLASSES, dtype=torch.bool)).to(device).train()


def sync(device: torch.device) -> None:
    if device.type == "cuda":
        torch.cuda.synchronize(device)


def print_profile(step, device: torch.device, steps: int, title: str, rows: int = 20) -> None:
    """Top operators of ``steps`` training steps by self device time (CPU time without a GPU)."""
    activities = [torch.profiler.ProfilerActivity.CPU]
    if device.type == "cuda":
        activities.append(torch.profiler.ProfilerActivity.CUDA)
    # profile_memory: the memory table says which operators allocate what the peak is made of
    with torch.profiler.profile(activities=activities, profile_memory=True) as prof:
        for _ in range(steps):
            step()
        sync(device)
    averages = prof.key_averages()
    keys = ["self_cuda_time_total", "cpu_time_total", "self_cuda_memory_usage"] if device.type == "cuda" else \
        ["self_cpu_time_total", "self_cpu_memory_usage"]
    for key in keys:  # device time, host time (launches and syncs show here), allocations
        print(f"\nprofile: {title}, {steps} steps, sorted by {key}", flush=True)
        print(averages.table(sort_by=key, row_limit=rows), flush=True)


def bench_one(name: str, batch, device: torch.device, amp: bool, iters: int, warmup: int,
              grid_scale: float = 1.0, profile_steps: int = 0, checkpoint: bool = False) -> dict:
    torch.manual_seed(0)
    model = build(name, device, grid_scale, checkpoint)
    optimizer = torch.optim.AdamW(model.parameters(), lr=2e-3, weight_decay=5e-3)
    scaler = torch.amp.GradScaler("cuda", enabled=amp)
    labels = None
    times = []
    if device.type == "cuda":
        torch.cuda.empty_cache()
        torch.cuda.reset_peak_memory_stats(device)
    def step() -> None:
        nonlocal labels
        with torch.autocast(device_type=device.type, dtype=torch.float16, enabled=amp):
            out = model(batch)
            if labels is None:
                g = torch.Generator().manual_seed(0)
                labels = torch.randint(0, NUM_CLASSES, (out.voxel_logits.shape[0],), generator=g).to(device)
            loss = F.cross_entropy(out.voxel_logits.float(), labels)
        optimizer.zero_grad(set_to_none=True)
        scaler.scale(loss).backward()
        scaler.step(optimizer)
        scaler.update()

    for i in range(warmup + iters):
        sync(device)
        start = time.perf_counter()
        step()
        sync(device)
        if i >= warmup:
            times.append(time.perf_counter() - start)
    if profile_steps:
        print_profile(step, device, profile_steps, f"{name} b{int(batch.batch_size)} {'amp' if amp else 'fp32'}")
    params = sum(p.numel() for p in model.backbone.parameters())
    return {
        "backbone": name, "preset": BACKBONES[name], "backbone_params": params,
        "checkpoint": checkpoint if name in CHECKPOINTABLE else None,
        "precision": "amp-fp16" if amp else "fp32", "voxels": int(labels.shape[0]),
        "median_step_ms": statistics.median(times) * 1e3,
        "peak_gpu_mib": torch.cuda.max_memory_allocated(device) / 2**20 if device.type == "cuda" else None,
    }


def main() -> None:
    from m3net.ops.sparse_conv import use_conv_algorithm

    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--device", default="cuda" if torch.cuda.is_available() else "cpu")
    parser.add_argument("--backbones", default="ptv3,ptv2,minkunet")
    parser.add_argument("--batch-sizes", default="1,2,4")
    parser.add_argument("--voxel", type=float, default=0.05)
    parser.add_argument("--precisions", default=None, help="fp32,amp (default: both on CUDA, fp32 on CPU)")
    parser.add_argument("--iters", type=int, default=None, help="timed steps (default 10 on CUDA, 2 on CPU)")
    parser.add_argument("--warmup", type=int, default=None, help="untimed steps (default 3 on CUDA, 1 on CPU)")
    parser.add_argument("--grid-scale", type=float, default=1.0,
                        help="multiply PTv2's grid-pooling sizes (keep the hierarchy when --voxel is coarse)")
    parser.add_argument("--checkpoint", "--ptv2-checkpoint", dest="checkpoint", default="off", choices=["off", "on", "both"],
                        help="activation checkpointing of the PTv2+ / PTv3 blocks (also accepted as --ptv2-checkpoint)")
    parser.add_argument("--profile", type=int, default=0, metavar="STEPS",
                        help="after timing, profile STEPS more steps and print the top operators")
    parser.add_argument("--domains", default="0",
                        help="comma list of sample dataset ids cycled over the batch (e.g. 0,1,2: a mixed batch "
                             "routed through all three decoupled norms)")
    parser.add_argument("--conv-algorithms", default="auto",
                        help="comma list of sparse-convolution algorithms to time side by side (auto, pair-gemm, "
                             "implicit-gemm; see m3net.ops.sparse_conv)")
    parser.add_argument("--out", help="write the results as JSON here")
    args = parser.parse_args()

    device = torch.device(args.device)
    if device.type == "cuda":  # fp32 means fp32: no TF32 GEMMs
        torch.backends.cuda.matmul.allow_tf32 = False
        torch.backends.cudnn.allow_tf32 = False
    precisions = (args.precisions or ("fp32,amp" if device.type == "cuda" else "fp32")).split(",")
    iters = args.iters or (10 if device.type == "cuda" else 2)
    warmup = args.warmup if args.warmup is not None else (3 if device.type == "cuda" else 1)
    rows = []
    for batch_size in [int(b) for b in args.batch_sizes.split(",")]:
        domains = [int(d) for d in args.domains.split(",")]
        batch = make_batch(batch_size, args.voxel, device, [domains[i % len(domains)] for i in range(batch_size)])
        for precision in precisions:
            for name in args.backbones.split(","):
                variants = {"off": [False], "on": [True], "both": [False, True]}[args.checkpoint] if name in CHECKPOINTABLE else [False]
                for checkpoint, algorithm in [(c, a) for c in variants for a in args.conv_algorithms.split(",")]:
                    try:
                        with use_conv_algorithm(algorithm):
                            row = {"batch": batch_size, "conv_algorithm": algorithm,
                                   **bench_one(name, batch, device, precision == "amp", iters, warmup, args.grid_scale,
                                               args.profile, checkpoint)}
                    except torch.cuda.OutOfMemoryError:
                        row = {"batch": batch_size, "conv_algorithm": algorithm, "backbone": name, "precision": precision,
                               "checkpoint": checkpoint if name in CHECKPOINTABLE else None, "median_step_ms": "OOM"}
                    if row["median_step_ms"] == "OOM":  # outside the handler: its traceback held the model
                        gc.collect()
                        torch.cuda.empty_cache()
                    rows.append(row)
                    print(row, flush=True)
    env = environment()
    print(f"\ndevice {args.device}, torch {env['torch']}, {env['cpu_threads']} CPU threads, GPU: {env.get('gpu', '-')}")
    print_table(f"training step, real scan x batch, voxel {args.voxel} m, PTv2 grid x{args.grid_scale} (median ms)", rows,
                ["batch", "backbone", "checkpoint", "conv_algorithm", "precision", "voxels", "backbone_params", "median_step_ms", "peak_gpu_mib"])
    write_json(args.out, {"environment": env, "voxel": args.voxel, "rows": rows})


if __name__ == "__main__":
    main()
