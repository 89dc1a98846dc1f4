"""Zero-shot open-vocabulary segmentation on the SYNTHETIC benchmark, beside the supervised number.

Two runs with the same schedule (quickstart-dl: text classifier over every dataset's own classes,
MiniLM text embeddings, L_p2t, decoupled BN):

- ``supervised``: trained on all three synthetic sensors; scored on the Waymo-like sensor's
  validation scans in its own 22 classes (the usual evaluation);
- ``zero-shot``: preset zeroshot-dl, trained on the SemanticKITTI- and nuScenes-like sensors only;
  the Waymo-like sensor's validation scans are then labelled in Waymo's 22 classes **by name**
  (open-vocabulary prediction, m3net.engine.open_vocab), read with the held-out
  sensor's own voxel size and ground offset, with the SemanticKITTI-like sensor's BatchNorm
  statistics (--as-dataset; the held-out sensor has none of its own).
  Two class lists: the bare class names, and the paper's Waymo prompts (class -> prompts).

Reports mIoU and per-class IoU (Waymo's official absent-class policy), also the supervised runs'
scores on the two training sensors. Synthetic data: these numbers say how the mechanism behaves,
not how it would do on real Waymo scans.

Usage (CPU, ~15 min on a 2-core machine with --epochs 3):
    python benchmarks/bench_zero_shot.py --epochs 3 --out zero_shot.json experiment.num_threads=1
"""
from __future__ import annotations

import argparse
import json
import math
import sys
import time
from pathlib import Path

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parent))
from common import environment  # noqa: E402

HELD_OUT = "waymo"


def train(preset: str, args) -> tuple[Path, dict, float]:
    from m3net.config import load_config
    from m3net.engine import Trainer

    overrides = [*args.overrides, f"train.epochs={args.epochs}", f"experiment.output_dir={args.runs}",
                 "experiment.progress_bar=false", "experiment.tensorboard=false"]
    started = time.perf_counter()
    trainer = Trainer(load_config(preset, overrides))
    record = trainer.train() or {}
    return trainer.run_dir, record, time.perf_counter() - started


def scores_of(matrix, names, dataset) -> dict:
    from m3net.metrics import official_absent_policy

    s = matrix.scores(names, official_absent_policy(dataset))
    return {"miou": 100 * s.miou, "iou": {n: (None if math.isnan(v) else 100 * v) for n, v in zip(names, s.iou)}}


def evaluate_supervised(run_dir: Path, dataset: str) -> dict:
    from m3net.engine.loaded_run import load_run
    from m3net.metrics import ConfusionMatrix

    run = load_run(run_dir)
    names = run.setup.class_names[dataset]
    matrix = ConfusionMatrix(len(names))
    reader = run.setup.reader(dataset, run.cfg.data.val_split)
    for i in range(len(reader)):
        scan = reader[i]
        pred = run.predictor.predict_scan(scan)
        matrix.update(torch.from_numpy(pred), torch.from_numpy(scan.semantic))
    return scores_of(matrix, names, dataset)


