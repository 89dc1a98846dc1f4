"""Step cost of the label-space alignment losses: one training step (forward, criterion, backward,
optimizer step) with the text classifier and L_p2t, L_v2t, L_v2t + L_i2p switched on, then
all three, on the SAME batches and the same initial weights; plus the criterion's own time.

Variants (all with model.head.type: text over the per-dataset label space, CE + Lovasz always on,
the feature-space alignment off so only the label losses change):
    seg       no alignment loss (the text classifier's cost alone)
    p2t       + L_p2t           (points only)
    v2t       + L_v2t           (cameras on: pixels head + pixel_text head)
    v2t+i2p   + L_v2t + L_i2p   (L_i2p needs the pixel projection that L_v2t trains: its cost is
                                 this row minus v2t)
    all       + L_p2t + L_v2t + L_i2p
The camera variants also pay for the point-pixel pairs and the frozen image encoder (the
``pixels`` head): ``seg+cams`` times that alone, so the losses' own cost is the difference.

Data: the SYNTHETIC benchmark (generated on demand, with camera images). Text embeddings:
random unit vectors of the MiniLM width (384) unless --real-text: the timing does not depend on
their values, and the GPU box has no MiniLM package. Image features: the configured encoder
(default the stand-in; not CLIP / SAM numbers).

Usage:
    python benchmarks/bench_label_losses.py --device cpu --preset quickstart-m3net --steps 3 --out label_losses_cpu.json \
        train.batch_size=2 data.max_points=8000
    python benchmarks/bench_label_losses.py --device cuda --preset m3net-dl --steps 20 --out label_losses_cuda.json
Writes a markdown table to stdout and the rows to --out (JSON); rows already in --out are kept
(resumable: a variant measured before is skipped).
"""
from __future__ import annotations

import argparse
import json
import statistics
import sys
import time
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).resolve().parent))
from common import environment  # noqa: E402

VARIANTS = {
    "seg": {"cameras.enabled": False},
    "p2t": {"cameras.enabled": False, "alignment.p2t": 1.0},
    "seg+cams": {"cameras.enabled": True},
    "v2t": {"cameras.enabled": True, "alignment.v2t": 1.0},
    "v2t+i2p": {"cameras.enabled": True, "alignment.v2t": 1.0, "alignment.i2p": 1.0},
    "all": {"cameras.enabled": True, "alignment.p2t": 1.0, "alignment.v2t": 1.0, "alignment.i2p": 1.0},
}


def random_text(text_cfg, classes, **kwargs):
    """Timing stand-in for the text encoder: fixed random unit vectors, 384-d (MiniLM's width)."""
    from m3net.models.encoders import ClassEmbeddings

    g = torch.Generator().manual_seed(0)
    emb = torch.nn.functional.normalize(torch.randn(len(classes), 384, generator=g), dim=1)
    return ClassEmbeddings(names=[n for n, _ in classes], prompts=[list(p) for _, p in classes], templates=["{}"],
                           embeddings=emb, encoder="random-384 (timing only)", key="bench")


def sync(device: torch.device) -> None:
    if device.type == "cuda":
        torch.cuda.synchronize()


def measure(name: str, args, batches) -> dict:
    from m3net.config import load_config
    from m3net.engine.criterion import build_criterion
    from m3net.engine.data_setup import build_data_setup
    from m3net.engine.inference import autocast_factory
    from m3net.engine.optim import build_optimizer
    from m3net.models import build_model

    overrides = [*args.overrides, "alignment.p2t=0", "alignment.v2t=0", "alignment.i2p=0", "feature_alignment.enabled=false",
                 "model.head.type=text", "model.head.label_space=per_dataset"]
    overrides += [f"{k}={str(v).lower() if isinstance(v, bool) else v}" for k, v in VARIANTS[name].items()]
    cfg = load_config(args.preset, overrides)
    device = torch.device(args.device)
    setup = build_data_setup(cfg, log=lambda m: None)
    torch.manual_seed(0)
    model = build_model(cfg.model, torch.from_numpy(setup.class_masks), cfg=cfg, dataset_names=setup.names,
                        unified_names=setup.unified_names).to(device).train()
    criterion = build_criterion(cfg, model).to(device)
    optimizer = build_optimizer(model, cfg.optimizer)
    amp = device.type == "cuda" and bool(cfg.train.amp)
    autocast = autocast_factory(amp)
    scaler = torch.amp.GradScaler("cuda", enabled=amp)
    step_s, loss_s, pairs = [], [], []
    for i, batch in enumerate(batches[name if name in batches else "cams" if cfg.cameras.enabled else "points"]):
        batch = batch.to(device)
        sync(device)
        t0 = time.perf_counter()
        with autocast():
            out = model(batch)
            sync(device)
            t1 = time.perf_counter()
            loss, parts = criterion(batch, out)
            sync(device)
            t2 = time.perf_counter()
        scaler.scale(loss).backward()
        scaler.step(optimizer)
        scaler.update()
        optimizer.zero_grad(set_to_none=True)
        sync(device)
        t3 = time.perf_counter()
        if "pixel_pairs" in out.extras:
            pairs.append(int(out.extras["pixel_pairs"].point_index.numel()))
        if i >= args.warmup:
            step_s.append(t3 - t0)
            loss_s.append(t2 - t1)
    return {"variant": name, "preset": args.preset, "device": args.device, "steps": len(step_s),
            "batch_size": int(cfg.train.batch_size), "step_ms": 1e3 * statistics.median(step_s),
            "criterion_ms": 1e3 * statistics.median(loss_s), "pairs_per_batch": statistics.mean(pairs) if pairs else 0,
            "terms": sorted(criterion.terms), "image_encoder": str(cfg.model.image_encoder.name)}


