"""``m3net-predict CKPT INPUT --dataset NAME``: label one scan, a folder of scans or a whole split,
written in the dataset's submission format.

INPUT is a scan file, a folder of scan files (``sequences/08``, ``sequences/08/velodyne``, a folder
of ``.pcd.bin`` files, a Waymo segment folder) or a dataset root in its official layout with
``--split`` (default ``val``; ``test`` for a benchmark submission). The model is loaded once.

Outputs (in ``--out``, default ``<run folder>/predictions``; never the current folder):

- SemanticKITTI-style datasets (semantickitti, semanticposs, rellis3d, semanticstf, synlidar,
  daps3d): ``.label`` files with the **raw** label ids of the dataset (uint32; SemanticSTF: int32),
  as ``semantic-kitti-api`` expects for submissions; folders and roots give the submission layout
  ``sequences/XX/predictions/NNNNNN.label`` (panoptic ``instance << 16 | raw id`` when the model
  predicts instances);
- nuScenes: ``_lidarseg.bin`` uint8 challenge ids 1..16 (0 = ignore); a dataset root gives the
  lidarseg submission ``lidarseg/<split>/<lidar_token>_lidarseg.bin`` + ``<split>/submission.json``;
- Waymo: ``_segment.npy`` int32 raw ``Segmentation.Type`` ids (1..22) per point (the official
  submission is a protobuf; this is the per-point content it needs);
- one scan: ``<stem>_bev.png`` (classes with a legend; ``_bev_error.png`` with ``--labels``), camera
  overlays where the scan has images, ``--html`` a 3-D viewer page; folders: pictures with ``--png``,
  under ``OUT/pictures``.

Reruns skip scans already written (files are written atomically); ``--overwrite`` redoes them.
Every point of a scan is labelled, also those outside the training clip box (``data.point_range``):
the count is reported, as the model never saw points that far out.

Examples::

    m3net-predict runs/x/checkpoints/best.pt 000000.bin --dataset semantickitti --out preds/
    m3net-predict runs/x /data/kitti/sequences/08 --dataset semantickitti --out submission/
    m3net-predict runs/x /data/kitti --dataset semantickitti --split test --out submission/
    m3net-predict runs/x /data/nuscenes --dataset nuscenes --split test --tta --out nus-submission/
    m3net-predict runs/x 000000.bin --dataset semantickitti --classes "road, car, person, tree"
"""
from __future__ import annotations

import argparse
import sys
from pathlib import Path
from typing import Sequence

import numpy as np

from m3net.cli._errors import check_bev_size, count_arg, positive_float_arg


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="m3net-predict",
        description="Predict per-point labels with a trained m3net model: one scan, a folder of scans or a dataset "
                    "split, written in the dataset's submission format.",
        formatter_class=argparse.RawDescriptionHelpFormatter,
        epilog=__doc__.split("Examples::", 1)[1],
    )
    parser.add_argument("checkpoint", metavar="CKPT", help="a checkpoint file or a run folder")
    parser.add_argument("scan", metavar="INPUT", help="a scan file, a folder of scans or a dataset root (with --split)")
    parser.add_argument("--dataset", required=True, help="which dataset's label space / format (e.g. semantickitti)")
    parser.add_argument("--out", default=None, help="output folder (default: <run folder>/predictions)")
    parser.add_argument("--split", default=None, help="split of a dataset root (default: val; test for a submission)")
    parser.add_argument("--overwrite", action="store_true", help="redo scans whose files exist (default: skip them)")
    parser.add_argument("--batch-size", type=count_arg(1), default=1, help="scans per forward pass (default 1)")
    parser.add_argument("--workers", type=count_arg(0), default=0, help="background processes reading scans (default 0)")
    parser.add_argument("--labels", default=None, help="one scan: ground truth in the dataset's format -> error map")
    parser.add_argument("--html", action="store_true", help="one scan: also write a 3-D viewer page <stem>_view.html")
    parser.add_argument("--png", action="store_true", help="folders / splits: pictures of every scan in OUT/pictures")
    parser.add_argument("--tta", action="store_true", help="average eval.tta.scales x eval.tta.flips views")
    parser.add_argument("--device", default=None, help="cpu | cuda | auto (default: the run's experiment.device)")
    parser.add_argument("--bev-extent", type=positive_float_arg, default=50.0, help="half-size of the BEV render in metres")
    parser.add_argument("--bev-resolution", type=positive_float_arg, default=0.1, help="metres per BEV pixel")
    parser.add_argument("--no-png", action="store_true", help="one scan: skip the pictures")
    parser.add_argument("--no-progress", action="store_true", help="no progress bar / lines")
    parser.add_argument("--classes", default=None,
                        help="open vocabulary (text-classifier models): label the scan in these classes instead, "
                             "'road, car, person, tree' or a YAML of class -> prompts; writes <stem>_open_vocab.npy")
    parser.add_argument("--as-dataset", default=None,
                        help="with --classes, for a scan of a dataset the model was not trained on: the trained dataset "
                             "whose BatchNorm statistics read it (its voxel size and ground offset stay its own)")
    return parser


# "Real" = not inside a folder written by m3net-synth (it leaves SYNTHETIC_README.md at its root): a
# copy of a few synthetic scans elsewhere cannot be told from real ones, so the warning says so.
_SYNTHETIC_MODEL_WARNING = ("this model was trained on the SYNTHETIC benchmark and the input is not in a folder written "
                            "by m3net-synth (no SYNTHETIC_README.md above it): on real scans expect poor labels (train "
                            "on real data first: data.roots.<dataset>=/path)")