def evaluate_zero_shot(run_dir: Path, classes, supervised_run: Path, as_dataset: str) -> dict:
    """Held-out sensor's val scans, labelled in ``classes`` (order = the held-out dataset's train ids)."""
    from m3net.engine.loaded_run import load_run
    from m3net.engine.open_vocab import OpenVocabularyPredictor
    from m3net.metrics import ConfusionMatrix

    run = load_run(run_dir)
    assert HELD_OUT not in run.setup.names
    held = load_run(supervised_run)  # only for the held-out sensor's reader (same synthetic folder)
    reader = held.setup.reader(HELD_OUT, held.cfg.data.val_split)
    ov = OpenVocabularyPredictor.from_run(run, classes)
    names = list(held.setup.class_names[HELD_OUT])
    matrix = ConfusionMatrix(len(names))
    for i in range(len(reader)):
        scan = reader[i]
        pred = ov.predict_scan(scan, as_dataset=as_dataset)
        matrix.update(torch.from_numpy(pred), torch.from_numpy(scan.semantic))
    result = scores_of(matrix, names, HELD_OUT)
    m = matrix.matrix
    # Where each class's points went: the most frequent prediction and its share.
    result["predicted_as"] = {names[g]: [names[int(m[g].argmax())], round(100 * float(m[g].max()) / float(m[g].sum()), 1)]
                              for g in range(len(names)) if int(m[g].sum())}
    return result


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--epochs", type=int, default=3, help="epochs of quickstart's 60 iterations")
    parser.add_argument("--runs", default="runs/bench_zero_shot")
    parser.add_argument("--as-dataset", default="semantickitti")
    parser.add_argument("--out", default="zero_shot.json")
    parser.add_argument("--reuse", nargs=2, metavar=("SUPERVISED_RUN", "ZERO_SHOT_RUN"), default=None,
                        help="evaluate these two finished runs instead of training (train times from --out if there)")
    parser.add_argument("overrides", nargs="*", help="config overrides for both runs")
    args = parser.parse_args()
    from m3net.data.labels import load_labelmaps
    from m3net.data.prompts import PAPER_PROMPTS

    result = {"environment": environment(), "epochs": args.epochs, "overrides": args.overrides}
    if args.reuse:
        previous = json.loads(Path(args.out).read_text()) if Path(args.out).is_file() else {}
        sup_dir, sup_s = Path(args.reuse[0]), previous.get("supervised", {}).get("train_s")
        zs_dir, zs_s = Path(args.reuse[1]), previous.get("zero_shot_run", {}).get("train_s")
        result.update({k: previous[k] for k in ("epochs", "overrides") if k in previous})
    else:
        sup_dir, _, sup_s = train("quickstart-dl", args)
        zs_dir, _, zs_s = train("zeroshot-dl", args)
    result["supervised"] = {"run": str(sup_dir), "train_s": sup_s,
                            **{d: evaluate_supervised(sup_dir, d) for d in ("semantickitti", "nuscenes", HELD_OUT)}}
    result["zero_shot_run"] = {"run": str(zs_dir), "train_s": zs_s,
                               **{d: evaluate_supervised(zs_dir, d) for d in ("semantickitti", "nuscenes")}}
    waymo_names = list(load_labelmaps([HELD_OUT])[HELD_OUT].class_names)
    result["zero_shot_names"] = evaluate_zero_shot(zs_dir, {n: [n.lower()] for n in waymo_names}, sup_dir, args.as_dataset)
    result["zero_shot_prompts"] = evaluate_zero_shot(zs_dir, {n: PAPER_PROMPTS[HELD_OUT][n] for n in waymo_names}, sup_dir,
                                                     args.as_dataset)
    Path(args.out).write_text(json.dumps(result, indent=1))

    print(f"Zero-shot on the held-out SYNTHETIC Waymo-like sensor ({result['epochs']} x 60 iterations per run, "
          f"train {sup_s or 0:.0f} s + {zs_s or 0:.0f} s), {environment()}\n")
    print("| model | trained on | Waymo-like val mIoU % | SemanticKITTI-like | nuScenes-like |")
    print("|---|---|---|---|---|")
    s, z = result["supervised"], result["zero_shot_run"]
    print(f"| supervised | all three | {s[HELD_OUT]['miou']:.1f} | {s['semantickitti']['miou']:.1f} | {s['nuscenes']['miou']:.1f} |")
    print(f"| zero-shot, class names | SemanticKITTI + nuScenes | {result['zero_shot_names']['miou']:.1f} | "
          f"{z['semantickitti']['miou']:.1f} | {z['nuscenes']['miou']:.1f} |")
    print(f"| zero-shot, paper prompts | SemanticKITTI + nuScenes | {result['zero_shot_prompts']['miou']:.1f} | - | - |")
    print("\nPer-class IoU % on the Waymo-like val scans (- = class absent from labels and predictions):\n")
    print("| class | supervised | zero-shot names | zero-shot prompts | zero-shot names: most points predicted as |")
    print("|---|---|---|---|---|")
    fmt = lambda v: "-" if v is None else f"{v:.1f}"  # noqa: E731
    for n in waymo_names:
        went = result["zero_shot_names"]["predicted_as"].get(n)
        print(f"| {n} | {fmt(s[HELD_OUT]['iou'][n])} | {fmt(result['zero_shot_names']['iou'][n])} | "
              f"{fmt(result['zero_shot_prompts']['iou'][n])} | {f'{went[0]} ({went[1]:.0f}%)' if went else '-'} |")


if __name__ == "__main__":
    main()
