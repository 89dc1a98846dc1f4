"""Training throughput (scans/s) of the default MinkUNet on the synthetic three-sensor benchmark.

Runs the real trainer step (voxelize -> MinkUNet -> CE + Lovasz -> AdamW) on mixed batches of
SemanticKITTI / nuScenes / Waymo-like synthetic scans: AMP (fp16) on CUDA, fp32 on CPU. Batches
are loaded before timing, so the numbers are model throughput; data-loading throughput is
reported separately. The bare backbone step on the same batches (input voxelized before timing;
backbone forward + a mean-square loss + backward + the same optimizer step) is timed too, so the
ratio full step / bare step says what the rest of the trainer step costs.

    python benchmarks/bench_train.py                       # CUDA if available, batch 4
    python benchmarks/bench_train.py --device cpu --iters 3 --out bench_train_cpu.json
    python benchmarks/bench_train.py --preset naive-joint --batch-size 6 train.amp=false

Extra ``key=value`` arguments are config overrides (e.g. ``model.backbone.channels=[...]``).
"""
from __future__ import annotations

import argparse
import json
import platform
import shutil
import statistics
import sys
import tempfile
import time
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).resolve().parent))
from common import add_step_timing_args, step_counts  # noqa: E402


def _sync(device: torch.device) -> None:
    if device.type == "cuda":
        torch.cuda.synchronize(device)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("overrides", nargs="*", metavar="KEY=VALUE")
    parser.add_argument("--preset", default="m3net-data", help="config preset (default m3net-data: paper-size MinkUNet)")
    parser.add_argument("--device", default="auto", help="auto | cpu | cuda")
    parser.add_argument("--batch-size", type=int, default=4)
    add_step_timing_args(parser)
    parser.add_argument("--synthetic-root", default=None, help="where the synthetic scans live / are generated")
    parser.add_argument("--out", default=None, help="write the results as JSON here")
    args = parser.parse_args()

    from m3net.config import load_config
    from m3net.engine import Trainer, resolve_device

    device = resolve_device(args.device)
    iters, warmup = step_counts(args, device)
    workdir = Path(tempfile.mkdtemp(prefix="m3net-bench-"))
    overrides = [
        f"experiment.device={device}",
        f"experiment.output_dir={workdir}",
        "experiment.tensorboard=false",
        "experiment.progress_bar=false",
        f"train.batch_size={args.batch_size}",
        f"train.iters_per_epoch={iters + warmup}",
        "train.epochs=1",
        "data.num_workers=2",
        "data.synthetic.num_train=8",
        "data.synthetic.num_val=1",
        *args.overrides,
    ]
    if args.synthetic_root:
        overrides.append(f"data.synthetic.root={args.synthetic_root}")
    cfg = load_config(args.preset, overrides)
    trainer = Trainer(cfg)
    trainer.model.train()

    load_start = time.perf_counter()
    batches = []
    for batch in trainer.loader:
        batches.append(batch)
    load_seconds = time.perf_counter() - load_start

    step_seconds = []
    for i, batch in enumerate(batches):
        _sync(device)
        start = time.perf_counter()
        trainer.train_step(batch)
        _sync(device)
        if i >= warmup:
            step_seconds.append(time.perf_counter() - start)
    # The bare backbone step on the same batches: what the trainer adds around it is the difference.
    model, optimizer = trainer.model, trainer.optimizer
    inputs = []
    with torch.no_grad():
        for batch in batches:
            x, _ = model.make_sparse_input(batch.to(device) if hasattr(batch, "to") else batch)
            inputs.append(x)
    bare_seconds = []
    for i, x in enumerate(inputs):
        _sync(device)
        start = time.perf_counter()
        with trainer.autocast():
            out = model.backbone(type(x)(x.coords, x.feats, sample_domain=x.sample_domain))
        out.feats.float().square().mean().backward()
        optimizer.step()
        optimizer.zero_grad(set_to_none=True)
        _sync(device)
        if i >= warmup:
            bare_seconds.append(time.perf_counter() - start)
    points = [b.num_points for b in batches[warmup:]]
    median = statistics.median(step_seconds)
    bare_median = statistics.median(bare_seconds)
    peak_mem = torch.cuda.max_memory_allocated(device) / 2**30 if device.type == "cuda" else None
    result = {
        "device": torch.cuda.get_device_name(device) if device.type == "cuda" else f"cpu ({platform.processor() or platform.machine()}, {torch.get_num_threads()} threads)",
        "torch": torch.__version__,
        "preset": args.preset,
        "backbone": cfg.model.backbone.name,
        "channels": list(cfg.model.backbone.channels),
        "norm": cfg.model.norm.type,
        "amp": trainer.amp,
        "batch_size": args.batch_size,
        "iters": len(step_seconds),
        "mean_points_per_batch": sum(points) / len(points),
        "median_step_s": median,
        "median_bare_backbone_step_s": bare_median,
        "full_over_bare": median / bare_median,
        "scans_per_s": args.batch_size / median,
        "data_loading_scans_per_s": len(batches) * args.batch_size / load_seconds,
        "peak_gpu_mem_gib": peak_mem,
    }
    shutil.rmtree(workdir, ignore_errors=True)  # the throw-away run folder (config, checkpoints)
    print(f"device: {result['device']}  torch {result['torch']}")
    if args.out:
        Path(args.out).write_text(json.dumps(result, indent=2))
    rows = [
        ("preset / backbone", f"{args.preset} / {result['backbone']} {result['channels']}"),
        ("precision", "AMP fp16" if trainer.amp else "fp32"),
        ("batch (scans)", str(args.batch_size)),
        ("points per batch", f"{result['mean_points_per_batch']:.0f}"),
        ("median step (s)", f"{median:.3f}"),
        ("bare backbone step (s)", f"{bare_median:.3f}"),
        ("full step / bare step", f"{median / bare_median:.2f}x"),
        ("train throughput (scans/s)", f"{result['scans_per_s']:.2f}"),
        ("data loading (scans/s)", f"{result['data_loading_scans_per_s']:.2f}"),
        ("peak GPU memory (GiB)", "-" if peak_mem is None else f"{peak_mem:.2f}"),
    ]
    width = max(len(r[0]) for r in rows)
    print("\n".join(f"{name:<{width}}  {value}" for name, value in rows))


if __name__ == "__main__":
    main()