def main(argv: Sequence[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_intermixed_args(argv)
    check_bev_size(parser, args.bev_extent, args.bev_resolution)
    from m3net.cli._errors import cli_errors, cli_warning

    warn = cli_warning("m3net-predict")
    with cli_errors("m3net-predict"):
        import torch

        from m3net.data.scan import is_synthetic_path
        from m3net.engine.batch_predict import plan_inputs, predict_jobs, summary
        from m3net.engine.checkpoint import run_folder_of
        from m3net.engine.loaded_run import load_run
        from m3net.metrics.segmentation import ConfusionMatrix, official_absent_policy
        from m3net.viz import class_palette
        from m3net.viz.pictures import write_scan_pictures

        run = load_run(args.checkpoint, ["eval.tta.enabled=true"] if args.tta else [], device=args.device, need_data=False)
        out_dir = Path(args.out) if args.out else run_folder_of(run.checkpoint_path) / "predictions"
        if args.classes is not None:
            from m3net.data.datasets import file_format
            from m3net.engine.open_vocab import predict_file_open_vocabulary
            from m3net.models.encoders import TextCacheError

            if not Path(args.scan).is_file():
                print("m3net-predict: error: --classes takes one scan file", file=sys.stderr)
                return 2
            if args.html or args.labels:
                print("m3net-predict: error: --html / --labels are not available with --classes", file=sys.stderr)
                return 2
            stem = file_format(args.dataset).file_key(Path(args.scan), None).stem
            try:
                status = predict_file_open_vocabulary(run, args.scan, args.dataset, args.classes, out_dir,
                                                      stem, as_dataset=args.as_dataset,
                                                      png=not args.no_png, bev=(args.bev_extent, args.bev_resolution))
            except (ValueError, TextCacheError) as exc:  # a linear-head model, a bad class list, no text encoder
                print(f"m3net-predict: error: {exc}", file=sys.stderr)
                return 2
            if run.trained_on_synthetic and not is_synthetic_path(args.scan):
                warn(_SYNTHETIC_MODEL_WARNING)
            return status
        if args.dataset not in run.setup.names:
            print(f"m3net-predict: error: the model was trained on {run.setup.names}, not {args.dataset!r}", file=sys.stderr)
            return 2
        plan = plan_inputs(args.dataset, args.scan, out_dir, split=args.split)
        single = len(plan.jobs) == 1 and Path(args.scan).is_file()
        if (args.labels or args.html) and not single:
            print("m3net-predict: error: --labels / --html take one scan file", file=sys.stderr)
            return 2
        print(f"{plan.description} -> {out_dir}")
        if args.split and not plan.description.startswith("split "):
            warn(f"--split {args.split} ignored: {args.scan} is not a dataset root")
        names = run.setup.class_names[args.dataset]
        gt_file = None
        colors = class_palette(names, args.dataset)

        if single and args.labels:
            from m3net.data.datasets import read_label_file

            points = plan.source[0].num_points
            gt_file = read_label_file(args.dataset, args.labels, points, submission=False)

        confusion = ConfusionMatrix(len(names))
        scored = [0]

        def pictures(job, scan, semantic, instance):
            gt = scan.semantic if gt_file is None else gt_file
            if gt is not None:
                confusion.update(torch.as_tensor(semantic), torch.as_tensor(gt))
                scored[0] += 1
            if single and args.no_png or not single and not args.png:
                return
            folder = out_dir if single else job.pictures
            for kind, path in write_scan_pictures(folder, job.stem, scan.points, semantic, names, colors, gt=gt,
                                                  instances=instance, cameras=scan.cameras, extent=args.bev_extent,
                                                  resolution=args.bev_resolution, title=job.name).items():
                if single:
                    print(f"{'bird' + chr(39) + 's-eye view' if kind == 'bev' else kind} -> {path}")

        try:
            result = predict_jobs(run.predictor, plan, run.checkpoint_path, overwrite=args.overwrite or single,
                                  batch_size=args.batch_size, num_workers=args.workers, show_progress=not args.no_progress,
                                  on_scan=pictures, keep_last=single)
        except KeyboardInterrupt:
            print("\nm3net-predict: interrupted; the scans written so far are complete: run the same command again "
                  "to predict the rest", file=sys.stderr)
            return 130
        if run.trained_on_synthetic and not plan.synthetic:  # after the scans were read: a bad file's error comes alone
            warn(_SYNTHETIC_MODEL_WARNING)
        if single and result.last is not None:
            scan, local, _ = result.last
            print(f"{scan.num_points} points -> {plan.jobs[0].semantic}")
            counts = np.bincount(local, minlength=len(names))
            top = ", ".join(f"{names[i]} {100 * counts[i] / max(len(local), 1):.1f}%" for i in np.argsort(-counts)[:5] if counts[i])
            print(f"most frequent predicted classes: {top}")
            if args.html:
                from m3net.viz import write_scan_html

                html = write_scan_html(scan.points, local, names, colors, gt=gt_file,
                                       path=out_dir / f"{plan.jobs[0].stem}_view.html",
                                       title=Path(args.scan).name)
                print(f"3-D viewer -> {html}")
        else:
            print(summary(result, plan))
        if scored[0]:
            scores = confusion.scores(names, official_absent_policy(args.dataset))
            data = ("SYNTHETIC scan" if result.synthetic_scans else "scan") + ("s" if scored[0] != 1 else "")
            print(f"score against the ground truth ({scored[0]} labelled {data} predicted now): "
                  f"mIoU {100 * scores.miou:.1f}%, overall accuracy {100 * scores.overall_acc:.1f}%")
        if result.outside:
            box = run.setup.point_ranges.get(args.dataset)
            print(f"note: {result.outside} of {result.points} points ({100 * result.outside / max(result.points, 1):.1f}%) "
                  f"lie outside the training clip box {box}; they are labelled too, by a model that never saw points there")
    return 0


if __name__ == "__main__":
    sys.exit(main())
