"""A short training run per preset on the SYNTHETIC three-sensor benchmark: per-dataset val mIoU,
step time and peak GPU memory, side by side (default: MinkUNet ``m3net-data`` vs PTv2+
``m3net-data-ptv2``, the same schedule, data and batch). Panoptic presets (``--presets
m3net-panoptic``) add PQ / PQ_things / RQ / SQ per dataset.

The scans are the procedurally generated stand-in (``m3net-synth``), generated on first use; the
mIoU says how the backbones compare on it, nothing about real-data accuracy. Extra ``key=value``
arguments are config overrides applied to every preset.

    python benchmarks/bench_synthetic_miou.py --out bench_synthetic_miou.json
    python benchmarks/bench_synthetic_miou.py --iters 300 --epochs 2 train.batch_size=4
"""
from __future__ import annotations

import argparse
import json
import shutil
import statistics
import tempfile
import time
from pathlib import Path

import torch


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("overrides", nargs="*", metavar="KEY=VALUE")
    parser.add_argument("--presets", default="m3net-data,m3net-data-ptv2")
    parser.add_argument("--epochs", type=int, default=2)
    parser.add_argument("--iters", type=int, default=150, help="iterations per epoch")
    parser.add_argument("--batch-size", type=int, default=4)
    parser.add_argument("--num-train", type=int, default=40, help="synthetic train scans per sensor")
    parser.add_argument("--num-val", type=int, default=8, help="synthetic val scans per sensor")
    parser.add_argument("--synthetic-root", default=None)
    parser.add_argument("--device", default="auto")
    parser.add_argument("--out", default=None)
    args = parser.parse_args()

    from m3net.config import load_config
    from m3net.engine import Hook, Trainer

    class StepTimes(Hook):
        def __init__(self) -> None:
            self.steps: list[float] = []

        def after_iter(self, trainer, outputs) -> None:
            self.steps.append(outputs["step_s"])

    workdir = Path(tempfile.mkdtemp(prefix="m3net-miou-"))
    rows = []
    for preset in args.presets.split(","):
        overrides = [
            f"experiment.device={args.device}", f"experiment.output_dir={workdir}",
            "experiment.tensorboard=false", "experiment.progress_bar=false",
            f"train.epochs={args.epochs}", f"train.iters_per_epoch={args.iters}", "train.eval_interval=0",
            f"train.batch_size={args.batch_size}",
            f"data.synthetic.num_train={args.num_train}", f"data.synthetic.num_val={args.num_val}",
            *([f"data.synthetic.root={args.synthetic_root}"] if args.synthetic_root else []),
            *args.overrides,
        ]
        cfg = load_config(preset, overrides)
        times = StepTimes()
        trainer = Trainer(cfg, extra_hooks=[times])
        if trainer.device.type == "cuda":
            torch.cuda.reset_peak_memory_stats(trainer.device)
        start = time.perf_counter()
        final = trainer.train()
        wall = time.perf_counter() - start
        row = {
            "preset": preset, "backbone": cfg.model.backbone.name, "steps": trainer.global_step,
            "batch": args.batch_size, "amp": trainer.amp,
            "median_step_s": statistics.median(times.steps[5:] or times.steps),
            "wall_s": wall,
            "peak_gpu_gib": torch.cuda.max_memory_allocated(trainer.device) / 2**30 if trainer.device.type == "cuda" else None,
            "mean_mIoU": final["mean_mIoU"],
            **{f"mIoU_{name}": scores["mIoU"] for name, scores in final["datasets"].items()},
            # panoptic presets (panoptic.enabled): PQ / PQ_things / RQ / SQ per dataset
            **{f"{m}_{name}": scores["panoptic"][key] for name, scores in final["datasets"].items() if "panoptic" in scores
               for m, key in (("PQ", "PQ"), ("PQth", "PQ_things"), ("RQ", "RQ"), ("SQ", "SQ"))},
        }
        rows.append(row)
        print(json.dumps(row), flush=True)
    shutil.rmtree(workdir, ignore_errors=True)
    print("\nSYNTHETIC benchmark (procedural stand-in data), validation mIoU (%) after the same schedule:")
    keys = sorted({k for r in rows for k in r if k.startswith("mIoU_")})
    keys += sorted({k for r in rows for k in r if k.split("_")[0] in ("PQ", "PQth", "RQ", "SQ")})
    print("preset".ljust(18), "median step s", "peak GiB", "mean", *[k.removeprefix("mIoU_") for k in keys])
    for r in rows:
        peak = "-" if r["peak_gpu_gib"] is None else f"{r['peak_gpu_gib']:.2f}"
        pct = lambda v: "-" if v is None else f"{100 * v:.1f}"  # noqa: E731 (the records hold fractions)
        print(r["preset"].ljust(18), f"{r['median_step_s']:.3f}".ljust(13), peak.ljust(8), pct(r["mean_mIoU"]),
              *[pct(r.get(k)) for k in keys])
    if args.out:
        Path(args.out).write_text(json.dumps({"torch": torch.__version__, "rows": rows}, indent=2))


if __name__ == "__main__":
    main()