def make_batches(args) -> dict:
    """The same scans for every variant: one list with cameras, the same list without."""
    from m3net.config import load_config
    from m3net.data.collate import collate_samples
    from m3net.data.sampler import MultiDatasetBatchSampler
    from m3net.engine.data_setup import build_data_setup

    out = {}
    for key, cams in (("points", False), ("cams", True)):
        cfg = load_config(args.preset, [*args.overrides, f"cameras.enabled={str(cams).lower()}"])
        setup = build_data_setup(cfg, log=lambda m: print(f"# {m}", file=sys.stderr))
        dataset = setup.joint_dataset(cfg.data.train_split, train=True, aug_cfg=cfg.augment, max_points=cfg.data.max_points)
        sampler = MultiDatasetBatchSampler(dataset.sizes, [1.0] * len(setup.names), int(cfg.train.batch_size),
                                           args.steps + args.warmup, mix=True, seed=0)
        sampler.set_epoch(0, 0)
        torch.manual_seed(0)
        out[key] = [collate_samples([dataset[i] for i in indices]) for indices in sampler]
    return out


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--device", default="cpu")
    parser.add_argument("--preset", default="quickstart-dl")
    parser.add_argument("--steps", type=int, default=5, help="timed steps per variant (after --warmup)")
    parser.add_argument("--warmup", type=int, default=1)
    parser.add_argument("--variants", nargs="+", default=list(VARIANTS), choices=list(VARIANTS))
    parser.add_argument("--real-text", action="store_true", help="the configured text encoder instead of random embeddings")
    parser.add_argument("--threads", type=int, default=None, help="torch CPU threads")
    parser.add_argument("--out", default="label_losses.json")
    parser.add_argument("overrides", nargs="*", help="config overrides KEY=VALUE")
    args = parser.parse_args()
    if args.threads:
        torch.set_num_threads(args.threads)
    if not args.real_text:
        import m3net.models.encoders as encoders

        encoders.class_text_embeddings = random_text
    path = Path(args.out)
    rows = json.loads(path.read_text())["rows"] if path.is_file() else []
    done = {(r["variant"], r["preset"], r["device"]) for r in rows}
    todo = [v for v in args.variants if (v, args.preset, args.device) not in done]
    if todo:
        batches = make_batches(args)
        for name in todo:
            row = measure(name, args, batches)
            print(json.dumps(row), file=sys.stderr, flush=True)
            rows.append(row)
            path.write_text(json.dumps({"environment": environment(), "rows": rows}, indent=1))
    base = {r["device"]: r["step_ms"] for r in rows if r["variant"] == "seg" and r["preset"] == args.preset}
    cams = {r["device"]: r["step_ms"] for r in rows if r["variant"] == "seg+cams" and r["preset"] == args.preset}
    print(f"Label-alignment loss step cost, preset {args.preset}, {environment()}\n")
    print("| variant | device | batch | steps | step ms | criterion ms | vs seg | vs seg+cams | pairs/batch |")
    print("|---|---|---|---|---|---|---|---|---|")
    for r in rows:
        if r["preset"] != args.preset:
            continue
        d = r["device"]
        vs = f"{r['step_ms'] - base[d]:+.1f}" if d in base else "-"
        vc = f"{r['step_ms'] - cams[d]:+.1f}" if d in cams and r["variant"] in ("v2t", "v2t+i2p", "all") else "-"
        print(f"| {r['variant']} | {d} | {r['batch_size']} | {r['steps']} | {r['step_ms']:.1f} | {r['criterion_ms']:.1f} "
              f"| {vs} | {vc} | {r['pairs_per_batch']:.0f} |")


if __name__ == "__main__":
    main()
