"""Cost of the feature-space alignment: m3net-data vs m3net-df on the SAME batches, in one process.

Builds the two trainers (data alignment only; data + feature alignment: cameras, frozen image
encoder, projection head, domain-aware module, L_cma + L_v2p), loads the training batches ONCE
through the m3net-df data path (points + camera images), then times the full trainer step
(forward, losses, backward, optimizer) of each preset on those batches, alternating the two so
both see the same machine state. m3net-data ignores the batches' camera fields. Data loading is
timed separately, through each trainer's own DataLoader: cameras off (m3net-data) vs on (m3net-df).

All on the SYNTHETIC three-sensor benchmark; the image encoder is the offline stand-in
(fixed per-patch statistics, NOT CLIP or SAM) unless overrides say otherwise
(``model.image_encoder.name=sam model.image_encoder.checkpoint=...``).

    python benchmarks/bench_feature_alignment.py --device cuda --out fa_cuda.json          # paper sizes
    python benchmarks/bench_feature_alignment.py --device cpu --size tiny --iters 3 --out fa_cpu.json

``--size tiny`` uses the quickstart model and 30 m scans (CPU); ``--size paper`` the presets as they
are. Extra ``key=value`` arguments are config overrides applied to both presets.
"""
from __future__ import annotations

import argparse
import shutil
import statistics
import sys
import tempfile
import time
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).resolve().parent))
from common import add_step_timing_args, environment, step_counts, write_json  # noqa: E402

TINY = [
    "data.voxel_size={semantickitti: 0.3, nuscenes: 0.6, waymo: 0.3}",
    "data.point_range.semantickitti=[-30.0, -30.0, -4.0, 30.0, 30.0, 2.0]",
    "data.point_range.nuscenes=[-30.0, -30.0, -5.0, 30.0, 30.0, 3.0]",
    "data.point_range.waymo=[-30.0, -30.0, -4.0, 30.0, 30.0, 4.0]",
    "model.backbone.channels=[16, 16, 32, 64, 64, 32, 32, 32]",
    "model.backbone.layers=[1, 1, 1, 1, 1, 1, 1, 1]",
    "model.image_encoder.input_hw=[112, 208]",
]


def _sync(device: torch.device) -> None:
    if device.type == "cuda":
        torch.cuda.synchronize(device)


def _load(trainer) -> tuple[list, float]:
    start = time.perf_counter()
    batches = list(trainer.loader)
    return batches, time.perf_counter() - start


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("overrides", nargs="*", metavar="KEY=VALUE")
    parser.add_argument("--device", default="auto", help="auto | cpu | cuda")
    parser.add_argument("--size", default="paper", choices=["paper", "tiny"])
    parser.add_argument("--batch-size", type=int, default=4)
    add_step_timing_args(parser)
    parser.add_argument("--workers", type=int, default=2, help="DataLoader workers")
    parser.add_argument("--synthetic-root", default=None)
    parser.add_argument("--out", default=None, help="JSON results")
    args = parser.parse_args()

    from m3net.config import load_config
    from m3net.engine import Trainer, resolve_device

    device = resolve_device(args.device)
    iters, warmup = step_counts(args, device)
    workdir = Path(tempfile.mkdtemp(prefix="m3net-bench-fa-"))
    common = [
        f"experiment.device={device}", f"experiment.output_dir={workdir}", "experiment.tensorboard=false",
        "experiment.progress_bar=false", f"train.batch_size={args.batch_size}",
        f"train.iters_per_epoch={iters + warmup}", "train.epochs=1", f"data.num_workers={args.workers}",
        "data.synthetic.num_train=8", "data.synthetic.num_val=1",
        *(TINY if args.size == "tiny" else []), *args.overrides,
    ]
    if args.synthetic_root:
        common.append(f"data.synthetic.root={args.synthetic_root}")
    trainers = {name: Trainer(load_config(name, common)) for name in ("m3net-data", "m3net-df")}
    loading = {}
    batches = None
    for name, trainer in trainers.items():
        loaded, seconds = _load(trainer)
        loading[name] = len(loaded) * args.batch_size / seconds
        if name == "m3net-df":
            batches = loaded
    assert batches is not None
    steps: dict[str, list[float]] = {name: [] for name in trainers}
    parts: dict[str, dict[str, list[float]]] = {name: {} for name in trainers}
    for name, trainer in trainers.items():
        trainer.model.train()
    for i, batch in enumerate(batches):
        for name, trainer in trainers.items():
            _sync(device)
            start = time.perf_counter()
            logged = trainer.train_step(batch)
            _sync(device)
            if i >= warmup:
                steps[name].append(time.perf_counter() - start)
                for key, value in logged.items():
                    if key.startswith("loss_"):
                        parts[name].setdefault(key, []).append(value)
    points = [b.num_points for b in batches[warmup:]]
    cameras = [b.num_cameras for b in batches[warmup:]]
    peak = torch.cuda.max_memory_allocated(device) / 2**30 if device.type == "cuda" else None
    df_model = trainers["m3net-df"].model
    encoder = df_model.aux_heads["pixels"].source.description
    result = {
        **environment(),
        "device": torch.cuda.get_device_name(device) if device.type == "cuda" else f"cpu ({torch.get_num_threads()} threads)",
        "size": args.size, "batch_size": args.batch_size, "iters": iters, "warmup": warmup, "workers": args.workers,
        "image_features": encoder,
        "mean_points_per_batch": sum(points) / len(points), "mean_cameras_per_batch": sum(cameras) / len(cameras),
        "presets": {
            name: {
                "median_step_s": statistics.median(steps[name]),
                "scans_per_s": args.batch_size / statistics.median(steps[name]),
                "data_loading_scans_per_s": loading[name],
                "parameters": sum(p.numel() for p in trainer.model.parameters()),
                "amp": trainer.amp,
                "mean_losses": {k: sum(v) / len(v) for k, v in parts[name].items()},
            }
            for name, trainer in trainers.items()
        },
        "peak_gpu_mem_gib": peak,
        "note": "SYNTHETIC data; both presets stepped on the same batches in the same process",
    }
    for trainer in trainers.values():
        trainer.close()
    shutil.rmtree(workdir, ignore_errors=True)
    write_json(args.out, result)
    print(f"device: {result['device']}  torch {result['torch']}  size {args.size}  batch {args.batch_size}  "
          f"image features: {encoder}")
    print(f"points per batch {result['mean_points_per_batch']:.0f}, cameras per batch {result['mean_cameras_per_batch']:.1f}, "
          f"{iters} timed + {warmup} warm-up iterations per preset (SYNTHETIC data)\n")
    print("| preset | cameras | median step (s) | train scans/s | data loading scans/s | parameters |")
    print("|---|---|---|---|---|---|")
    for name, row in result["presets"].items():
        print(f"| {name} | {'on' if name == 'm3net-df' else 'off'} | {row['median_step_s']:.3f} | {row['scans_per_s']:.2f} | "
              f"{row['data_loading_scans_per_s']:.2f} | {row['parameters']:,} |")
    data, df = result["presets"]["m3net-data"], result["presets"]["m3net-df"]
    print(f"\nstep time m3net-df / m3net-data: {df['median_step_s'] / data['median_step_s']:.2f}x")


if __name__ == "__main__":
    main()
